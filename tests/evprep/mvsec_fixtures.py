"""Small MVSEC-layout files for the tests, written with the project's own writers."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evprep.events import EventChunk
from evprep.synth.mvsec_writer import (
    GpsFixes,
    LocalPoses,
    write_mvsec_data_bag,
    write_mvsec_gt_bag,
)

T0 = 1_506_117_000_123_456  # µs, deliberately not on a millisecond boundary
LAT0, LON0 = 39.952, -75.193


@dataclass
class MvsecCase:
    events: EventChunk
    frames: list[tuple[int, np.ndarray]]
    gps: GpsFixes
    poses: LocalPoses


def make_case(n_events: int = 20_000, seconds: float = 2.0, seed: int = 0, n_frames: int = 5) -> MvsecCase:
    rng = np.random.default_rng(seed)
    t = np.sort(T0 + rng.integers(0, int(seconds * 1e6), n_events)).astype(np.int64)
    events = EventChunk.from_arrays(rng.integers(0, 346, n_events), rng.integers(0, 260, n_events), t,
                                    rng.integers(0, 2, n_events))
    frames = [(T0 + int(k * seconds * 1e6 / n_frames), rng.integers(0, 256, (260, 346), dtype=np.uint8))
              for k in range(n_frames)]
    gps_t = T0 - 500_000 + np.arange(0, int((seconds + 1) * 1e6), 200_000, dtype=np.int64)
    m = len(gps_t)
    gps = GpsFixes(gps_t, LAT0 + np.linspace(0, 5e-4, m), LON0 + np.linspace(0, 3e-4, m), np.full(m, 20.0),
                   np.zeros(m, np.int8))
    pose_t = T0 + np.arange(0, int(seconds * 1e6), 100_000, dtype=np.int64)
    k = len(pose_t)
    poses = LocalPoses(pose_t, np.linspace(0, 20, k), np.linspace(0, 5, k), np.zeros(k))
    return MvsecCase(events, frames, gps, poses)


def write_case(folder: Path, case: MvsecCase, *, name: str = "seq", gps: bool = True, poses: bool = True,
               message_us: int = 33_333) -> tuple[Path, Path]:
    data = write_mvsec_data_bag(folder / f"{name}_data.bag", case.events, case.frames, message_us=message_us)
    gt = write_mvsec_gt_bag(folder / f"{name}_gt.bag", gps=case.gps if gps else None,
                            poses=case.poses if poses else None)
    return data, gt
