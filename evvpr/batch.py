"""The batch contract between the data pipeline and the network (docs/trainer.md)."""

from __future__ import annotations

from typing import NamedTuple

import torch


class EventBatch(NamedTuple):
    """``events`` (N, 5) float32 ``[x, y, t, p, b]``: t in [0, 1] inside its bin, p ∈ {−1, +1}, b the sample
    index; ``batch_size`` is explicit so that empty bins (no rows with their b) still get a grid.
    ``frames`` (B, H, W) float32 in [0, 1] for the frames representation, else None."""

    events: torch.Tensor
    batch_size: int
    frames: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> EventBatch:
        frames = self.frames.to(device, non_blocking=True) if self.frames is not None else None
        return EventBatch(self.events.to(device, non_blocking=True), self.batch_size, frames)
