"""Checkpoints: ``last.pt`` / ``best.pt`` of a run, written atomically and loadable with ``weights_only=True``
(only tensors, numbers, strings, lists and dicts inside), and the resumable state of a run (:class:`RunState`).

Every checkpoint (version 2) carries ``digest``: a sha256 of its whole content (every key, number, string and
every tensor's dtype, shape and bytes, see :func:`content_digest`), checked on load. torch's zip reader
does not check the CRC of tensor records, so a flipped byte in the weights would otherwise load silently.
The digest lives inside the one file, so no crash between two writes can leave a checkpoint and its checksum
disagreeing. Version 1 checkpoints (written before the digest) are still read, unverified [ours].
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from evprep.atomic import atomic_path
from evprep.errors import CheckpointError, ShardError
from evprep.manifest import MANIFEST_NAME, sha256_file
from evprep.shards import ShardSet
from evvpr.config import Config, config_from_dict

CHECKPOINT_FORMAT = "evvpr.checkpoint"
CHECKPOINT_VERSION = 2
READABLE_VERSIONS = (1, 2)  # 1: no digest (unverified)


@dataclass
class RunState:
    """Where a run is: enough, with the weights, optimiser, scheduler and RNG, to continue it bit for bit."""

    epoch: int = 0
    chunk: int = 0
    chunk_step: int = 0  # steps of this chunk already run (the same on every rank)
    step: int = 0
    chunk_steps: int = 0  # steps every rank runs in this chunk
    tuples: list[list[list[int]]] = field(default_factory=list)  # per rank: [query, positive, *negatives] rows
    skipped: int = 0  # queries of this chunk without a violating negative
    previous: dict[int, list[int]] = field(default_factory=dict)  # query row → previous hard-negative rows
    best_r5: float = -1.0
    best_epoch: int = -1
    bad_epochs: int = 0
    finished: bool = False
    stop_reason: str = ""

    def next_chunk(self) -> None:
        """The current chunk is done: the next one is mined afresh."""
        self.chunk, self.tuples, self.chunk_step = self.chunk + 1, [], 0

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunState:
        state = cls(**{k: data[k] for k in cls.__dataclass_fields__ if k in data})
        state.previous = {int(k): list(v) for k, v in state.previous.items()}
        return state


def training_payload(model: nn.Module, optimiser: torch.optim.Optimizer, scheduler: Any, state: RunState,
                     config: Config, sensor_size: tuple[int, int], world_size: int,
                     data: dict[str, Any] | None = None) -> dict[str, Any]:
    """What ``last.pt`` and ``best.pt`` hold: everything :func:`restore_training` needs."""
    rng = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()  # type: ignore[assignment]
    return {"config": config.to_dict(), "model": model.state_dict(), "optimizer": optimiser.state_dict(),
            "scheduler": scheduler.state_dict(), "state": state.to_dict(), "rng": rng,
            "sensor_size": list(sensor_size), "world_size": world_size, "data": data or {}}


def shard_identity(shards: ShardSet) -> dict[str, Any]:
    """What a run trains on: the shard directory, its manifest's sha256 and each shard's sha256 (the manifest's,
    which :class:`ShardSet` checked against the files). Stored in every training checkpoint."""
    return {"shard_dir": str(Path(shards.directory).resolve()),
            "manifest_sha256": sha256_file(Path(shards.directory) / MANIFEST_NAME),
            "shards": {entry["path"]: entry["sha256"] for entry in shards.manifest["shards"]}}


def check_shard_identity(payload: dict[str, Any], shards: ShardSet, checkpoint: Path) -> None:
    """Refuse to resume a run on shards other than its own (a moved or copied directory is the same data).
    Checkpoints written before the identity was stored carry none and are not checked."""
    stored = payload.get("data")
    if not isinstance(stored, dict) or not stored:
        return
    given = shard_identity(shards)
    if given["manifest_sha256"] == stored.get("manifest_sha256") and given["shards"] == stored.get("shards"):
        return
    what = ("its manifest differs" if given["shards"] == stored.get("shards")
            else "its shards differ")
    raise ShardError(f"not the shard directory of run {checkpoint.parent} ({what}: manifest sha256 "
                     f"{given['manifest_sha256'][:12]}…; the run was trained on {stored.get('shard_dir')}, manifest "
                     f"sha256 {str(stored.get('manifest_sha256'))[:12]}…)", path=shards.directory)


def restore_training(payload: dict[str, Any], model: nn.Module, optimiser: torch.optim.Optimizer, scheduler: Any,
                     world_size: int) -> RunState:
    """Load weights, optimiser, scheduler and RNG from a :func:`training_payload`; returns its RunState."""
    model.load_state_dict(payload["model"])
    optimiser.load_state_dict(payload["optimizer"])
    scheduler.load_state_dict(payload["scheduler"])
    state = RunState.from_dict(payload["state"])
    torch.set_rng_state(payload["rng"]["torch"])
    if "cuda" in payload["rng"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(payload["rng"]["cuda"])
    if payload.get("world_size") != world_size and state.tuples:
        # the stored tuples were split for another number of processes: mine this chunk again
        state.tuples, state.chunk_step, state.chunk_steps = [], 0, 0
    return state


def _feed(hasher: Any, value: Any) -> None:
    """Hash ``value`` with its type and structure, so that no two different payloads feed the same bytes."""
    if isinstance(value, torch.Tensor):
        flat = value.detach().cpu().contiguous().reshape(-1)
        hasher.update(f"T{value.dtype}{tuple(value.shape)}:".encode())
        hasher.update(flat.view(torch.uint8).numpy().tobytes() if flat.numel() else b"")
    elif isinstance(value, dict):
        hasher.update(f"D{len(value)}:".encode())
        for key, item in value.items():  # insertion order survives torch.save/torch.load
            _feed(hasher, key)
            _feed(hasher, item)
    elif isinstance(value, list | tuple):
        hasher.update(f"L{len(value)}:".encode())
        for item in value:
            _feed(hasher, item)
    elif isinstance(value, bool | int | float | str | bytes) or value is None:
        hasher.update(f"{type(value).__name__}:{value!r};".encode())
    else:
        raise TypeError(f"a checkpoint holds no {type(value).__name__}")


def content_digest(payload: dict[str, Any]) -> str:
    """sha256 of everything in ``payload`` except its ``digest`` key."""
    hasher = hashlib.sha256()
    _feed(hasher, {k: v for k, v in payload.items() if k != "digest"})
    return hasher.hexdigest()


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    payload = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **payload}
    payload["digest"] = content_digest(payload)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def non_finite_tensors(named: dict[str, torch.Tensor]) -> list[str]:
    """Names of the floating-point tensors holding a NaN or an infinity."""
    return [name for name, t in named.items()
            if t.is_floating_point() and not bool(torch.isfinite(t).all())]


def find_checkpoint(run_or_ckpt: Path) -> Path:
    """A checkpoint file as given, or a run directory's best.pt (else last.pt)."""
    if run_or_ckpt.is_dir():
        for name in ("best.pt", "last.pt"):
            if (run_or_ckpt / name).is_file():
                return run_or_ckpt / name
        raise CheckpointError("run directory has neither best.pt nor last.pt", path=run_or_ckpt)
    if not run_or_ckpt.is_file():
        raise CheckpointError("no such run directory or checkpoint file", path=run_or_ckpt)
    return run_or_ckpt


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # a truncated or foreign file: torch raises several unrelated types
        raise CheckpointError(f"not a readable checkpoint ({type(err).__name__}: {err})", path=path) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError("not an evvpr checkpoint (no format marker)", path=path)
    version = payload.get("version")
    if version not in READABLE_VERSIONS:
        raise CheckpointError(f"checkpoint version {version}, this evvpr reads "
                              f"{', '.join(map(str, READABLE_VERSIONS))}", path=path)
    if version >= 2:
        stored = payload.get("digest")
        try:
            actual = content_digest(payload)
        except TypeError as err:
            raise CheckpointError(f"damaged checkpoint ({err})", path=path) from None
        if stored != actual:
            raise CheckpointError(f"damaged checkpoint: its content digest is {actual[:12]}…, it was written with "
                                  f"{str(stored)[:12]}…", path=path)
    return payload


def checkpoint_config(payload: dict[str, Any]) -> Config:
    return config_from_dict(payload["config"])
