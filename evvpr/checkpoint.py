"""Checkpoints: ``last.pt`` / ``best.pt`` of a run, written atomically and loadable with ``weights_only=True``
(only tensors, numbers, strings, lists and dicts inside), and the resumable state of a run (:class:`RunState`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from evprep.atomic import atomic_path
from evprep.errors import CheckpointError
from evvpr.config import Config, config_from_dict

CHECKPOINT_FORMAT = "evvpr.checkpoint"
CHECKPOINT_VERSION = 1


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
                     config: Config, sensor_size: tuple[int, int], world_size: int) -> dict[str, Any]:
    """What ``last.pt`` and ``best.pt`` hold: everything :func:`restore_training` needs."""
    rng = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()  # type: ignore[assignment]
    return {"config": config.to_dict(), "model": model.state_dict(), "optimizer": optimiser.state_dict(),
            "scheduler": scheduler.state_dict(), "state": state.to_dict(), "rng": rng,
            "sensor_size": list(sensor_size), "world_size": world_size}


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


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    payload = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **payload}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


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
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"checkpoint version {payload.get('version')}, this evvpr reads {CHECKPOINT_VERSION}",
                              path=path)
    return payload


def checkpoint_config(payload: dict[str, Any]) -> Config:
    return config_from_dict(payload["config"])
