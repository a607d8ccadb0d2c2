"""Frame sources for ``evprep emulate``: an image folder (with a timestamps file or a frame rate) or a video."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from evprep.errors import ConfigError, SourceError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
TIME_UNITS = {"s": 1_000_000.0, "ms": 1000.0, "us": 1.0}


@dataclass
class FrameInput:
    """Where frames come from; ``frames()`` yields (absolute µs, image as read: grey or BGR)."""

    path: Path
    kind: str  # "images" or "video"
    times_us: np.ndarray | None = None  # per image (folders)
    images: list[Path] = field(default_factory=list)
    frame_rate: float | None = None
    counts: dict[str, int] = field(default_factory=dict)

    def frames(self) -> Iterator[tuple[int, np.ndarray]]:
        if self.kind == "images":
            yield from self._image_frames()
        else:
            yield from self._video_frames()

    def _image_frames(self) -> Iterator[tuple[int, np.ndarray]]:
        assert self.times_us is not None
        unreadable = 0
        for t, path in zip(self.times_us.tolist(), self.images, strict=True):
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if image is None:
                unreadable += 1  # a damaged file: skipped, counted, reported
                self.counts["frames_unreadable"] = unreadable
                continue
            yield int(t), _to_uint8(image, path)
        self.counts["frames_unreadable"] = unreadable

    def _video_frames(self) -> Iterator[tuple[int, np.ndarray]]:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise SourceError("cannot open the video (not a video file, or no codec for it)", path=self.path)
        assert self.frame_rate is not None
        try:
            k = 0
            while True:
                ok, image = cap.read()
                if not ok:
                    break
                yield round(k * 1e6 / self.frame_rate), image
                k += 1
        finally:
            cap.release()
        if k == 0:
            raise SourceError("the video has no readable frames", path=self.path)


def _to_uint8(image: np.ndarray, path: Path) -> np.ndarray:
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        # 16-bit images: keep the top 8 bits (v2e reads 8-bit frames; say so rather than guess a gamma).
        return (image >> 8).astype(np.uint8)
    raise SourceError(f"unsupported image sample type {image.dtype} (expected 8- or 16-bit)", path=path)


def list_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def read_timestamps(path: Path, unit: str) -> np.ndarray:
    """One time per line (the first whitespace- or comma-separated field), in ``unit``; '#' lines skipped."""
    if not path.is_file():
        raise SourceError("no such timestamps file", path=path)
    scale = TIME_UNITS[unit]
    values: list[int] = []
    with path.open(encoding="utf-8", errors="replace") as fh:
        for number, line in enumerate(fh, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            field0 = text.replace(",", " ").split()[0]
            try:
                value = float(field0)
            except ValueError:
                raise SourceError(f"expected a time in {unit}, got {field0!r}", path=path,
                                  where=f"line {number}") from None
            t = round(value * scale)
            if values and t <= values[-1]:
                raise SourceError(f"time {field0} {unit} is not after the previous line's", path=path,
                                  where=f"line {number}")
            values.append(t)
    return np.array(values, np.int64)


def open_input(path: Path, *, timestamps: Path | None = None, time_unit: str = "s",
               frame_rate: float | None = None) -> FrameInput:
    """An image folder or a video file, with its frame times resolved (errors before any work)."""
    if not path.exists():
        raise SourceError("no such file or folder", path=path)
    if frame_rate is not None and frame_rate <= 0:
        raise ConfigError(f"frame rate must be positive, got {frame_rate}", fix="frame_rate")
    if path.is_dir():
        images = list_images(path)
        if not images:
            raise SourceError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in the folder", path=path)
        if timestamps is not None and frame_rate is not None:
            raise ConfigError("give either frame times or a frame rate, not both", fix="frame_times_or_rate")
        if timestamps is not None:
            times = read_timestamps(timestamps, time_unit)
            if len(times) != len(images):
                raise SourceError(f"{len(times)} timestamps for {len(images)} images in {path}; "
                                  "they must match one to one (file-name order)", path=timestamps)
        elif frame_rate is not None:
            times = np.round(np.arange(len(images)) * (1e6 / frame_rate)).astype(np.int64)
        else:
            raise SourceError("an image folder needs frame times", path=path, fix="frame_times")
        return FrameInput(path, "images", times_us=times, images=images)
    if timestamps is not None:
        raise ConfigError("frame times from a file apply to image folders", path=path, fix="video_frame_rate")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise SourceError("cannot open the video (not a video file, or no codec for it)", path=path)
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    finally:
        cap.release()
    rate = frame_rate or fps
    if not rate or rate <= 0:
        raise SourceError("the video does not state its frame rate", path=path, fix="video_frame_rate")
    return FrameInput(path, "video", frame_rate=rate)
