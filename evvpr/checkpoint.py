"""Checkpoints: ``last.pt`` / ``best.pt`` of a run, written atomically and loadable with ``weights_only=True``
(only tensors, numbers, strings, lists and dicts inside)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from evprep.atomic import atomic_path
from evprep.errors import ConfigError
from evvpr.config import Config, config_from_dict

CHECKPOINT_FORMAT = "evvpr.checkpoint"
CHECKPOINT_VERSION = 1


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
        raise ConfigError("run directory has neither best.pt nor last.pt", path=run_or_ckpt)
    if not run_or_ckpt.is_file():
        raise ConfigError("no such run directory or checkpoint file", path=run_or_ckpt)
    return run_or_ckpt


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # a truncated or foreign file: torch raises several unrelated types
        raise ConfigError(f"not a readable checkpoint ({type(err).__name__}: {err})", path=path) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError("not an evvpr checkpoint (no format marker)", path=path)
    if payload.get("version") != CHECKPOINT_VERSION:
        raise ConfigError(f"checkpoint version {payload.get('version')}, this evvpr reads {CHECKPOINT_VERSION}",
                          path=path)
    return payload


def checkpoint_config(payload: dict[str, Any]) -> Config:
    return config_from_dict(payload["config"])
