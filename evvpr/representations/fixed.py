"""Hand-designed representations of the paper's ablation (§IV-C): EST with the fixed trilinear kernel, the
unipolar event voxel grid (EVG), the two-channel event frame (EF) and the 4-channel count + last-timestamp
image (4CH). None has parameters; all take the (N, 5) batch contract."""

from __future__ import annotations

import torch
from torch import nn

from evvpr.batch import EventBatch
from evvpr.representations.grid import new_grid, split_events, trilinear_kernel


class FixedEST(nn.Module):
    """EST with k = trilinear kernel: t · max(0, 1 − (C−1)|t − c/(C−1)|), (B, 2C, H, W), OFF first
    (``measure = "reference"``); or p · max(0, …) with p = ±1, (B, C, H, W) (``"paper"``: eq. 5 itself)."""

    def __init__(self, sensor_size: tuple[int, int], channels: int = 9, measure: str = "reference"):
        super().__init__()
        if measure not in ("reference", "paper"):
            raise ValueError(f"measure must be 'reference' or 'paper', got {measure!r}")
        self.width, self.height = sensor_size
        self.channels = channels
        self.measure = measure
        self.out_channels = 2 * channels if measure == "reference" else channels

    def forward(self, batch: EventBatch) -> torch.Tensor:
        x, y, t, p, b = split_events(batch.events)
        c_count, h, w, planes = self.channels, self.height, self.width, self.out_channels
        grid = new_grid(batch.batch_size, planes, h, w, batch.events)
        if self.measure == "reference":
            base = x + w * y + (w * h * c_count) * p + (w * h * planes) * b
            weight = t
        else:
            base = x + w * y + (w * h * planes) * b
            weight = (2 * p - 1).to(t.dtype)
        for c in range(c_count):
            grid.index_add_(0, base + w * h * c, weight * trilinear_kernel(t - c / (c_count - 1), c_count))
        return grid.view(batch.batch_size, planes, h, w)


class EventVoxelGrid(nn.Module):
    """Unipolar voxel grid (EVG): each event votes 1 into its two nearest time channels with linear weights,
    max(0, 1 − |t·(C−1) − c|); polarity is discarded (the paper's description of EVG); (B, C, H, W)."""

    def __init__(self, sensor_size: tuple[int, int], channels: int = 9):
        super().__init__()
        self.width, self.height = sensor_size
        self.channels = channels
        self.out_channels = channels

    def forward(self, batch: EventBatch) -> torch.Tensor:
        x, y, t, _p, b = split_events(batch.events)
        c_count, h, w = self.channels, self.height, self.width
        grid = new_grid(batch.batch_size, c_count, h, w, batch.events)
        base = x + w * y + (w * h * c_count) * b
        for c in range(c_count):
            grid.index_add_(0, base + w * h * c, trilinear_kernel(t - c / (c_count - 1), c_count))
        return grid.view(batch.batch_size, c_count, h, w)


class EventFrame(nn.Module):
    """Event frame (EF): event counts per pixel and polarity; (B, 2, H, W), OFF first."""

    out_channels = 2

    def __init__(self, sensor_size: tuple[int, int]):
        super().__init__()
        self.width, self.height = sensor_size

    def forward(self, batch: EventBatch) -> torch.Tensor:
        x, y, _t, p, b = split_events(batch.events)
        h, w = self.height, self.width
        grid = new_grid(batch.batch_size, 2, h, w, batch.events)
        grid.index_add_(0, x + w * y + (w * h) * p + (w * h * 2) * b, torch.ones_like(batch.events[:, 0]))
        return grid.view(batch.batch_size, 2, h, w)


class FourChannel(nn.Module):
    """4CH (Zhu et al., EV-FlowNet): counts OFF, counts ON, latest normalised timestamp OFF, ON (0 where no
    event); (B, 4, H, W)."""

    out_channels = 4

    def __init__(self, sensor_size: tuple[int, int]):
        super().__init__()
        self.width, self.height = sensor_size

    def forward(self, batch: EventBatch) -> torch.Tensor:
        x, y, t, p, b = split_events(batch.events)
        h, w = self.height, self.width
        pixel = x + w * y
        counts = new_grid(batch.batch_size, 2, h, w, batch.events)
        counts.index_add_(0, pixel + (w * h) * p + (w * h * 2) * b, torch.ones_like(t))
        latest = new_grid(batch.batch_size, 2, h, w, batch.events)
        latest.scatter_reduce_(0, pixel + (w * h) * p + (w * h * 2) * b, t.float(), reduce="amax", include_self=True)
        counts = counts.view(batch.batch_size, 2, h, w)
        latest = latest.view(batch.batch_size, 2, h, w)
        return torch.cat([counts, latest], dim=1)
