"""The manifest of a shard directory: write it (the commit point), read and check it, re-hash the shards."""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from enum import IntEnum, StrEnum
from pathlib import Path, PurePosixPath
from typing import Any

from evprep.atomic import write_text_atomic
from evprep.errors import ShardError

MANIFEST_FORMAT = "evprep.shards"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"


class Split(StrEnum):
    """A shard's split, as the manifest, the shard attribute ``split`` and the bins table write it."""

    TRAIN = "train"
    TEST = "test"


class Role(IntEnum):
    """A bin's role inside its split, as ``bins/role`` stores it."""

    DATABASE = 0
    QUERY = 1


SPLITS = tuple(s.value for s in Split)
THRESHOLD_KEYS = ("lambda_m", "delta_m", "phi_m", "random_negatives", "hard_negatives")


def sha256_file(path: str | os.PathLike[str], block: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            digest.update(chunk)
    return digest.hexdigest()


def write_manifest(directory: Path, manifest: dict[str, Any]) -> Path:
    """Write ``manifest.json`` atomically (temporary name, fsync, rename): the dataset's commit point."""
    text = json.dumps(manifest, indent=2, sort_keys=False, allow_nan=False)
    return write_text_atomic(directory / MANIFEST_NAME, text + "\n", fsync=True)


def read_manifest(directory: str | os.PathLike[str]) -> dict[str, Any]:
    directory = Path(directory)
    path = directory / MANIFEST_NAME
    if not directory.is_dir():
        raise ShardError("no such shard directory", path=directory)
    if not path.is_file():
        raise ShardError("no manifest.json: not a complete shard directory (write one with evprep split)",
                         path=directory)
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as err:
        raise ShardError(f"not valid JSON ({str(err).splitlines()[0] if str(err) else type(err).__name__})",
                         path=path) from None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        fmt = manifest.get("format") if isinstance(manifest, dict) else None
        raise ShardError(f"not an evprep shard manifest (format is {fmt!r}, expected {MANIFEST_FORMAT!r})",
                         path=path)
    version = manifest.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise ShardError(f"manifest format version {version!r} is not supported by this evprep "
                         f"(reads up to {FORMAT_VERSION})", path=path)
    for key in ("shards", "thresholds", "sensor_size", "crs"):
        if key not in manifest:
            raise ShardError(f"manifest has no {key!r}", path=path)
    shards = manifest["shards"]
    if not isinstance(shards, list) or not all(
        isinstance(s, dict) and {"path", "sha256", "bins", "split"} <= set(s) for s in shards
    ):
        raise ShardError("'shards' must be a list of entries with path, split, sha256 and bins", path=path)
    for k, entry in enumerate(shards):
        _check_shard_entry(entry, path, f"shards[{k}]")
    if not isinstance(manifest["thresholds"], dict):
        raise ShardError("'thresholds' must be a table of numbers", path=path, where="thresholds")
    missing = [k for k in THRESHOLD_KEYS if k not in manifest["thresholds"]]
    if missing:
        raise ShardError(f"thresholds lack {', '.join(missing)}", path=path)
    for key in THRESHOLD_KEYS:
        value = manifest["thresholds"][key]
        if not _is_number(value) or not math.isfinite(value) or value < 0:
            raise ShardError(f"expected a finite number >= 0, got {value!r}", path=path, where=f"thresholds.{key}")
    size = manifest["sensor_size"]
    if not (isinstance(size, list) and len(size) == 2 and all(_is_int(v) and 0 < v <= 1 << 16 for v in size)):
        raise ShardError(f"expected [width, height] as two positive integers, got {size!r}", path=path,
                         where="sensor_size")
    if not isinstance(manifest["crs"], str):
        raise ShardError(f"expected a string, got {manifest['crs']!r}", path=path, where="crs")
    return manifest


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_shard_entry(entry: dict[str, Any], path: Path, where: str) -> None:
    """Types of one manifest shard entry, and a path that cannot leave the shard directory."""
    rel = entry["path"]
    if not isinstance(rel, str) or not rel:
        raise ShardError(f"path must be a non-empty string, got {rel!r}", path=path, where=where)
    parts = PurePosixPath(rel).parts
    if rel.startswith("/") or "\\" in rel or ".." in parts or (parts and ":" in parts[0]):
        raise ShardError(f"path {rel!r} leaves the shard directory (absolute or with '..')", path=path, where=where)
    if entry["split"] not in SPLITS:
        raise ShardError(f"split must be one of {', '.join(SPLITS)}, got {entry['split']!r}", path=path, where=where)
    if not (isinstance(entry["sha256"], str) and re.fullmatch(r"[0-9a-f]{64}", entry["sha256"])):
        raise ShardError(f"sha256 must be 64 hex digits, got {entry['sha256']!r}", path=path, where=where)
    for key in ("bins", "events", "bytes"):
        if key in entry and not (_is_int(entry[key]) and entry[key] >= 0):
            raise ShardError(f"{key} must be an integer >= 0, got {entry[key]!r}", path=path, where=where)


def shard_file(directory: Path, relative: str) -> Path:
    """The shard file a manifest entry names, refused when it (through symlinks) lies outside ``directory``."""
    path = directory / relative
    if not path.resolve().is_relative_to(directory.resolve()):
        raise ShardError(f"{relative} points outside the shard directory (a symlink to {path.resolve()})",
                         path=directory)
    return path


def check_shards(directory: str | os.PathLike[str], manifest: dict[str, Any]) -> list[str]:
    """Re-hash every shard; returns one line per problem (missing, size or sha256 differs), empty if all match."""
    directory = Path(directory)
    problems: list[str] = []
    for entry in manifest["shards"]:
        path = shard_file(directory, entry["path"])
        if not path.is_file():
            problems.append(f"{entry['path']}: missing")
            continue
        if "bytes" in entry and path.stat().st_size != entry["bytes"]:
            problems.append(f"{entry['path']}: size {path.stat().st_size} bytes, manifest says {entry['bytes']}")
            continue
        digest = sha256_file(path)
        if digest != entry["sha256"]:
            problems.append(f"{entry['path']}: sha256 {digest[:12]}… differs from the manifest's "
                            f"{entry['sha256'][:12]}…")
    return problems


def unlisted_shards(directory: str | os.PathLike[str], manifest: dict[str, Any]) -> list[str]:
    """Shard files (and leftover ``.partial`` files) in the split folders that the manifest does not list."""
    directory = Path(directory)
    listed = {entry["path"] for entry in manifest["shards"]}
    found = []
    for split in SPLITS:
        if (directory / split).is_dir():
            found += [f"{split}/{p.name}" for p in sorted((directory / split).iterdir()) if p.is_file()]
    return [name for name in found if name not in listed]
