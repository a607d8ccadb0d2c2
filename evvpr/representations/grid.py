"""Shared scatter machinery of the voxel-grid representations (EST, EVG, EF, 4CH)."""

from __future__ import annotations

import torch


def split_events(events: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(N, 5) ``[x, y, t, p, b]`` → integer x, y, b (int64), t (float), polarity index (0 OFF, 1 ON)."""
    x = events[:, 0].long()
    y = events[:, 1].long()
    t = events[:, 2]
    p = (events[:, 3] > 0).long()
    b = events[:, 4].long()
    return x, y, t, p, b


def new_grid(batch_size: int, planes: int, height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    return torch.zeros(batch_size * planes * height * width, dtype=torch.float32, device=like.device)


def trilinear_kernel(s: torch.Tensor, channels: int) -> torch.Tensor:
    """k(s) = max(0, 1 − (C−1)|s|): the trilinear voting kernel of EST [ref]."""
    return torch.clamp(1.0 - (channels - 1) * s.abs(), min=0.0)
