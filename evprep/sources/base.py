"""The protocol every raw-format reader implements (DESIGN §3)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from evprep.events import EventChunk
from evprep.geo import PoseTrack


class Frame(NamedTuple):
    """One intensity frame: absolute µs and a uint8 (H, W) image."""

    t: int
    image: np.ndarray


@runtime_checkable
class Source(Protocol):
    """A raw recording. Readers stream: memory stays bounded whatever the recording size."""

    name: str
    sensor_size: tuple[int, int]  # (width, height)

    def events(self, chunk: int = 1_000_000) -> Iterator[EventChunk]:
        """Time-ordered chunks of at most about ``chunk`` events."""
        ...

    def poses(self) -> PoseTrack:
        """Timestamps (absolute µs, the events' clock) and positions (UTM after projection, or local)."""
        ...

    def frames(self) -> Iterator[Frame]:
        """Intensity frames, time-ordered; empty when the source has none."""
        ...

    def describe(self) -> dict[str, Any]:
        """Provenance: files, sizes, topics, and counts of skipped or repaired items so far."""
        ...

    def counts(self) -> dict[str, int]:
        """Skipped or repaired items, by reason (complete after events(), poses() and frames() ran)."""
        ...
