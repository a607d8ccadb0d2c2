"""The whole split pipeline on real recording files: shard contents equal the recording's events."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evprep.recording import Recording
from evprep.shards import ShardSet
from evprep.split.config import build_config
from evprep.split.pipeline import build_split
from evprep.synth.tiny import write_straight_drive


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    d = tmp_path_factory.mktemp("drives")
    return [write_straight_drive(d / f"d{k}.h5", length_m=600.0, frames=True, seed=k, northing_m=float(k),
                                 t0_us=1_600_000_000_000_000 + k * 10**10) for k in range(2)]


def _check_events_match(out: Path, drives: list[Path]) -> ShardSet:
    ds = ShardSet(out)
    recs = {p.stem: Recording(p) for p in drives}
    for i in np.linspace(0, len(ds) - 1, 25).astype(int):
        row = ds.bins.iloc[i]
        b = ds.read_bin(int(i))
        ref = recs[row["recording"]].events_between(int(row["t_start"]), int(row["t_end"]))
        assert len(ref) == row["n_events"] == len(b.x)
        assert np.array_equal(b.x, ref.x) and np.array_equal(b.y, ref.y) and np.array_equal(b.p, ref.p)
        assert np.array_equal(b.t, ref.t - row["t_start"])
    for rec in recs.values():
        rec.close()
    return ds


def test_time_bins_hold_exactly_the_recordings_events(drives: list[Path], tmp_path: Path) -> None:
    cfg = build_config(window="time:250ms", stride="time:200ms", min_events=1, cell_m=100.0, queries="random:0.3")
    out = build_split(drives, tmp_path / "out", cfg, progress=False).directory
    ds = _check_events_match(out, drives)
    assert ds.has_frames
    # The frame of each bin is the recording's frame nearest the bin centre (frames every 50 ms, value k % 256).
    for i in (0, 7, len(ds) - 1):
        row = ds.bins.iloc[i]
        start = 1_600_000_000_000_000 + (10**10 if row["recording"] == "d1" else 0)
        centre = (row["t_start"] + row["t_end"]) // 2 - start
        nearest = int(np.ceil(centre / 50_000 - 0.5))  # a tie goes to the earlier frame
        assert int(ds.read_bin(i).frame[0, 0]) == nearest % 256


def test_count_bins_with_a_distance_stride(drives: list[Path], tmp_path: Path) -> None:
    cfg = build_config(window="count:1500", stride="distance:5m", min_events=1, cell_m=100.0, frames=False)
    out = build_split(drives, tmp_path / "out", cfg, progress=False).directory
    ds = _check_events_match(out, drives)
    assert (ds.bins["n_events"] == 1500).all() and not ds.has_frames
    # Anchors every 5 m at 10 m/s: one bin every 0.5 s of each drive (before the split removes some).
    starts = np.sort(ds.bins.loc[ds.bins["recording"] == "d0", "t_start"].to_numpy()) - 1_600_000_000_000_000
    assert np.all(np.mod(starts, 500_000) == 0)


def test_frames_are_skipped_when_a_recording_has_none(drives: list[Path], tmp_path: Path) -> None:
    plain = write_straight_drive(tmp_path / "plain.h5", length_m=600.0, seed=5)
    cfg = build_config(window="time:1s", min_events=1, cell_m=100.0)
    out = build_split([*drives, plain], tmp_path / "out", cfg, progress=False).directory
    ds = ShardSet(out)
    assert not ds.has_frames and ds.manifest["frames_note"] == "not every recording has frames"
    assert ds.read_bin(0).frame is None


def test_manifest_records_the_resolved_config_and_inputs(drives: list[Path], tmp_path: Path) -> None:
    from evprep.manifest import sha256_file

    cfg = build_config(window="time:1s", min_events=1, cell_m=100.0)
    out = build_split(drives, tmp_path / "out", cfg, progress=False).directory
    m = ShardSet(out).manifest
    assert m["config"]["stride"] == "time:1s" and m["config"]["buffer_m"] == 25.0
    assert m["config_hash"] == cfg.hash()
    assert [r["sha256"] for r in m["recordings"]] == [sha256_file(p) for p in drives]
    assert m["thresholds"] == {"lambda_m": 10.0, "delta_m": 25.0, "phi_m": 20.0, "random_negatives": 500,
                               "hard_negatives": 10, "buffer_m": 25.0}
    assert sum(s["bins"] for s in m["shards"]) == m["counts"]["bins"] == len(ShardSet(out))


def test_test_only_dataset_for_evaluation(drives: list[Path], tmp_path: Path) -> None:
    # The paper uses DDD17 for testing only: test_fraction = 1 puts every bin into the test split.
    cfg = build_config(window="time:1s", min_events=1, cell_m=100.0, test_fraction=1.0, phi_m=60.0)
    summary = build_split(drives, tmp_path / "out", cfg, progress=False)
    ds = ShardSet(summary.directory)
    assert set(ds.bins["split"]) == {"test"} and len(ds) == 120
    assert ds.manifest["guarantee"]["min_train_test_distance_m"] is None and ds.manifest["guarantee"]["holds"]
    assert summary.lines()[3] == "  buffer 25 m removed 0 training bins; no training split"
    assert (ds.bins["role"] == 1).sum() == 30
