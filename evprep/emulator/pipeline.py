"""The emulator as a stream: (µs, frame) in, event chunks out, with input conditioning and interpolation."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import cv2
import numpy as np

from evprep.emulator.interpolate import InterpolationConfig, Interpolator, TimedFrame
from evprep.emulator.params import DvsParams, default_params
from evprep.emulator.pixel import DvsEmulator
from evprep.events import EventChunk


def prepare_frame(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """v2e's input conditioning: resize to W×H with area interpolation (before the colour conversion),
    then BGR → grey (Rec.601); returns uint8 (H, W)."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.shape[:2] != (height, width):
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return img


class Emulation:
    """Interpolator + emulator over one stream of frames; ``stats`` and ``counts()`` after the run."""

    def __init__(
        self,
        params: DvsParams | None = None,
        width: int | None = None,
        height: int | None = None,
        *,
        seed: int = 0,
        interpolation: InterpolationConfig | str = "none",
    ) -> None:
        self.params = params or default_params()
        self.width = width
        self.height = height
        self.seed = seed
        if isinstance(interpolation, str):
            interpolation = InterpolationConfig(mode=interpolation)
        self.interpolator = Interpolator(interpolation)
        self.emulator: DvsEmulator | None = None

    def run(self, frames: Iterable[TimedFrame]) -> Iterator[EventChunk]:
        """Yields the non-empty event chunk of each emulated frame, in time order."""
        for t, frame in self.interpolator.run(frames):
            if self.emulator is None:
                height, width = np.asarray(frame).shape[:2]
                self.emulator = DvsEmulator(self.params, self.width or width, self.height or height, self.seed)
            chunk = self.emulator.step(frame, t)
            if len(chunk):
                yield chunk

    def counts(self) -> dict[str, int]:
        """Repairs and limits hit (for a recording's ``counts``): pairs whose upsampling was capped."""
        return {"interpolation_pairs_capped": self.interpolator.stats.pairs_upsampling_capped}

    def statistics(self) -> dict[str, int]:
        """Everything counted: frames in and out, events by kind, sub-steps, warnings v2e would log."""
        out = dict(self.interpolator.stats.counts())
        if self.emulator is not None:
            out.update(self.emulator.stats.to_dict())
        return out


def emulate(
    frames: Iterable[TimedFrame],
    params: DvsParams | None = None,
    *,
    width: int | None = None,
    height: int | None = None,
    seed: int = 0,
    interpolation: InterpolationConfig | str = "none",
) -> Iterator[EventChunk]:
    """Events of a stream of (absolute µs, grey frame at the output size) pairs; see :class:`Emulation`."""
    return Emulation(params, width, height, seed=seed, interpolation=interpolation).run(frames)
