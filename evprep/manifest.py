"""The manifest of a shard directory: write it (the commit point), read and check it, re-hash the shards."""

from __future__ import annotations

import hashlib
import json
import os
from enum import IntEnum, StrEnum
from pathlib import Path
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
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ShardError(f"not valid JSON ({err})", path=path) from None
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
    missing = [k for k in THRESHOLD_KEYS if k not in manifest["thresholds"]]
    if missing:
        raise ShardError(f"thresholds lack {', '.join(missing)}", path=path)
    return manifest


def check_shards(directory: str | os.PathLike[str], manifest: dict[str, Any]) -> list[str]:
    """Re-hash every shard; returns one line per problem (missing, size or sha256 differs), empty if all match."""
    directory = Path(directory)
    problems: list[str] = []
    for entry in manifest["shards"]:
        path = directory / entry["path"]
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
