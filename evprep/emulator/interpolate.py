"""Frame interpolation in front of the emulator (specs/v2e-model.md §2.2–2.4): none, linear, flow.

* ``none`` — v2e's ``--disable_slomo``: the source frames go straight to the emulator.
* ``linear`` — a cross-fade in the lin-log domain: per-pixel linear-in-log brightness at Δ/U resolution.
  Moving edges cross-fade instead of moving, but event counts stay right.
* ``flow`` — OpenCV DIS optical flow in both directions, SuperSloMo's linear-time flow approximation, backward
  warping with ``cv2.remap`` and a (1 − t, t) blend; U chosen by v2e's automatic rule (⌈max |F|⌉ over a
  batch of 8 pairs, at least 2, at least ⌈Δ/r⌉ when a timestamp resolution r is given), capped.

Every mode emits the first source frame, then for each pair (a, b) the frames at
``t_a + round(j·(t_b − t_a)/U)`` for ``j = 1..U``, the last being the source frame b itself. (v2e's SloMo
labels its frames differently and never emits the source frames; see docs/emulator.md.)
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Literal, get_args

import cv2
import numpy as np

from evprep.config_tools import at_least, check_fields, positive
from evprep.emulator.pixel import inverse_lin_log, lin_log
from evprep.errors import ConfigError

Interpolation = Literal["none", "linear", "flow"]
INTERPOLATIONS: tuple[str, ...] = get_args(Interpolation)
#: v2e's SloMo batch: U is chosen once per 8 frame pairs.
FLOW_BATCH_PAIRS = 8
DEFAULT_MAX_UPSAMPLING = 64
#: Without --upsampling or --timestamp-resolution, linear interpolation aims at 1 ms steps.
DEFAULT_LINEAR_RESOLUTION_US = 1000

TimedFrame = tuple[int, np.ndarray]


@dataclass(frozen=True)
class InterpolationConfig:
    mode: Interpolation = "none"
    upsampling: int | None = None  # fixed U per pair
    timestamp_resolution_us: int | None = None  # U >= ceil(Δ / r)
    max_upsampling: int = DEFAULT_MAX_UPSAMPLING

    def __post_init__(self) -> None:
        check_fields(self)
        at_least(self, 1, ("upsampling", "max_upsampling"))
        positive(self, ("timestamp_resolution_us",))


@dataclass
class InterpolationStats:
    source_frames: int = 0
    output_frames: int = 0
    pairs_upsampling_capped: int = 0
    max_upsampling_used: int = 0
    upsampling_by_batch: list[int] = field(default_factory=list)

    def counts(self) -> dict[str, int]:
        return {
            "source_frames": self.source_frames,
            "emulated_frames": self.output_frames,
            "interpolation_pairs_capped": self.pairs_upsampling_capped,
            "interpolation_max_upsampling": self.max_upsampling_used,
        }


class Interpolator:
    """Turns a stream of (µs, grey frame) source frames into the stream the emulator sees."""

    def __init__(self, config: InterpolationConfig | None = None) -> None:
        self.config = config or InterpolationConfig()
        self.stats = InterpolationStats()
        self._dis: cv2.DISOpticalFlow | None = None

    def run(self, frames: Iterable[TimedFrame]) -> Iterator[TimedFrame]:
        mode = self.config.mode
        if mode == "none":
            for t, frame in frames:
                self.stats.source_frames += 1
                self.stats.output_frames += 1
                yield t, frame
        elif mode == "linear":
            yield from self._linear(frames)
        else:
            yield from self._flow(frames)

    # -- U per pair -----------------------------------------------------------------------------
    def _fixed_upsampling(self, dt_us: int, default_resolution_us: int | None) -> int:
        cfg = self.config
        if cfg.upsampling is not None:
            u = cfg.upsampling
        else:
            resolution = cfg.timestamp_resolution_us or default_resolution_us
            u = max(1, math.ceil(dt_us / resolution)) if resolution else 1
        return self._cap(u)

    def _cap(self, u: int) -> int:
        if u > self.config.max_upsampling:
            self.stats.pairs_upsampling_capped += 1
            u = self.config.max_upsampling
        self.stats.max_upsampling_used = max(self.stats.max_upsampling_used, u)
        return u

    @staticmethod
    def _times(t_a: int, t_b: int, u: int) -> list[int]:
        return [t_a + round(j * (t_b - t_a) / u) for j in range(1, u + 1)]

    # -- linear ---------------------------------------------------------------------------------
    def _linear(self, frames: Iterable[TimedFrame]) -> Iterator[TimedFrame]:
        prev: TimedFrame | None = None
        prev_log: np.ndarray | None = None
        for t, frame in frames:
            self.stats.source_frames += 1
            log = lin_log(frame)
            if prev is None or prev_log is None:
                self.stats.output_frames += 1
                yield t, frame
            else:
                u = self._fixed_upsampling(t - prev[0], DEFAULT_LINEAR_RESOLUTION_US)
                times = self._times(prev[0], t, u)
                last_t = prev[0]
                for j, tj in enumerate(times[:-1], start=1):
                    # Skip repeated integer times (U larger than Δ in µs): the emulator needs increasing times.
                    if tj <= last_t or tj >= t:
                        continue
                    last_t = tj
                    w = np.float32(j / u)
                    self.stats.output_frames += 1
                    yield tj, inverse_lin_log(prev_log + w * (log - prev_log))
                self.stats.output_frames += 1
                yield t, frame
            prev, prev_log = (t, frame), log

    # -- optical flow ---------------------------------------------------------------------------
    def _flow(self, frames: Iterable[TimedFrame]) -> Iterator[TimedFrame]:
        batch: list[TimedFrame] = []
        first = True
        for t, frame in frames:
            self.stats.source_frames += 1
            if first:
                self.stats.output_frames += 1
                yield t, frame
                first = False
            batch.append((t, _as_uint8(frame)))
            if len(batch) == FLOW_BATCH_PAIRS + 1:
                yield from self._flow_batch(batch)
                batch = batch[-1:]
        if len(batch) > 1:
            yield from self._flow_batch(batch)

    def _flow_batch(self, batch: list[TimedFrame]) -> Iterator[TimedFrame]:
        if self._dis is None:
            self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        flows = []
        peak = 0.0
        for (_, a), (_, b) in itertools.pairwise(batch):
            try:
                f01 = self._dis.calc(a, b, None)
                f10 = self._dis.calc(b, a, None)
            except cv2.error as err:
                raise ConfigError(f"optical flow failed on {a.shape[1]}x{a.shape[0]} frames (DIS needs frames of "
                                  f"at least 12 px): {str(err).strip().splitlines()[-1]}") from None
            peak = max(peak, float(np.sqrt((f01**2).sum(-1)).max()), float(np.sqrt((f10**2).sum(-1)).max()))
            flows.append((f01, f10))
        # v2e's automatic rule: about 1 px of motion per interpolated frame, at least 2 frames per pair.
        u = max(2, math.ceil(peak))
        if self.config.timestamp_resolution_us:
            u = max(u, max(math.ceil((tb - ta) / self.config.timestamp_resolution_us)
                           for (ta, _), (tb, _) in itertools.pairwise(batch)))
        if self.config.upsampling is not None:
            u = self.config.upsampling
        u = self._cap(u)
        self.stats.upsampling_by_batch.append(u)
        height, width = batch[0][1].shape
        grid_x, grid_y = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
        for ((ta, a), (tb, b)), (f01, f10) in zip(itertools.pairwise(batch), flows, strict=True):
            times = self._times(ta, tb, u)
            a_f, b_f = a.astype(np.float32), b.astype(np.float32)
            last_t = ta
            for j, tj in enumerate(times[:-1], start=1):
                if tj <= last_t or tj >= tb:
                    continue
                s = j / u
                # SuperSloMo's linear-time approximation of the flows from the intermediate frame.
                ft0 = -s * (1 - s) * f01 + s * s * f10
                ft1 = (1 - s) * (1 - s) * f01 - s * (1 - s) * f10
                g0 = cv2.remap(a_f, grid_x + ft0[..., 0], grid_y + ft0[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
                g1 = cv2.remap(b_f, grid_x + ft1[..., 0], grid_y + ft1[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
                blended = (1 - s) * g0 + s * g1
                # v2e stores interpolated frames as uint8 PNGs; quantise the same way.
                self.stats.output_frames += 1
                last_t = tj
                yield tj, np.clip(np.rint(blended), 0, 255).astype(np.uint8)
            self.stats.output_frames += 1
            yield tb, b


def _as_uint8(frame: np.ndarray) -> np.ndarray:
    if frame.dtype == np.uint8:
        return frame
    return np.clip(np.rint(frame), 0, 255).astype(np.uint8)
