"""End to end on the tiny built-in sample: synth → convert mvsec → info."""

import pytest
from click.testing import CliRunner

from evprep.cli import main
from evprep.recording import Recording


@pytest.mark.slow(seconds=3)
def test_tiny_sample_converts_and_summarises(tmp_path):
    """Slow because: `evprep synth` renders and emulates a real 20 m traversal before the conversion; the converter
    tests on hand-made bags cannot show that the sample a user first runs converts and summarises."""
    runner = CliRunner()
    res = runner.invoke(main, ["synth", "-o", str(tmp_path), "--preset", "tiny"])
    assert res.exit_code == 0, res.output
    (line,) = res.output.splitlines()
    assert line.startswith(f"wrote {tmp_path / 'mvsec' / 'day1_data.bag'} and day1_gt.bag (day1: ")
    assert line.endswith(" s)")
    out = tmp_path / "day1.h5"
    bags = tmp_path / "mvsec"
    res = runner.invoke(main, ["convert", "mvsec", str(bags / "day1_data.bag"), "--gt", str(bags / "day1_gt.bag"),
                               "-o", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    with Recording(out) as rec:
        assert rec.n_events > 300_000  # a street passing by at 10 m/s makes plenty of events
        assert rec.crs == "EPSG:32618"  # West Philadelphia, UTM 18N
        t0, t1 = rec.time_range()
        assert 1.8 < (t1 - t0) / 1e6 < 2.8  # 20 m at about 10 m/s
        assert rec.n_frames == pytest.approx((t1 - t0) / 1e6 * 20, abs=2)  # DAVIS frames at 20 Hz
        track = rec.poses()
        # the car drives along the route: 1 Hz GPS fixes metres apart, not noise around a point
        from evprep.geo import path_length

        assert path_length(track) > 8
    res = runner.invoke(main, ["info", str(out)])
    assert res.exit_code == 0 and "  skipped     nothing" in res.output
