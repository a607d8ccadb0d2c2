"""The built-in sample: MVSEC-layout bags of the procedural drive, in a few sizes (presets)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from evprep.synth.drive import DriveConfig, generate_drive
from evprep.synth.mvsec_writer import GpsFixes, LocalPoses, write_mvsec_data_bag, write_mvsec_gt_bag


@dataclass(frozen=True)
class Traversal:
    name: str
    brightness: float
    traversal_seed: int
    start_offset_s: float  # traversals happen at different times of day


PRESETS: dict[str, tuple[DriveConfig, tuple[Traversal, ...]]] = {
    "tiny": (DriveConfig(duration_s=2.0, render_hz=250.0), (Traversal("day1", 1.0, 1, 0.0),)),
    "quickstart": (
        DriveConfig(duration_s=12.0),
        (Traversal("day1", 1.0, 1, 0.0), Traversal("night1", 0.2, 2, 36_000.0)),
    ),
}


def write_sample(out_dir: Path, preset: str = "quickstart", seed: int = 7) -> list[tuple[Path, Path]]:
    """Write ``<traversal>_data.bag`` + ``<traversal>_gt.bag`` for each traversal of the preset."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    base, traversals = PRESETS[preset]
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for trav in traversals:
        cfg = replace(
            base, route_seed=seed, traversal_seed=seed * 1000 + trav.traversal_seed, brightness=trav.brightness,
            t0_us=base.t0_us + int(trav.start_offset_s * 1e6),
            noise_events_hz=base.noise_events_hz * (1 + 4 * (1 - trav.brightness)),
        )
        drive = generate_drive(cfg)
        data = write_mvsec_data_bag(out_dir / f"{trav.name}_data.bag", drive.events, drive.frames)
        status = np.zeros(len(drive.gps_t), np.int8)
        gps = GpsFixes(drive.gps_t, drive.gps_lat, drive.gps_lon, np.full(len(drive.gps_t), 12.0), status)
        poses = LocalPoses(drive.pose_t, drive.pose_x, drive.pose_y, np.zeros(len(drive.pose_t)))
        gt = write_mvsec_gt_bag(out_dir / f"{trav.name}_gt.bag", gps=gps, poses=poses)
        written.append((data, gt))
    return written
