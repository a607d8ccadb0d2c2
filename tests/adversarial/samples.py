"""Valid sample files in every format evprep reads, small enough to be damaged hundreds of times.

Each sample is written by the project's own writers (the same ones the format tests use) into one folder;
:func:`build_samples` returns their paths and the facts a recoverable-damage case is checked against.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from evprep.events import EventChunk
from evprep.synth.brisbane_writer import write_brisbane_parquet, write_nmea
from evprep.synth.h5_writer import write_dsec_events
from evprep.synth.mvsec_writer import pack_event_array, split_messages, write_mvsec_gt_bag, write_mvsec_hdf5
from evprep.synth.robotcar_writer import write_traversal
from tests.evprep.mvsec_fixtures import make_case
from tests.evprep.sources.test_brisbane import T0 as BRISBANE_T0
from tests.evprep.sources.test_brisbane import fixes as brisbane_fixes
from tests.evprep.sources.test_brisbane import make_events as brisbane_events
from tests.evprep.sources.test_ddd17 import good_rows, write_rows
from tests.evprep.sources.test_mvsec import write_raw_event_bag
from tests.evprep.split.fixtures import write_hand_made

MVSEC_EVENTS = 5_000
DDD17_ROWS = 256  # 10 events per packet
BRISBANE_EVENTS = 3_000
DSEC_EVENTS = 4_000


@dataclass
class Samples:
    root: Path
    files: dict[str, Path] = field(default_factory=dict)
    mvsec_messages: list[EventChunk] = field(default_factory=list)
    brisbane: EventChunk | None = None
    dsec: EventChunk | None = None

    def __getitem__(self, key: str) -> Path:
        return self.files[key]


def write_mvsec_bag(path: Path, messages: list[EventChunk]) -> Path:
    return write_raw_event_bag(path, [pack_event_array(i, int(m.t[-1]), m) for i, m in enumerate(messages)])


def pose_csv(path: Path, t: np.ndarray, x: np.ndarray, y: np.ndarray) -> Path:
    path.write_text("timestamp_us,easting,northing\n" + "".join(
        f"{int(a)},{b:.3f},{c:.3f}\n" for a, b, c in zip(t, x, y, strict=True)))
    return path


def build_samples(root: Path) -> Samples:
    """Every valid sample (about 20 s on two shared cores)."""
    from click.testing import CliRunner

    from evprep.cli import main

    root.mkdir(parents=True, exist_ok=True)
    s = Samples(root)
    case = make_case(n_events=MVSEC_EVENTS, seconds=2.0, n_frames=3)
    s.mvsec_messages = list(split_messages(case.events, 33_333))
    s.files["mvsec_data"] = write_mvsec_bag(root / "seq_data.bag", s.mvsec_messages)
    s.files["mvsec_gt"] = write_mvsec_gt_bag(root / "seq_gt.bag", gps=case.gps)
    s.files["mvsec_h5_data"], s.files["mvsec_h5_gt"] = write_mvsec_hdf5(
        root / "seq_data.hdf5", root / "seq_gt.hdf5", case.events, case.poses)
    s.files["ddd17"] = root / "rec1487350455.hdf5"
    write_rows(s.files["ddd17"], good_rows(DDD17_ROWS))
    s.brisbane = brisbane_events(n=BRISBANE_EVENTS)
    s.files["brisbane_events"] = write_brisbane_parquet(root / "traverse.parquet", s.brisbane, row_group_size=1000)
    camera_t, lat, lon = brisbane_fixes(BRISBANE_T0 - 1_000_000)
    s.files["brisbane_nmea"] = write_nmea(root / "traverse.nmea", camera_t, lat, lon)
    s.files["robotcar"] = write_traversal(root / "robotcar", n_images=4, image_size=(128, 96))
    s.dsec = case.events[:DSEC_EVENTS]
    s.files["dsec"] = write_dsec_events(root / "events.h5", s.dsec, compression="blosc-zstd", chunk=512)
    s.files["dsec_poses"] = pose_csv(root / "poses.csv", case.poses.t, case.poses.x, case.poses.y)
    # A recording and a shard directory, written by evprep itself.
    s.files["recording"] = root / "recording.h5"
    result = CliRunner().invoke(main, ["convert", "mvsec", str(s["mvsec_data"]), "--gt", str(s["mvsec_gt"]),
                                       "-o", str(s["recording"]), "--compression", "gzip-1", "-q"])
    assert result.exit_code == 0, result.output
    a, b = write_hand_made(root / "hand")
    s.files["rec_a"], s.files["rec_b"] = a, b
    s.files["shards"] = root / "shards"
    from tests.evprep.split.test_cli_split import HAND_FLAGS

    result = CliRunner().invoke(main, ["split", str(a), str(b), "-o", str(s["shards"]), *HAND_FLAGS])
    assert result.exit_code == 0, result.output
    return s
