"""Helpers shared by the source tests: convert a source to a recording, compare event chunks."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from evprep.convert import convert
from evprep.events import EventChunk
from evprep.recording import Recording


def convert_to_recording(tmp_path: Path, src: Any, source_files: Sequence[Path], **kw: Any) -> Recording:
    """Convert ``src`` to ``tmp_path/out.h5`` (closing the source either way) and open the recording."""
    try:
        convert(src, tmp_path / "out.h5", progress=False, overwrite=True, source_files=list(source_files), **kw)
    finally:
        src.close()
    return Recording(tmp_path / "out.h5")


def assert_events_equal(a: EventChunk, b: EventChunk) -> None:
    assert len(a) == len(b) > 0
    for name in "xytp":
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
