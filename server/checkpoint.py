"""Checkpoints: a server's whole particle state in one documented ``.npz`` file.

The layout is specified in ``server/CHECKPOINT.md``: an uncompressed numpy ``.npz``
archive (``np.savez``) whose member ``header`` is a uint8 array holding UTF-8 JSON
(metadata and the scene as its TOML mapping), next to one plain array per state
field. Nothing is pickled on writing and nothing unpickled on reading
(``allow_pickle=False``).

Writing is atomic: a temporary file in the target's directory is written, flushed
and fsynced, renamed over the target with ``os.replace``, and the directory is
fsynced. A reader sees the previous file or the new one, never a part of one; a
write that fails leaves the previous file untouched and removes its temporary file.

Pure: files and numpy, no sockets.
"""

from __future__ import annotations

import contextlib
import copy
import errno
import functools
import json
import os
import re
import secrets
import stat
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import IO, Any

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.messages import PROTOCOL_VERSION
from parscale.server.bindings import MODELS, STATE_DECLARATIONS
from parscale.server.integrators import INTEGRATORS
from parscale.server.models.species import SPECIES_BOUNDARY_DEFAULTS
from parscale.server.records import SystemState
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

#: Value of the header's ``format`` key.
FORMAT = "parscale-checkpoint"
#: Layout version; bump on any change of header keys or arrays. Readers refuse others.
FORMAT_VERSION = 1
#: A zip archive (and so every ``.npz``) starts with these bytes.
ZIP_MAGIC = b"PK\x03\x04"

#: Header keys (the JSON object in the ``header`` member): name -> meaning.
HEADER_KEYS: dict[str, str] = {
    "format": f'always "{FORMAT}"',
    "format_version": f"layout version, an int ({FORMAT_VERSION}); a reader refuses others",
    "protocol_version": "wire protocol version of the server that wrote the file (information)",
    "parscale_version": "parscale package version that wrote the file (information)",
    "created": "UTC time of writing, ISO 8601",
    "integrator": "integrator in use: auto, exact, cvode, lumped or rosenbrock (after any "
    "`--integrator` override), or shrinking_core (isothermal shrinking-core "
    "scenes)",
    "scene": "the scene as its TOML mapping, a JSON object; rebuilt with `Scene.from_dict`",
    "particles": "number of particles n",
    "nodes": "radial nodes M of the scene",
    "boundary_fields": "names of the held boundary fields, one `boundary.<name>` array each",
    "counters": "`steps`, `particle_steps`, `methods` (map), `integrator_totals` (map), "
    "for `stats`",
}


@dataclass(frozen=True)
class ArraySpec:
    """One member array of a checkpoint (``shape`` uses n particles, M nodes)."""

    dtype: str
    shape: str
    unit: str
    doc: str
    required: bool = True


def _state_specs() -> dict[str, ArraySpec]:
    """The ``state.<name>`` rows, generated from the declared per-particle arrays."""
    specs = {}
    for name, a in STATE_DECLARATIONS.items():
        shape = "(" + ",".join(("n", *map(str, a.shape))) + ("," if not a.shape else "") + ")"
        where = f"{a.scenes}: " if a.scenes else ""
        specs[name] = ArraySpec(
            "<f8", shape, a.unit, f"{where}{a.doc} ({a.initial:g} if absent)", required=False
        )
    return specs


#: Member arrays, in writing order; ``boundary.<name>`` stands for one per boundary field.
ARRAYS: dict[str, ArraySpec] = {
    "header": ArraySpec("|u1", "(b,)", "", "UTF-8 JSON object with the header keys"),
    "ids": ArraySpec("<i8", "(n,)", "", "global particle ids, in the server's row order"),
    "radius": ArraySpec("<f8", "(n,)", "m", "particle radius"),
    "time": ArraySpec("<f8", "(n,)", "s", "each particle's own time"),
    "T": ArraySpec("<f8", "(n,M)", "K", "node temperatures, centre first"),
    "Q_surface": ArraySpec(
        "<f8", "(n,)", "W", "mean heat flow into the particle over its last step"
    ),
    "boundary.<name>": ArraySpec(
        "<f8",
        "(n,) or (n,G)",
        "of the field",
        "held value of the boundary field named after the dot "
        "(protocol/README.md §5); (n,G) for per-gas-species fields",
    ),
    **{f"state.{name}": spec for name, spec in _state_specs().items()},
    "integrator.exact_cache": ArraySpec(
        "<f8",
        "(c,3)",
        "s, m, W/(m^2 K)",
        "(dt, radius, h) of the exact propagator classes cached, least recently used first",
        required=False,
    ),
    "integrator.auto_choice": ArraySpec(
        "<f8",
        "(5,)",
        "1",
        "what steers `auto`'s next choices: ros2's internal steps per "
        "particle-step when it last ran, the steps batch CVODE has run since ros2 took too "
        "many, the steps to wait before ros2 is tried again; then, as a record that steers "
        "nothing, the fraction of particles skipped or lumped when it last looked, and "
        "the steps since",
        required=False,
    ),
    "integrator.auto_last_keys": ArraySpec(
        "<f8",
        "(k,2)",
        "m, W/(m^2 K)",
        "(radius, h) of the classes `auto` saw in its last step",
        required=False,
    ),
}
_INTEGRATOR_PREFIX = "integrator."
_BOUNDARY_PREFIX = "boundary."
_STATE_PREFIX = "state."


@dataclass(frozen=True)
class CheckpointInfo:
    """What a write did: absolute ``path``, ``particles`` written, ``bytes``, ``seconds``."""

    path: Path
    particles: int
    bytes: int
    seconds: float


@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint read and validated: its ``header`` (dict), ``scene`` and ``state``."""

    path: Path
    header: dict[str, Any]
    scene: Scene
    state: SystemState


# ---------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------


def write_checkpoint(path: str | os.PathLike, system: ParticleSystem) -> CheckpointInfo:
    """Write the whole state of ``system`` to ``path`` atomically.

    Raises
    ------
    ParscaleError
        INVALID_VALUE with field ``path`` when the file cannot be written (any
        previous file at ``path`` is then unchanged); CONFIG when the scene has no
        source mapping to write back.

    """
    start = time.perf_counter()
    path = file_path(path)
    state = system.export_state()
    arrays = _arrays(system, state)
    try:
        size = atomic_write(path, lambda f: np.savez(f, allow_pickle=False, **arrays))
    except NotDurableError as exc:
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"checkpoint {path} was written, but "
            f"fsync of its directory failed: {exc.strerror or exc}; it may "
            "not survive a power loss",
            "path",
        ) from None
    except OSError as exc:
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"cannot write checkpoint {path}: {exc.strerror or exc}; any "
            "previous file there is unchanged",
            "path",
        ) from None
    return CheckpointInfo(path, int(state.ids.size), size, time.perf_counter() - start)


def file_path(path: str | os.PathLike) -> Path:
    """``path`` made absolute; INVALID_VALUE (field ``path``) if empty or holding a NUL byte."""
    text = os.fspath(path)
    if not text or "\0" in str(text):
        raise ParscaleError(ErrorCode.INVALID_VALUE, f"expected a file path, got {text!r}", "path")
    return Path(os.path.abspath(text))


def _arrays(system: ParticleSystem, state: SystemState) -> dict[str, np.ndarray]:
    scene = system.scene
    if not scene.source:
        raise ParscaleError(
            ErrorCode.CONFIG,
            "the scene was not built from a mapping "
            "(Scene.from_dict); there is no scene to write back",
            "scene",
        )
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "protocol_version": PROTOCOL_VERSION,
        "parscale_version": _package_version(),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "integrator": state.integrator,
        "scene": _explicit_grid(scene),
        "particles": int(state.ids.size),
        "nodes": scene.grid.nodes,
        "boundary_fields": list(state.boundary),
        "counters": state.counters,
    }
    try:
        text = json.dumps(header, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError) as exc:
        raise ParscaleError(
            ErrorCode.CONFIG, f"the scene mapping cannot be written as JSON: {exc}", "scene"
        ) from None
    f8 = "<f8"  # no copy on little-endian hosts
    arrays = {
        "header": np.frombuffer(text.encode("utf-8"), np.uint8),
        "ids": np.asarray(state.ids, "<i8"),
        "radius": np.asarray(state.radius, f8),
        "time": np.asarray(state.time, f8),
        "T": np.asarray(state.T, f8),
        "Q_surface": np.asarray(state.Q_surface, f8),
    }
    arrays.update({_BOUNDARY_PREFIX + k: np.asarray(v, f8) for k, v in state.boundary.items()})
    arrays.update({_STATE_PREFIX + k: np.asarray(v, f8) for k, v in state.extras.items()})
    arrays.update(
        {_INTEGRATOR_PREFIX + k: np.asarray(v, f8) for k, v in state.integrator_state.items()}
    )
    return arrays


class NotDurableError(OSError):
    """The new file replaced the old one, but the directory could not be fsynced."""


def atomic_write(path: Path, fill: Callable[[IO[bytes]], object]) -> int:
    """Write ``path`` through ``fill(file)`` atomically; return the size in bytes.

    ``fill`` writes into a temporary file next to ``path`` (same file system, so the
    rename is atomic); then flush, fsync, ``os.replace`` and an fsync of the
    directory make the new file durable. On any failure up to the rename the
    temporary file is removed and ``path`` keeps its previous content; a failed
    fsync of the directory after it raises :class:`NotDurableError`.
    """
    directory = path.parent
    fd, tmp = _create_temporary(directory, path.name)
    try:
        with os.fdopen(fd, "wb") as f:
            fill(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    try:
        _fsync_directory(directory)
    except OSError as exc:
        raise NotDurableError(exc.errno, exc.strerror) from exc
    return path.stat().st_size


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as exc:  # some file systems cannot fsync a directory: nothing more to do
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def _create_temporary(directory: Path, name: str) -> tuple[int, Path]:
    """Create a new file ``.NAME.<random>.tmp`` in ``directory``, mode 0666 less the umask."""
    for _ in range(100):
        tmp = directory / f".{name}.{secrets.token_hex(6)}.tmp"
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temporary file name", str(directory))


@functools.cache
def _package_version() -> str:
    try:
        return metadata.version("parscale")
    except metadata.PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "unknown"


# ---------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------


def read_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read and validate a checkpoint completely (header, arrays, scene, values).

    Raises
    ------
    ParscaleError
        CONFIG with ``field`` = the file's path and a message saying what is wrong
        (not found, not an ``.npz``, truncated or corrupt, missing or unknown member,
        wrong dtype or shape, invalid scene or values, another format version).

    """
    path = Path(path)

    def fail(message: str) -> ParscaleError:
        return ParscaleError(ErrorCode.CONFIG, message, str(path))

    members = _load_members(path, fail)
    header = _read_header(members.pop("header", None), fail)
    n, m = header["particles"], header["nodes"]
    boundary = header["boundary_fields"]
    try:
        scene = Scene.from_dict(_grid_of_older_files(header["scene"]))
    except ParscaleError as err:
        raise fail(f"the stored scene is invalid: {err}") from None
    if scene.grid.nodes != m:
        raise fail(f"header says {m} nodes but the stored scene has {scene.grid.nodes}")
    gas = len(scene.gas_names)
    expected = {
        "ids": (n,),
        "radius": (n,),
        "time": (n,),
        "T": (n, m),
        "Q_surface": (n,),
        **{
            _BOUNDARY_PREFIX + b: (n, gas) if b in SPECIES_BOUNDARY_DEFAULTS else (n,)
            for b in boundary
        },
    }
    try:
        binding = MODELS[scene.model_name](scene, header["integrator"])
    except ParscaleError as err:
        raise fail(f"the stored integrator cannot run the stored scene: {err}") from None
    sizes = binding.sizes()
    for name, a in binding.model_arrays().items():  # the family's: required
        expected[_STATE_PREFIX + name] = (n, *a.shape)
    for name, a in STATE_DECLARATIONS.items():  # the rest where present (absent
        key = _STATE_PREFIX + name  # from older files, or another
        if (
            key in members
            and key not in expected
            and all(not isinstance(d, str) or d in sizes for d in a.shape)
        ):  # integrator's)
            expected[key] = (n, *a.sized(sizes).shape)
    for name in members:
        known = name in expected or name.startswith(_INTEGRATOR_PREFIX) and name in ARRAYS
        if not known:
            raise fail(f"unknown array {name!r}; expected: {', '.join(expected)}")
    for name, shape in expected.items():
        if name not in members:
            raise fail(f"array {name!r} is missing")
        spec = ARRAYS.get(name, ARRAYS["boundary.<name>"])
        _check_array(name, members[name], spec.dtype, shape, fail)
    if "integrator.auto_choice" in members:
        _check_array("integrator.auto_choice", members["integrator.auto_choice"], "<f8", (5,), fail)
    for name, width in (("integrator.exact_cache", 3), ("integrator.auto_last_keys", 2)):
        if name in members:
            rows = members[name].shape[0] if members[name].ndim else 0
            _check_array(name, members[name], "<f8", (rows, width), fail)
    state = SystemState(
        ids=members["ids"],
        radius=members["radius"],
        time=members["time"],
        T=members["T"],
        Q_surface=members["Q_surface"],
        boundary={b: members[_BOUNDARY_PREFIX + b] for b in boundary},
        integrator=header["integrator"],
        integrator_state={
            k[len(_INTEGRATOR_PREFIX) :]: v
            for k, v in members.items()
            if k.startswith(_INTEGRATOR_PREFIX)
        },
        counters=header["counters"],
        extras={
            "E_resize": np.zeros(n),
            **{
                k[len(_STATE_PREFIX) :]: v
                for k, v in members.items()
                if k.startswith(_STATE_PREFIX)
            },
        },
    )
    return Checkpoint(path, header, scene, state)


def restore_system(path: str | os.PathLike, integrator: str | None = None) -> ParticleSystem:
    """A :class:`ParticleSystem` holding the state of checkpoint ``path``.

    ``integrator`` overrides the stored integrator (results then differ from an
    uninterrupted run). Raises ParscaleError (CONFIG, field = the path) naming what
    is wrong; nothing is returned half-built.
    """
    ckpt = read_checkpoint(path)
    try:
        return ParticleSystem.from_state(ckpt.scene, ckpt.state, integrator)
    except ParscaleError as err:
        name = {"T_initial": "T"}.get(err.field, err.field)  # add() names T T_initial
        raise ParscaleError(
            ErrorCode.CONFIG,
            f"the stored state is invalid: array {name!r}: [{err.code.name}] {err.message}",
            str(ckpt.path),
            err.ids,
        ) from None


def _load_members(path: Path, fail: Callable[[str], ParscaleError]) -> dict[str, np.ndarray]:
    try:
        with open(path, "rb") as f:
            magic = f.read(len(ZIP_MAGIC))
    except FileNotFoundError:
        raise fail("checkpoint file not found") from None
    except OSError as exc:
        raise fail(f"cannot read the checkpoint: {exc.strerror or exc}") from None
    if magic != ZIP_MAGIC:
        raise fail(
            f"not a .npz archive (expected the zip signature {ZIP_MAGIC!r}, got "
            f"{magic!r}); empty, truncated at the start or not a checkpoint"
        )
    members = {}
    try:
        with np.load(path, allow_pickle=False) as npz:
            for name in npz.files:
                try:
                    members[name] = npz[name]
                except ValueError as exc:  # object arrays (pickle) and bad .npy headers
                    raise fail(f"array {name!r} cannot be read: {exc}") from None
    except ParscaleError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise fail(f"truncated or corrupt .npz archive: {type(exc).__name__}: {exc}") from None
    return members


def _read_header(raw: np.ndarray | None, fail: Callable[[str], ParscaleError]) -> dict[str, Any]:
    if raw is None:
        raise fail("no 'header' array: not a parscale checkpoint")
    if raw.dtype.str != "|u1" or raw.ndim != 1:
        raise fail(
            f"array 'header': expected dtype |u1 and shape (b,), got {raw.dtype.str} {raw.shape}"
        )
    try:
        header = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise fail(f"the header is not valid UTF-8 JSON: {exc}") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        got = header.get("format") if isinstance(header, dict) else type(header).__name__
        raise fail(f"not a parscale checkpoint: header format is {got!r}, expected {FORMAT!r}")
    version = header.get("format_version")
    if version != FORMAT_VERSION or isinstance(version, bool):
        newer = isinstance(version, int) and version > FORMAT_VERSION
        raise fail(
            f"format version {version!r}"
            + (" (written by a newer parscale)" if newer else "")
            + f"; this parscale reads format version {FORMAT_VERSION}"
        )
    for key in header:
        if key not in HEADER_KEYS:
            raise fail(f"unknown header key {key!r}")
    for key in HEADER_KEYS:
        if key not in header:
            raise fail(f"header key {key!r} is missing")
    checks = {
        "particles": lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
        "nodes": lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1,
        "integrator": lambda v: v in ("auto", *INTEGRATORS),
        "scene": lambda v: isinstance(v, dict),
        "boundary_fields": lambda v: (
            isinstance(v, list) and all(isinstance(b, str) for b in v) and len(set(v)) == len(v)
        ),
        "counters": _valid_counters,
    }
    for key, ok in checks.items():
        if not ok(header[key]):
            raise fail(f"header key {key!r} has an invalid value {header[key]!r}")
    return header


def _explicit_grid(scene: Scene) -> dict[str, Any]:
    """The scene's mapping with its grid's scheme and node count written out.

    A file then means the same grid whatever the defaults of the parscale reading it.
    """
    mapping = copy.deepcopy(dict(scene.source))
    grid = dict(mapping.get("grid", {}))
    grid.update(scheme=scene.grid.scheme, nodes=scene.grid.nodes)
    mapping["grid"] = grid
    return mapping


def _grid_of_older_files(mapping: dict[str, Any]) -> dict[str, Any]:
    """The stored scene, with ``grid.scheme = "fv"`` where the file names no scheme.

    Files that name no scheme come from parscale before per-model defaults, whose
    default was finite volumes; newer files always name it (:func:`_explicit_grid`).
    """
    grid = mapping.get("grid")
    if isinstance(grid, dict) and "scheme" not in grid:
        return {**mapping, "grid": {**grid, "scheme": "fv"}}
    return mapping


def _valid_counters(value: Any) -> bool:
    def count(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    def counts(v: Any) -> bool:
        return isinstance(v, dict) and all(count(x) for x in v.values())

    return (
        isinstance(value, dict)
        and set(value) == {"steps", "particle_steps", "methods", "integrator_totals"}
        and count(value["steps"])
        and count(value["particle_steps"])
        and counts(value["methods"])
        and counts(value["integrator_totals"])
    )


def _check_array(
    name: str,
    value: np.ndarray,
    dtype: str,
    shape: tuple[int, ...],
    fail: Callable[[str], ParscaleError],
) -> None:
    if value.dtype.str != dtype:
        raise fail(f"array {name!r}: expected dtype {dtype}, got {value.dtype.str}")
    if value.shape != shape:
        raise fail(f"array {name!r}: expected shape {shape}, got {value.shape}")


# ---------------------------------------------------------------------------
# the server's policy: where and when
# ---------------------------------------------------------------------------


#: Names a ``checkpoint`` request may give: a plain ``.npz`` file name, no separators,
#: not starting with a dot (temporary files do), at most 128 characters.
NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]{0,123}\.npz\Z")
#: The temporary files :func:`atomic_write` creates: ``.NAME.<12 hex digits>.tmp``.
TEMPORARY_PATTERN = re.compile(r"\.(?P<name>.+)\.[0-9a-f]{12}\.tmp\Z")


def checkpoint_name(name: object) -> str:
    """``name`` if it is a valid checkpoint file name (:data:`NAME_PATTERN`), else INVALID_VALUE.

    No path ever comes from the wire: a request names at most a file inside the
    directory of the server's ``--checkpoint`` file.
    """
    if not isinstance(name, str) or NAME_PATTERN.match(name) is None or ".." in name:
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            "expected a plain file name ending in "
            "'.npz' (letters, digits, '_', '-', '.'; no '/', no '..', not "
            f"starting with '.'; at most 128 characters), got {name!r}",
            "name",
        )
    return name


def is_checkpoint_file(path: Path) -> bool:
    """Whether ``path`` is a regular file of this user holding a parscale checkpoint header.

    Only such a file may be replaced by a named ``checkpoint`` request. Reads the
    archive's directory and its ``header`` member, nothing else; never raises.
    """
    try:
        info = path.lstat()
        if not stat.S_ISREG(info.st_mode) or info.st_uid != os.geteuid():
            return False
        with open(path, "rb") as f:
            if f.read(4) != ZIP_MAGIC:
                return False
            with zipfile.ZipFile(f) as archive:
                member = archive.getinfo("header.npy")
                if member.file_size > 1 << 26:
                    return False
                with archive.open(member) as raw:
                    header = np.lib.format.read_array(raw, allow_pickle=False)
        return json.loads(header.tobytes().decode("utf-8")).get("format") == FORMAT
    except Exception:  # anything unreadable is not one of ours
        return False


def remove_stale_temporaries(directory: Path, own: str = "") -> list[Path]:
    """Remove the temporary files of checkpoint writes killed in ``directory``.

    A write that is killed (SIGKILL, power loss) leaves its ``.NAME.<hex>.tmp``
    behind; only files of that pattern, for a valid checkpoint ``NAME`` or the
    server's own file name ``own``, regular and owned by this user, are removed.
    Call at start, before any write. Returns the files removed (a file that cannot
    be removed is skipped).
    """
    removed = []
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return removed
    for entry in entries:
        match = TEMPORARY_PATTERN.match(entry.name)
        if match is None or (match["name"] != own and NAME_PATTERN.match(match["name"]) is None):
            continue
        try:
            info = entry.stat(follow_symlinks=False)
            if stat.S_ISREG(info.st_mode) and info.st_uid == os.geteuid():
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except OSError:
            continue
    return removed


class Checkpointer:
    """Where and when a server writes checkpoints.

    Parameters
    ----------
    path : path-like, optional
        The server's checkpoint file (``--checkpoint``): periodic and final checkpoints,
        and the ``checkpoint`` operation without a ``name``, write here. Its directory
        is the only place a ``checkpoint`` request may write (:meth:`write`). Without
        it the server writes no checkpoints at all.
    every : int
        Write ``path`` after every ``every`` successful step requests (0: never
        periodically). Counted since the last write of ``path`` by any trigger; a
        failed write restarts the count too (the next attempt is ``every`` steps later).
        A step request that advanced no particle does not count.

    """

    def __init__(self, path: str | os.PathLike | None = None, every: int = 0) -> None:
        if isinstance(every, bool) or not isinstance(every, int) or every < 0:
            raise ParscaleError(
                ErrorCode.CONFIG, f"expected an int >= 0, got {every!r}", "--checkpoint-every"
            )
        if every and path is None:
            raise ParscaleError(
                ErrorCode.CONFIG,
                "periodic checkpoints need a file (--checkpoint FILE)",
                "--checkpoint-every",
            )
        self.path = None if path is None else Path(os.path.abspath(path))
        self.removed: list[Path] = []  # stale temporary files removed at start
        if self.path is not None:
            if self.path.is_dir():
                raise ParscaleError(
                    ErrorCode.CONFIG,
                    f"{self.path} is a directory; expected a file name",
                    "--checkpoint",
                )
            if not self.path.parent.is_dir():
                raise ParscaleError(
                    ErrorCode.CONFIG, f"directory {self.path.parent} does not exist", "--checkpoint"
                )
            self.removed = remove_stale_temporaries(self.path.parent, self.path.name)
        self.every = every
        self.written = 0
        self.failed = 0
        self.since = 0  # successful step requests since the last write of self.path
        self.last: CheckpointInfo | None = None

    @property
    def directory(self) -> Path | None:
        """The only directory checkpoints are written to (that of ``--checkpoint``)."""
        return None if self.path is None else self.path.parent

    def step_done(self, advanced: int = 1) -> None:
        """Count one successful step request that advanced ``advanced`` particles (0: none)."""
        if advanced:
            self.since += 1

    @property
    def due(self) -> bool:
        """Whether a periodic checkpoint should be written now."""
        return bool(self.every) and self.since >= self.every

    def target(self, name: object = None) -> Path:
        """The file a ``checkpoint`` request for ``name`` writes (None: the server's file).

        Raises
        ------
        ParscaleError
            INVALID_VALUE naming ``name``: no ``--checkpoint`` (the server writes no
            files), a name that is not a plain ``.npz`` file name, or a file of that
            name that exists and is not a checkpoint (never replaced).

        """
        if self.path is None:
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                "this server was started without --checkpoint FILE: it writes no checkpoint files",
                "name",
            )
        if name is None:
            return self.path
        target = self.path.parent / checkpoint_name(name)
        if target != self.path and os.path.lexists(target) and not is_checkpoint_file(target):
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                f"{name!r} exists in the checkpoint "
                f"directory {self.path.parent} and is not a parscale "
                "checkpoint of this user: not replaced; choose another "
                "name",
                "name",
            )
        return target

    def write(self, system: ParticleSystem, name: object = None) -> CheckpointInfo:
        """Write a checkpoint to the file :meth:`target` names; raises ParscaleError."""
        target = self.target(name)
        own = target == self.path
        try:
            info = write_checkpoint(target, system)
        except ParscaleError:
            self.failed += 1
            if own:
                self.since = 0
            raise
        self.written += 1
        self.last = info
        if own:
            self.since = 0
        return info

    def summary(self) -> dict[str, Any]:
        """Counters for ``stats``."""
        last = self.last
        return {
            "path": None if self.path is None else str(self.path),
            "every": self.every,
            "stale_removed": len(self.removed),
            "written": self.written,
            "failed": self.failed,
            "steps_since": self.since,
            "last_path": None if last is None else str(last.path),
            "last_seconds": None if last is None else last.seconds,
        }
