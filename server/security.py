"""CURVE authentication and encryption of the server's socket (optional; off by default).

Loopback TCP and ``ipc://`` need none of this. A server reachable from other machines
should run with CURVE: every connection is encrypted, and only clients whose public
key is in an allow-list directory may talk to it. Keys are ZeroMQ certificate files
(:func:`zmq.auth.create_certificates`): ``NAME.key`` holds the public key and may be
copied anywhere, ``NAME.key_secret`` holds both keys and stays with its owner.

A client with a key not in the directory, or without CURVE, never completes the
handshake: it gets no reply at all (its requests are never read), and the server
goes on serving everyone else. The directory is read once at start; restart the
server to change it.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
from parscale.protocol.errors import ErrorCode, ParscaleError
from zmq.auth.thread import ThreadAuthenticator

log = logging.getLogger("parscale.server")


def _config_error(message: str, field: str) -> ParscaleError:
    return ParscaleError(ErrorCode.CONFIG, message, field)


def write_keypair(directory: str | os.PathLike, name: str) -> tuple[Path, Path]:
    """Write a new CURVE keypair ``DIR/NAME.key`` (public) and ``DIR/NAME.key_secret``.

    Parameters
    ----------
    directory : path
        Where to write (created if missing).
    name : str
        Base name of the two files, e.g. ``"server"`` or ``"rank0"``.

    Returns
    -------
    (Path, Path)
        The public and the secret certificate file; the secret one is readable by
        its owner only.

    Raises
    ------
    ParscaleError
        CONFIG if the name is not a plain file name or either file exists already.

    """
    if not name or Path(name).name != name or name.startswith("."):
        raise _config_error(f"expected a plain file name, got {name!r}", "name")
    directory = Path(directory)
    public, secret = directory / f"{name}.key", directory / f"{name}.key_secret"
    for path in (public, secret):
        if path.exists():
            raise _config_error(f"{path} exists already; not overwriting a key", "name")
    directory.mkdir(parents=True, exist_ok=True)
    public_file, secret_file = zmq.auth.create_certificates(directory, name)
    os.chmod(secret_file, 0o600)
    return Path(public_file), Path(secret_file)


@dataclass(frozen=True)
class CurveServerKeys:
    """The server's keypair and the directory of allowed client public keys."""

    public: bytes
    secret: bytes
    allowed: Path

    @classmethod
    def load(
        cls, secret_file: str | os.PathLike | None, allowed_dir: str | os.PathLike | None
    ) -> CurveServerKeys:
        """Read the server's secret certificate and check the allow-list directory.

        Raises
        ------
        ParscaleError
            CONFIG naming ``curve_secret_key`` or ``curve_allowed``: only one of the two
            given, an unreadable certificate, one without a secret key, a missing
            directory, or one that holds no public key (a server that would refuse every
            client).

        """
        for value, field, other in (
            (secret_file, "curve_secret_key", "curve_allowed"),
            (allowed_dir, "curve_allowed", "curve_secret_key"),
        ):
            if value is None:
                raise _config_error(
                    f"CURVE needs both {field} and {other}, got only {other}", field
                )
        try:
            public, secret = zmq.auth.load_certificate(secret_file)
        except (OSError, ValueError) as exc:
            raise _config_error(
                f"expected a CURVE certificate file, got {exc}", "curve_secret_key"
            ) from None
        if secret is None:
            raise _config_error(
                f"expected the secret certificate (NAME.key_secret), got "
                f"{secret_file}, which holds only a public key",
                "curve_secret_key",
            )
        allowed = Path(allowed_dir)
        if not allowed.is_dir():
            raise _config_error(
                f"expected a directory of client public keys, got {allowed}", "curve_allowed"
            )
        keys = sorted(allowed.glob("*.key"))
        if not keys:
            raise _config_error(
                f"expected client public keys (*.key) in {allowed}, found "
                "none: every client would be refused",
                "curve_allowed",
            )
        return cls(public, secret, allowed)


def enable_curve_server(
    context: zmq.Context, socket: zmq.Socket, keys: CurveServerKeys
) -> ThreadAuthenticator:
    """Make ``socket`` a CURVE server that admits only the allowed client keys.

    Call before the socket binds. Starts a ZAP authenticator thread on ``context``
    (stop it with :meth:`~zmq.auth.thread.ThreadAuthenticator.stop` before the
    context is terminated).

    Returns
    -------
    ThreadAuthenticator
        The running authenticator.

    """
    auth = ThreadAuthenticator(context, log=logging.getLogger("parscale.server.auth"))
    auth.start()
    auth.configure_curve(domain="*", location=str(keys.allowed))
    socket.curve_secretkey = keys.secret
    socket.curve_publickey = keys.public
    socket.curve_server = True
    n = len(list(keys.allowed.glob("*.key")))
    log.info(
        "CURVE on: server public key %s, %d allowed client key(s) from %s",
        keys.public.decode(),
        n,
        keys.allowed,
    )
    return auth
