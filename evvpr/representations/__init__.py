"""Event representations (DESIGN §6) and the crop/resize applied to their output."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from evvpr.batch import EventBatch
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


def input_geometry(config: ModelConfig, sensor_size: tuple[int, int]) -> tuple[tuple[int, int] | None,
                                                                                tuple[int, int] | None, str]:
    """The (height, width) of the centred crop and of the resize (None: none), and the resize mode (``area``
    for the frames representation where ``events`` is asked for)."""
    width, height = sensor_size
    if config.input == "reference":
        side = min(width, height)
        return (side, side), (224, 224), "nearest"
    if config.crop == "center-square":
        side = min(width, height)
        crop: tuple[int, int] | None = (side, side)
    else:
        crop = _height_width(size_or_none(config.crop, "model.crop"))
    if crop is not None and (crop[0] > height or crop[1] > width):
        from evprep.errors import ConfigError

        raise ConfigError(f"crop {crop[1]}x{crop[0]} is larger than the sensor {width}x{height}", where="model.crop")
    mode = config.resize_mode
    if mode == "events" and config.representation == "frames":
        mode = "area"  # frames are an image: each pixel the mean of the sensor pixels it covers
    return crop, _height_width(size_or_none(config.resize, "model.resize")), mode


class EventResize(nn.Module):
    """``resize_mode = "events"`` [ours]: the crop and the resize act on the events' pixel coordinates, before
    the representation, which is then built at the resized size.

    An event at (x, y) of the crop goes to pixel (⌊x·W′/w⌋, ⌊y·H′/h⌋) of the W′×H′ grid, so every event
    counts once and each grid pixel sums the events of the sensor pixels it covers (area resize). Bilinear
    resizing of a full-resolution grid instead reads only the 2×2 input pixels nearest each output
    pixel's centre: at 346×260 → 128×96 about half the sensor's pixels get no weight, and their events
    are lost. Building the small grid directly also skips the full-resolution grid and its gradient (on 2
    CPU cores, a training step at 96×128 took 406 ms instead of 521 ms). Events outside the crop are
    dropped. The frames representation, an image, is resized by averaging instead (``area``)."""

    def __init__(self, crop: tuple[int, int] | None, resize: tuple[int, int] | None, sensor_size: tuple[int, int]):
        super().__init__()
        width, height = sensor_size
        self.crop_h, self.crop_w = crop if crop is not None else (height, width)
        self.top, self.left = (height - self.crop_h) // 2, (width - self.crop_w) // 2
        self.out_h, self.out_w = resize if resize is not None else (self.crop_h, self.crop_w)

    @property
    def output_size(self) -> tuple[int, int]:
        """(width, height) of the grid the representation builds."""
        return self.out_w, self.out_h

    def forward(self, batch: EventBatch) -> EventBatch:
        events = batch.events
        x, y = events[:, 0] - self.left, events[:, 1] - self.top
        inside = (x >= 0) & (x < self.crop_w) & (y >= 0) & (y < self.crop_h)
        if not bool(inside.all()):
            events, x, y = events[inside], x[inside], y[inside]
        # integer arithmetic: floor(x · W′ / w) exactly, for any sizes
        x = torch.div(x.long() * self.out_w, self.crop_w, rounding_mode="floor")
        y = torch.div(y.long() * self.out_h, self.crop_h, rounding_mode="floor")
        events = torch.cat([x.to(events.dtype)[:, None], y.to(events.dtype)[:, None], events[:, 2:]], dim=1)
        return EventBatch(events, batch.batch_size, batch.frames)


def build_event_resize(config: ModelConfig, sensor_size: tuple[int, int]) -> EventResize | None:
    """The event-coordinate crop and resize of ``resize_mode = "events"``; None for the other modes."""
    crop, resize, mode = input_geometry(config, sensor_size)
    if mode != "events":
        return None
    return EventResize(crop, resize, sensor_size)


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
        crop, resize, mode = input_geometry(config, sensor_size)
        if mode == "events":  # done on the events already (EventResize): the grid has its final size
            crop = resize = None
        self.crop: tuple[int, int] | None = crop
        self.resize: tuple[int, int] | None = resize
        self.mode = mode
        self.normalize = config.normalize

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        if self.crop is not None:
            ch, cw = self.crop
            top = (grid.shape[-2] - ch) // 2
            left = (grid.shape[-1] - cw) // 2
            grid = grid[..., top:top + ch, left:left + cw]
        if self.resize is not None and tuple(grid.shape[-2:]) != self.resize:
            if self.mode in ("nearest", "area"):
                grid = F.interpolate(grid, size=self.resize, mode=self.mode)
            else:
                grid = F.interpolate(grid, size=self.resize, mode="bilinear", align_corners=False)
        if self.normalize == "rms":
            grid = grid / (grid.pow(2).mean(dim=(1, 2, 3), keepdim=True).sqrt() + 1e-6)
        return grid


def _height_width(size: tuple[int, int] | None) -> tuple[int, int] | None:
    # Sizes are written width x height (evprep.config_tools.parse_size); tensors are (..., H, W).
    return None if size is None else (size[1], size[0])


__all__ = ["EST", "EventFrame", "EventResize", "EventVoxelGrid", "FixedEST", "FourChannel", "Frames",
           "InputTransform", "build_event_resize", "build_representation", "input_geometry"]
