"""Build and load the ``fix parscale`` shim (``native/fix_parscale.cpp``) for LIGGGHTS 3.8.

The shim is compiled once per source version, at first use, against Debian's
``libliggghts-dev`` headers with Open MPI's compiler wrapper (``mpicxx``, package
``libopenmpi-dev``; it calls ``g++``), into a cache directory
(``$PARSCALE_NATIVE_CACHE``, default ``~/.cache/parscale``) named by the hash of the
source and the command. Several MPI ranks building at once each compile to a temporary
file and rename it into place, so the first to finish wins and none reads a half-written
library.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

#: The shim's C++ source, shipped with the package.
SOURCE = Path(__file__).with_name("native") / "fix_parscale.cpp"
#: Where LIGGGHTS' headers are (Debian package libliggghts-dev).
INCLUDE = Path("/usr/include/liggghts")
#: Debian packages the build needs.
PACKAGES = "g++ libliggghts-dev libopenmpi-dev"
#: The callback type the fix calls: (ctx, event, elapsed s) -> 0 ok.
CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_int, ctypes.c_double)
#: Event codes of the callback (fix_parscale.cpp's PARSCALE_SETUP / _COUPLE / _CHECKPOINT /
#: _COLLECT): COUPLE sends an interval to the server, COLLECT (the next step, or at once)
#: writes its answer into the atoms.
SETUP, COUPLE, CHECKPOINT, COLLECT = 1, 2, 3, 4


class NativeBuildError(RuntimeError):
    """The shim cannot be built or loaded here (a package missing, a compiler error)."""


def cache_dir() -> Path:
    """The directory built shims are kept in."""
    env = os.environ.get("PARSCALE_NATIVE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "parscale"


def build_command(source: Path, output: Path) -> list[str]:
    """The compiler command line that builds ``source`` into the shared library ``output``."""
    return [
        "mpicxx",
        "-O2",
        "-std=c++11",
        "-shared",
        "-fPIC",
        f"-I{INCLUDE}",
        str(source),
        "-o",
        str(output),
        "-l:libliggghts.so.3",
    ]


def build(source: Path = SOURCE) -> Path:
    """The shim's shared library, compiled now unless the cache holds this version.

    Returns
    -------
    Path
        The ``.so`` file.

    Raises
    ------
    NativeBuildError
        If ``mpicxx`` or the LIGGGHTS headers are missing, or the compiler fails (its
        output is in the message).

    """
    text = source.read_bytes()
    key = hashlib.sha256(text + " ".join(build_command(Path(), Path())).encode()).hexdigest()
    library = cache_dir() / f"libfix_parscale-{key[:16]}.so"
    if library.is_file():
        return library
    missing = [
        what
        for what, ok in (
            ("mpicxx", shutil.which("mpicxx") is not None),
            (str(INCLUDE / "modify.h"), (INCLUDE / "modify.h").is_file()),
        )
        if not ok
    ]
    if missing:
        raise NativeBuildError(
            f"cannot build fix parscale: {', '.join(missing)} not found (Debian: apt-get "
            f"install --no-install-recommends {PACKAGES})"
        )
    library.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=library.parent)
    os.close(fd)
    try:
        proc = subprocess.run(build_command(source, Path(tmp)), capture_output=True, text=True)
        if proc.returncode != 0:
            raise NativeBuildError(
                f"building fix parscale failed ({' '.join(build_command(source, library))}):\n"
                + (proc.stderr or proc.stdout)[-4000:]
            )
        os.replace(tmp, library)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return library


def load() -> ctypes.CDLL:
    """Build if needed, load the shim (after ``libliggghts.so.3``) and declare its C API."""
    lib = ctypes.CDLL(str(build()), mode=ctypes.RTLD_GLOBAL)
    vp, ip, dp = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    for name, args, res in (
        ("parscale_register", [vp, CALLBACK, vp, ip], ip),
        ("parscale_set_error", [ctypes.c_char_p], None),
        ("parscale_couple_every", [vp], ip),
        ("parscale_time", [vp, ctypes.POINTER(ip)], dp),
        ("parscale_fixes", [vp], ctypes.c_char_p),
        ("parscale_peratomtype", [vp, ctypes.c_char_p, ip], dp),
        ("parscale_last_run", [vp, ctypes.POINTER(dp)], None),
        ("parscale_rank", [vp], ip),
        ("parscale_nprocs", [vp], ip),
        ("parscale_allreduce_sum", [vp, ctypes.POINTER(dp), ip], None),
        (
            "parscale_allgather_ids",
            [vp, ctypes.POINTER(ip), ip, ctypes.POINTER(ctypes.POINTER(ip))],
            ip,
        ),
        ("parscale_free", [vp], None),
        ("parscale_finalize", [], None),
    ):
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, res
    return lib
