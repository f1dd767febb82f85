"""Checkpoints of a sharded server: one part file per shard and a manifest naming them.

A job checkpoint named ``NAME.npz`` (the ``--checkpoint`` file, or a request's
``name``) is written as

* ``NAME.part-RRRR-of-KKKK.npz``: shard R's particles, each an ordinary parscale
  checkpoint (``server/CHECKPOINT.md``: ``parscale serve --restore`` reads one alone);
* ``NAME.shards.json``: the manifest, written atomically after every part is on disk:
  ``format`` (``"parscale-sharded-checkpoint"``), ``format_version`` (1), ``shards``
  (K), ``created`` and ``parts``, one ``{"file", "particles", "bytes", "blake2b"}``
  per shard in rank order (the file name relative to the manifest, and the BLAKE2b-256
  hex digest of its bytes).

The manifest is the commit point: parts overwritten by a later, interrupted job
checkpoint no longer match its digests and are refused by name, never mixed. Restoring
(:func:`read_manifest`, then :func:`~parscale.server.shards.restore_share`) works for
any number of shards, also from a single-server checkpoint file.

Pure: files, JSON and numpy; no MPI, no sockets.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.checkpoint import CheckpointInfo, atomic_write

MANIFEST_FORMAT = "parscale-sharded-checkpoint"
MANIFEST_VERSION = 1
MANIFEST_SUFFIX = ".shards.json"


def part_path(target: Path, rank: int, shards: int) -> Path:
    """Shard ``rank``'s part of the job checkpoint ``target`` (``NAME.npz``)."""
    stem = target.name[: -len(".npz")] if target.name.endswith(".npz") else target.name
    return target.with_name(f"{stem}.part-{rank:04d}-of-{shards:04d}.npz")


def manifest_path(target: Path) -> Path:
    """The manifest of the job checkpoint ``target`` (``NAME.npz`` -> ``NAME.shards.json``)."""
    stem = target.name[: -len(".npz")] if target.name.endswith(".npz") else target.name
    return target.with_name(stem + MANIFEST_SUFFIX)


def digest(path: Path) -> str:
    """BLAKE2b-256 hex digest of the file's bytes."""
    h = hashlib.blake2b(digest_size=32)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_manifest(target: Path, parts: list[CheckpointInfo]) -> CheckpointInfo:
    """Write the manifest of ``parts`` (in rank order) next to them, atomically.

    Returns the job's info: the manifest path, all particles, all bytes (parts and
    manifest) and the slowest part's seconds.
    """
    path = manifest_path(target)
    manifest = {
        "format": MANIFEST_FORMAT,
        "format_version": MANIFEST_VERSION,
        "shards": len(parts),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "parts": [
            {
                "file": p.path.name,
                "particles": p.particles,
                "bytes": p.bytes,
                "blake2b": digest(p.path),
            }
            for p in parts
        ],
    }
    text = json.dumps(manifest, indent=1).encode()
    try:
        size = atomic_write(path, lambda f: f.write(text))
    except OSError as exc:
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"cannot write the manifest {path}: {exc.strerror or exc}; the previous one is kept",
            "name",
        ) from None
    return CheckpointInfo(
        path,
        sum(p.particles for p in parts),
        size + sum(p.bytes for p in parts),
        max(p.seconds for p in parts),
    )


@dataclass(frozen=True)
class Manifest:
    """A job checkpoint read: its ``path`` and the ``parts`` files in rank order."""

    path: Path
    parts: list[Path]
    digests: list[str]


def read_manifest(path: str | os.PathLike) -> Manifest:
    """Read a manifest (or treat a single checkpoint file as a job of one part).

    ``NAME.npz`` whose ``NAME.shards.json`` exists (and ``NAME.npz`` does not) means that
    manifest. Raises ParscaleError (CONFIG, field ``--restore``) naming what is wrong.
    """
    path = Path(os.path.abspath(path))
    if path.suffix == ".npz":
        if path.exists() or not manifest_path(path).exists():
            return Manifest(path, [path], [""])
        path = manifest_path(path)

    def fail(message: str) -> ParscaleError:
        return ParscaleError(ErrorCode.CONFIG, f"{path}: {message}", "--restore")

    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise fail("no such manifest") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise fail(f"not a readable JSON manifest: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise fail(f"not a sharded checkpoint manifest (expected format {MANIFEST_FORMAT!r})")
    if manifest.get("format_version") != MANIFEST_VERSION:
        raise fail(
            f"format version {manifest.get('format_version')!r}; expected {MANIFEST_VERSION}"
        )
    parts = manifest.get("parts")
    if not isinstance(parts, list) or not parts or len(parts) != manifest.get("shards"):
        raise fail("expected one entry in 'parts' per shard")
    files, digests = [], []
    for entry in parts:
        name = entry.get("file") if isinstance(entry, dict) else None
        if not isinstance(name, str) or "/" in name or name.startswith("."):
            raise fail(f"expected a plain part file name, got {name!r}")
        files.append(path.with_name(name))
        digests.append(str(entry.get("blake2b", "")))
    return Manifest(path, files, digests)


def check_part(manifest: Manifest, index: int) -> Path:
    """Part ``index``'s file, refused (CONFIG) if its bytes are not those the manifest lists."""
    part = manifest.parts[index]
    expected = manifest.digests[index]
    if expected:
        try:
            got = digest(part)
        except OSError as exc:
            raise ParscaleError(
                ErrorCode.CONFIG,
                f"part {part} of {manifest.path} cannot be read: {exc.strerror or exc}",
                "--restore",
            ) from None
        if got != expected:
            raise ParscaleError(
                ErrorCode.CONFIG,
                f"part {part} does not match the manifest {manifest.path} (overwritten by a "
                "later, unfinished checkpoint?); restore another checkpoint",
                "--restore",
            )
    return part
