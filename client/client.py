"""The library a DEM code calls: numpy arrays in, numpy arrays out, one round trip per step.

:meth:`Client.step` sends and waits; :meth:`Client.step_start` sends and returns a
:class:`PendingStep`, so that a DEM can do work that does not need the outputs (its
neighbour lists, pair forces) while the server integrates, and fetch them after. On the
server's machine the arrays go through a shared-memory segment instead of ZeroMQ frames
(``shared_memory``; protocol/README.md 2.5), the messages being headers alone.
"""

from __future__ import annotations

import itertools
import os
import re
import time
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import zmq
import zmq.auth
from numpy.typing import ArrayLike
from parscale.protocol.codec import decode_reply, decode_request, encode_request, peek_header
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.fields import BOUNDARY_FIELDS
from parscale.protocol.messages import DEFAULT_ENDPOINT, PROTOCOL_VERSION, Op, Reply, Request
from parscale.protocol.segment import ALIGN, SEGMENT_DIR, Segment

DEFAULT_OUTPUTS = ("T_surface", "T_centre", "T_mean", "Q_surface")
#: A request with at least this many bytes of arrays makes a client share memory with a
#: server on its machine (``shared_memory``); once shared, all its arrays go that way.
SHARE_MIN_BYTES = 64 * 1024
#: Smallest area of a segment.
SEGMENT_MIN_BYTES = 1 << 20
_LOCAL = re.compile(r"(ipc|inproc)://|tcp://(127\.[0-9.]+|localhost|\[::1\]):")


class ClientTimeout(TimeoutError):
    """The server did not answer within the client's timeout."""


class Client:
    """A connection to a parscale server (ZeroMQ DEALER).

    Parameters
    ----------
    address : str
        Server endpoint, e.g. ``"tcp://127.0.0.1:5557"`` or ``"ipc:///tmp/parscale"``.
    timeout : float
        Seconds to wait for each reply before retrying or raising :class:`ClientTimeout`.
    retries : int
        Times a request is re-sent with the same request id after a timeout; the server
        answers a retry from its reply cache, so it is never applied twice.
    name : str
        Shown in the server's log and ``stats``.
    context : zmq.Context, optional
        Shared ZeroMQ context.
    routing_id : bytes, optional
        A stable ZeroMQ routing id (``ZMQ_ROUTING_ID``), unique per client, e.g.
        ``b"liggghts-<job>-rank3"``; 1 to 255 bytes, not starting with a zero byte.
        With one, a request retried after :meth:`reconnect` is still answered from the
        server's reply cache; without one every new socket is a new client to the server
        (protocol/README.md, "Failure semantics"). Request ids then start at the time in
        microseconds, so that a restarted process never reuses the previous one's ids.
    curve_server_key : bytes, str or path, optional
        The server's CURVE public key (40-character Z85) or its public certificate file
        (``parscale keys``); switches CURVE authentication and encryption on.
    curve_secret_key : bytes, str or path, optional
        This client's CURVE secret key (Z85) or its secret certificate file
        (``NAME.key_secret``, which holds both keys); required with ``curve_server_key``.
    curve_public_key : bytes or str, optional
        This client's CURVE public key (Z85); read from the certificate file if not given.
    shared_memory : bool, optional
        Send and receive arrays through a memory segment shared with the server
        (``attach``; protocol/README.md 2.5) instead of ZeroMQ frames: for large
        arrays a round trip then costs about what an empty one does. ``None``
        (default): once a request carries :data:`SHARE_MIN_BYTES` of arrays, if the
        address is on this machine (``ipc://``, ``tcp://127.*``, ``localhost``) and
        the server offers it; frames otherwise, and whenever sharing fails. ``True``:
        share from the first request with arrays, and raise where sharing fails.
        ``False``: frames always.

    Raises
    ------
    ParscaleError
        Any refused request (``code``, ``field`` and ``ids`` say why), including a protocol
        version mismatch at connect.

    Examples
    --------
    >>> with Client("tcp://127.0.0.1:5557") as c:          # doctest: +SKIP
    ...     c.add(ids, radius=1e-3, T_initial=300.0)
    ...     out = c.step(t, dt, ids, T_fluid=T_f, h_fluid=h, Q_contact=q)
    ...     out["T_surface"]

    """

    def __init__(
        self,
        address: str = DEFAULT_ENDPOINT,
        *,
        timeout: float = 30.0,
        retries: int = 0,
        name: str = "",
        context: zmq.Context | None = None,
        routing_id: bytes | None = None,
        curve_server_key: bytes | str | os.PathLike | None = None,
        curve_secret_key: bytes | str | os.PathLike | None = None,
        curve_public_key: bytes | str | None = None,
        shared_memory: bool | None = None,
    ) -> None:
        self.address = address
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.routing_id = _check_routing_id(routing_id)
        self._curve = _curve_keys(curve_server_key, curve_secret_key, curve_public_key)
        self._own_context = context is None
        self.context = context or zmq.Context()
        self.socket = self._connect()
        self._req = itertools.count(1 if routing_id is None else time.time_ns() // 1000)
        self.server_info: dict[str, Any] = {}
        self.last_step_info: dict[str, Any] = {}
        self._pending: PendingStep | None = None
        self._segment: Segment | None = None
        self._reply_need = 0  # bytes of the last reply that came as frames
        self._share_required = shared_memory is True
        self._share = False  # decided once the server said whether it offers it
        try:
            self.server_info = self.call(
                Op.HELLO, {"protocol": PROTOCOL_VERSION, "client": name}
            ).params
            self._share = shared_memory is not False and self._can_share()
        except BaseException:
            self.close()
            raise

    @property
    def shares_memory(self) -> bool:
        """Whether arrays currently travel through a segment shared with the server."""
        return self._segment is not None

    def _can_share(self) -> bool:
        """Whether this client may share memory with its server (raises if required)."""
        reasons = [
            why
            for failed, why in (
                (not self.server_info.get("shared_memory"), "the server does not offer it"),
                (SEGMENT_DIR is None, "this machine has no /dev/shm"),
                (not _LOCAL.match(self.address), f"{self.address} is not on this machine"),
            )
            if failed
        ]
        if reasons and self._share_required:
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                "cannot share memory: " + "; ".join(reasons),
                "shared_memory",
            )
        return not reasons

    # -- plumbing ----------------------------------------------------------------
    def _connect(self) -> zmq.Socket:
        sock = self.context.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        if self.routing_id is not None:
            sock.setsockopt(zmq.ROUTING_ID, self.routing_id)
        if self._curve is not None:
            sock.curve_serverkey, sock.curve_publickey, sock.curve_secretkey = self._curve
        sock.connect(self.address)
        return sock

    def reconnect(self) -> None:
        """Replace the DEALER socket by a new one (same routing id, if one was given).

        Replies still queued on the old socket are lost. The request counter goes on, so
        re-sending a request after a reconnect reuses its id: with a stable
        ``routing_id`` the server answers it from its reply cache, without one it is a
        new client's request (a repeated ``step`` is then refused with TIME_MISMATCH,
        and a shared segment is attached anew when next needed).
        """
        self.socket.close()
        self.socket = self._connect()
        if self.routing_id is None:
            self._drop_segment()

    def call(
        self,
        op: Op | str,
        params: Mapping[str, Any] | None = None,
        arrays: Mapping[str, np.ndarray] | None = None,
    ) -> Reply:
        """Send one request and return its (ok) reply; raises the server's error otherwise.

        A step started by :meth:`step_start` and not yet fetched is received first (its
        outcome kept for its :meth:`PendingStep.result`).
        """
        return self._receive(*self._send(op, params, arrays))

    def _send(
        self,
        op: Op | str,
        params: Mapping[str, Any] | None,
        arrays: Mapping[str, np.ndarray] | None,
        copy: bool = False,
    ) -> tuple[Request, list]:
        """Send a request; ``copy``: the frames must not refer to the caller's arrays."""
        if self._pending is not None:
            self._pending._settle()
        request = Request(op, next(self._req), dict(params or {}), dict(arrays or {}))
        if self._share and request.arrays:
            self._share_enough(request.arrays)
        frames = encode_request(
            request, self._segment.request_area if self._segment is not None else None
        )
        if copy and len(frames) > 1:  # (arrays in the segment are copies already)
            frames = [frames[0], *(bytes(f) for f in frames[1:])]
        self.socket.send_multipart(frames, copy=False)
        return request, frames

    def _share_enough(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Attach a segment (anew, larger) if these arrays or the last reply need one."""
        need = sum(np.asarray(a).nbytes + ALIGN for a in arrays.values())
        segment = self._segment
        if segment is None and need < SHARE_MIN_BYTES and not self._share_required:
            return
        have = (0, 0) if segment is None else (segment.request_bytes, segment.reply_bytes)
        if need <= have[0] and self._reply_need <= have[1]:
            return
        request_bytes = max(have[0], _area_size(need))
        self._attach(request_bytes, max(have[1], request_bytes, _area_size(self._reply_need)))

    def _attach(self, request_bytes: int, reply_bytes: int) -> None:
        """Share a new segment of these area sizes; on failure go on with frames."""
        self._reply_need = 0
        try:
            segment = Segment.create(request_bytes, reply_bytes)
        except OSError as exc:
            return self._no_share(
                f"cannot create a segment of {request_bytes + reply_bytes} bytes: {exc}"
            )
        try:
            self.call(
                Op.ATTACH,
                {"path": segment.path, "request_bytes": request_bytes, "reply_bytes": reply_bytes},
            )
        except ParscaleError as err:  # refused: the server kept the previous segment
            segment.close()
            return self._no_share(f"the server refused the segment: {err}")
        except BaseException:  # (a timeout, say) the server may have either one
            segment.close()
            self._forget_segment()
            raise
        finally:
            segment.unlink()  # both peers hold it now (or the attach failed)
        self._drop_segment()
        self._segment = segment

    def _no_share(self, why: str) -> None:
        if self._share_required:
            raise ParscaleError(
                ErrorCode.INVALID_VALUE, f"cannot share memory: {why}", "shared_memory"
            )
        self._share = False

    def _drop_segment(self) -> None:
        if self._segment is not None:
            self._segment.close()
            self._segment = None

    def _forget_segment(self) -> None:
        """Stop using the segment and have the server unmap its own without waiting.

        The ``detach`` queues behind any request still unanswered (the server reads that
        one's arrays first); its reply is dropped as a late one.
        """
        if self._segment is not None:
            self._drop_segment()
            self._send_detach()

    def _send_detach(self) -> bool:
        """Send ``detach`` without waiting (its reply, if awaited, is the caller's)."""
        try:
            self.socket.send_multipart(
                encode_request(Request(Op.DETACH, next(self._req))), flags=zmq.NOBLOCK
            )
        except zmq.ZMQError:
            return False
        return True

    def _receive(self, request: Request, frames: list) -> Reply:
        """The reply to ``request`` (already sent once), re-sending it up to ``retries`` times."""
        for attempt in range(self.retries + 1):
            if attempt:
                self.socket.send_multipart(frames, copy=False)
            reply = self._wait(request.req)
            if (
                reply is not None
                and not reply.ok
                and self._segment is not None
                and len(frames) == 1
                and reply.error.code is ErrorCode.MALFORMED
                and "no shared-memory segment" in reply.error.message
            ):
                # a server that lost the segment (restarted, say): the same request as frames
                frames = self._unshare(frames)
                self.socket.send_multipart(frames, copy=False)
                reply = self._wait(request.req)
            if reply is not None:
                return reply.raise_for_error()
        if self._segment is not None and len(frames) == 1 and request.arrays:
            # the server may still read this request's arrays from the area: never write
            # there again (frames, or a new segment, from the next request on)
            self._forget_segment()
        raise ClientTimeout(
            f"no reply to {request.op.value!r} (request {request.req}) from "
            f"{self.address} within {self.timeout} s"
        )

    def _unshare(self, frames: list) -> list:
        """The request sent in ``frames`` re-encoded with its arrays as frames; no segment."""
        request = decode_request(frames, area=self._segment.request_area)
        self._drop_segment()
        return encode_request(request)

    def _wait(self, req: int) -> Reply | None:
        deadline_ms = int(self.timeout * 1000)
        area = None if self._segment is None else self._segment.reply_area
        while self.socket.poll(deadline_ms, zmq.POLLIN):
            frames = self.socket.recv_multipart(copy=False)
            try:
                reply = decode_reply(frames, area=area)
            except ParscaleError:
                if peek_header(frames)[1] in (req, -1):
                    raise
                continue  # a late reply in a segment this client has dropped
            if area is not None and len(frames) > 1:  # did not fit: a larger area next time
                self._reply_need = max(self._reply_need, sum(len(f) + ALIGN for f in frames[1:]))
            if reply.req == req or reply.req == -1:
                return reply
            # a late reply to an earlier, timed-out request: drop it
        return None

    def close(self) -> None:
        """Close the socket (and the context if the client made it).

        With a shared segment, a ``detach`` is sent first (behind a pending step, if any),
        waiting at most 0.1 s per reply (the server unmaps the segment; it would also
        once it forgets this client).
        """
        if not self.socket.closed:
            if self._segment is not None and self._send_detach():
                for _ in range(1 if self._pending is None else 2):
                    if self.socket.poll(100, zmq.POLLIN):
                        self.socket.recv_multipart()
            self.socket.close()
        self._drop_segment()
        if self._own_context:
            self.context.term()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- operations ----------------------------------------------------------------
    @property
    def scene(self) -> dict[str, Any]:
        """The server's scene summary (nodes, surface kind, boundary fields, outputs)."""
        return self.server_info.get("scene", {})

    def add(
        self,
        ids: ArrayLike,
        radius: ArrayLike,
        T_initial: ArrayLike,
        time: float = 0.0,
        c_initial: ArrayLike | None = None,
    ) -> int:
        """Add particles: ids (n,), radius (m, scalar or (n,)), T_initial (K, (n,) or (n, M)).

        ``c_initial`` (scenes with species): kmol/m^3, shape (n, K) or (n, M, K), species
        in the order of ``scene["species"]``; default the scene's initial values.
        """
        ids = _ids(ids)
        n = ids.size
        arrays = {
            "ids": ids,
            "radius": _floats(radius, n),
            "T_initial": np.asarray(T_initial, np.float64)
            if np.ndim(T_initial) == 2
            else _floats(T_initial, n),
        }
        if c_initial is not None:
            arrays["c_initial"] = np.ascontiguousarray(c_initial, dtype=np.float64)
        return self.call(Op.ADD, {"time": float(time)}, arrays).params["n"]

    def remove(self, ids: ArrayLike) -> int:
        """Remove particles by id."""
        return self.call(Op.REMOVE, {}, {"ids": _ids(ids)}).params["n"]

    def step(
        self,
        t: float,
        dt: float,
        ids: ArrayLike,
        *,
        outputs: Iterable[str] = DEFAULT_OUTPUTS,
        **boundary: ArrayLike,
    ) -> dict[str, np.ndarray]:
        """Push boundary values, advance ``ids`` from time ``t`` by ``dt``, return outputs.

        Parameters
        ----------
        t : float
            Time (s) the caller believes these particles are at; the server refuses a mismatch.
        dt : float
            Coupling step in s.
        ids : array_like of int, shape (n,)
            Particles to advance.
        outputs : iterable of str
            Output fields wanted (``T_surface``, ``T_centre``, ``T_mean``, ``Q_surface``, ...).
        **boundary : float or array_like of shape (n,)
            Boundary fields (``T_fluid`` K, ``h_fluid`` W/(m^2 K), ``Q_contact`` W, ...);
            per-gas-species fields (``c_fluid``, ``k_mass``, ``N_imposed``, ``c_wall``) take
            shape (n, G), or a scalar for all.

        Returns
        -------
        dict of str to ndarray
            Each requested output in the order of ``ids``, plus ``failed_ids`` (particles
            whose step failed; they kept their state and time).

        """
        reply = self.call(Op.STEP, *self._step_request(t, dt, ids, outputs, boundary))
        self.last_step_info = reply.params
        return dict(reply.arrays)

    def step_start(
        self,
        t: float,
        dt: float,
        ids: ArrayLike,
        *,
        outputs: Iterable[str] = DEFAULT_OUTPUTS,
        **boundary: ArrayLike,
    ) -> PendingStep:
        """:meth:`step`, but return once the request is sent; fetch the outputs later.

        The arrays are copied before sending, so the caller may change its own at once.
        The server integrates while the caller works; :meth:`PendingStep.result` waits
        for the reply (retrying, timing out and raising like :meth:`step`). Any other
        request of this client first receives the pending step's reply.

        Examples
        --------
        >>> pending = c.step_start(t, dt, ids, T_fluid=T_f, Q_contact=q)  # doctest: +SKIP
        >>> dem.neighbours_and_forces()              # what does not need the outputs
        >>> out = pending.result()

        """
        request, frames = self._send(
            Op.STEP, *self._step_request(t, dt, ids, outputs, boundary), copy=True
        )
        self._pending = PendingStep(self, request, frames)
        return self._pending

    def _step_request(
        self,
        t: float,
        dt: float,
        ids: ArrayLike,
        outputs: Iterable[str],
        boundary: dict[str, ArrayLike],
    ) -> tuple[dict, dict[str, np.ndarray]]:
        """The params and arrays of a ``step`` request."""
        ids = _ids(ids)
        return (
            {"t": float(t), "dt": float(dt), "outputs": list(outputs)},
            {"ids": ids, **self._boundary_arrays(boundary, ids.size)},
        )

    def get(self, ids: ArrayLike, fields: Iterable[str] = ("T_profile",)) -> dict[str, np.ndarray]:
        """Output fields of held particles without stepping (``T_profile`` has shape (n, M))."""
        return dict(self.call(Op.GET, {"fields": list(fields)}, {"ids": _ids(ids)}).arrays)

    def set(self, ids: ArrayLike, **boundary: ArrayLike) -> int:
        """Set held boundary values now; ``T_reset`` resets whole profiles."""
        ids = _ids(ids)
        arrays = {"ids": ids, **self._boundary_arrays(boundary, ids.size)}
        return self.call(Op.SET, {}, arrays).params["n"]

    def _boundary_arrays(self, boundary: dict[str, ArrayLike], n: int) -> dict[str, np.ndarray]:
        """Boundary values as float64 arrays; scalars of per-species fields fill (n, G)."""
        gas = len((self.scene or {}).get("gas_species", ()))
        out = {}
        for name, value in boundary.items():
            if name in SPECIES_FIELDS and np.ndim(value) == 0 and gas:
                out[name] = np.full((n, gas), float(value))
            else:
                out[name] = _floats(value, n)
        return out

    def checkpoint(self, name: str | None = None) -> dict[str, Any]:
        """Have the server write its whole particle state to a checkpoint file now.

        Parameters
        ----------
        name : str, optional
            A plain file name ending in ``.npz`` (no ``/``, no ``..``) inside the
            directory of the server's ``--checkpoint`` file; an existing file of that
            name is replaced only if it is a checkpoint. Default: the server's
            ``--checkpoint`` file. A server without ``--checkpoint`` writes none.

        Returns
        -------
        dict
            ``path`` (absolute), ``particles``, ``bytes`` (file size), ``seconds`` (write time).

        """
        params = {} if name is None else {"name": name}
        return self.call(Op.CHECKPOINT, params).params

    def stats(self) -> dict[str, Any]:
        """Server counters: particles, steps, solve vs transport time, integrator choices."""
        return self.call(Op.STATS).params

    def ping(self) -> dict[str, Any]:
        """Liveness check."""
        return self.call(Op.PING).params

    def shutdown(self) -> None:
        """Ask the server to stop."""
        self.call(Op.SHUTDOWN)


class PendingStep:
    """A step sent by :meth:`Client.step_start` whose reply has not been fetched yet.

    ``info``: the reply's params (``methods``, ``solve_time``, ...) once received.
    """

    def __init__(self, client: Client, request: Request, frames: list) -> None:
        self._client, self._request, self._frames = client, request, frames
        self.info: dict[str, Any] = {}
        self._outputs: dict[str, np.ndarray] | None = None
        self._error: BaseException | None = None
        self._received = False

    def done(self) -> bool:
        """Whether the reply has been received (or is waiting in the socket)."""
        return self._received or bool(self._client.socket.poll(0, zmq.POLLIN))

    def result(self) -> dict[str, np.ndarray]:
        """The outputs, as :meth:`Client.step` returns them; raises what it would raise."""
        self._settle()
        if self._error is not None:
            raise self._error
        return self._outputs

    def _settle(self) -> None:
        """Receive the reply (once), keeping the outputs or the error."""
        if self._received:
            return
        client = self._client
        try:
            reply = client._receive(self._request, self._frames)
        except (ParscaleError, ClientTimeout) as err:
            self._error = err
        else:
            client.last_step_info = self.info = reply.params
            self._outputs = dict(reply.arrays)
        self._received, self._frames = True, None
        if client._pending is self:
            client._pending = None


def _area_size(need: int) -> int:
    """An area for ``need`` bytes with room to grow: a power of two, at least 1 MiB."""
    return max(SEGMENT_MIN_BYTES, 1 << (max(int(need * 1.25), 1) - 1).bit_length())


def _check_routing_id(routing_id: bytes | None) -> bytes | None:
    if routing_id is None:
        return None
    if not isinstance(routing_id, bytes) or not 1 <= len(routing_id) <= 255 or routing_id[0] == 0:
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"expected 1 to 255 bytes not starting with a zero byte, got {routing_id!r}",
            "routing_id",
        )
    return routing_id


def _curve_key(
    value: bytes | str | os.PathLike, field: str, secret: bool
) -> tuple[bytes, bytes | None]:
    """A Z85 key given as such, or the (public, secret) keys of a certificate file."""
    if isinstance(value, bytes | str) and len(value) == 40 and not os.path.exists(value):
        key = value.encode() if isinstance(value, str) else value
        return (b"", key) if secret else (key, None)
    try:
        public, secret_key = zmq.auth.load_certificate(value)
    except (OSError, ValueError) as exc:
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"expected a 40-character Z85 key or a certificate file, got {value!r} ({exc})",
            field,
        ) from None
    if secret and secret_key is None:
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"expected a secret certificate file (NAME.key_secret), got the public one {value!r}",
            field,
        )
    return public, secret_key


def _curve_keys(server_key, secret_key, public_key) -> tuple[bytes, bytes, bytes] | None:
    """(server public, client public, client secret) Z85 keys, or None without CURVE."""
    if server_key is None:
        if secret_key is not None or public_key is not None:
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                "expected the server's public key too, got only client keys",
                "curve_server_key",
            )
        return None
    if secret_key is None:
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            "expected this client's secret key or certificate file with curve_server_key, got none",
            "curve_secret_key",
        )
    server, _ = _curve_key(server_key, "curve_server_key", secret=False)
    own_public, own_secret = _curve_key(secret_key, "curve_secret_key", secret=True)
    if public_key is not None:
        own_public = public_key.encode() if isinstance(public_key, str) else public_key
    if len(own_public) != 40:
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"expected this client's 40-character Z85 public key, got {own_public!r}",
            "curve_public_key",
        )
    return server, own_public, own_secret


def _ids(ids: ArrayLike) -> np.ndarray:
    arr = np.asarray(ids)
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ParscaleError(
            ErrorCode.SHAPE_MISMATCH, f"expected integer ids, got {arr.dtype}", "ids"
        )
    return np.ascontiguousarray(arr.astype(np.int64, copy=False).ravel())


#: Boundary fields with one column per gas species.
SPECIES_FIELDS = frozenset(name for name, f in BOUNDARY_FIELDS.items() if f.shape == "n,G")


def _floats(value: ArrayLike, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    return np.full(n, float(arr)) if arr.ndim == 0 else np.ascontiguousarray(arr)
