"""Event representations (DESIGN §6) and the crop/resize applied to their output."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from evvpr.config import ModelConfig, size_or_none
from evvpr.representations.est import EST
from evvpr.representations.fixed import EventFrame, EventVoxelGrid, FixedEST, FourChannel
from evvpr.representations.frames import Frames


def build_representation(config: ModelConfig, sensor_size: tuple[int, int], *, init: bool = True) -> nn.Module:
    """The representation module named by ``config.representation``; it has an ``out_channels`` attribute.
    ``init=False`` skips the EST kernel initialisation (the weights are about to be loaded)."""
    name = config.representation
    if name == "est":
        return EST(sensor_size, config.channels, kernel=config.est_kernel, table_resolution=config.est_table_size,
                   init=config.est_init if init else "random", measure=config.est_measure)
    if name == "est-fixed":
        return FixedEST(sensor_size, config.channels, measure=config.est_measure)
    if name == "evg":
        return EventVoxelGrid(sensor_size, config.channels)
    if name == "ef":
        return EventFrame(sensor_size)
    if name == "4ch":
        return FourChannel(sensor_size)
    if name == "frames":
        return Frames(sensor_size)
    raise ValueError(f"unknown representation {name!r}")


class InputTransform(nn.Module):
    """Centre crop, resize, then (optionally) per-sample normalisation of the (B, C, H, W) representation.

    ``reference`` reproduces the EST reference: crop the centred square of the shorter side (260×346 →
    260×260), then nearest-neighbour resize to 224×224 [ref].

    ``normalize = "rms"`` divides each sample by its root-mean-square value. A voxel grid grows with the
    number of events in its bin, and that number follows the light, the weather and the speed (a 50 ms bin
    holds 2–3× fewer events at night or in the rain than by day); a network trained with BatchNorm is not
    scale-invariant, so without this a query and its database place differ by a condition-wide gain."""

    def __init__(self, config: ModelConfig, sensor_size: tuple[int, int]):
        super().__init__()
        width, height = sensor_size
        if config.input == "reference":
            side = min(width, height)
            self.crop: tuple[int, int] | None = (side, side)
            self.resize: tuple[int, int] | None = (224, 224)
            self.mode = "nearest"
        else:
            if config.crop == "center-square":
                side = min(width, height)
                self.crop = (side, side)
            else:
                self.crop = _height_width(size_or_none(config.crop, "model.crop"))
            self.resize = _height_width(size_or_none(config.resize, "model.resize"))
            self.mode = config.resize_mode
        self.normalize = config.normalize
        if self.crop is not None and (self.crop[0] > height or self.crop[1] > width):
            from evprep.errors import ConfigError

            raise ConfigError(f"crop {self.crop[1]}x{self.crop[0]} is larger than the sensor {width}x{height}",
                              where="model.crop")

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        if self.crop is not None:
            ch, cw = self.crop
            top = (grid.shape[-2] - ch) // 2
            left = (grid.shape[-1] - cw) // 2
            grid = grid[..., top:top + ch, left:left + cw]
        if self.resize is not None and tuple(grid.shape[-2:]) != self.resize:
            if self.mode == "nearest":
                grid = F.interpolate(grid, size=self.resize, mode="nearest")
            else:
                grid = F.interpolate(grid, size=self.resize, mode="bilinear", align_corners=False)
        if self.normalize == "rms":
            grid = grid / (grid.pow(2).mean(dim=(1, 2, 3), keepdim=True).sqrt() + 1e-6)
        return grid


def _height_width(size: tuple[int, int] | None) -> tuple[int, int] | None:
    # Sizes are written width x height (evprep.config_tools.parse_size); tensors are (..., H, W).
    return None if size is None else (size[1], size[0])


__all__ = ["EST", "EventFrame", "EventVoxelGrid", "FixedEST", "FourChannel", "Frames", "InputTransform",
           "build_representation"]
