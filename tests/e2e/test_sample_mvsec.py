"""End to end on the built-in sample: synth → convert mvsec → info (the quickstart's chain)."""

import pytest
from click.testing import CliRunner

from evprep.cli import main
from evprep.recording import Recording


@pytest.mark.slow
def test_tiny_sample_converts_and_summarises(tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["synth", "-o", str(tmp_path), "--preset", "tiny"])
    assert res.exit_code == 0, res.output
    assert res.output.splitlines() == [f"wrote {tmp_path / 'day1_data.bag'} and day1_gt.bag"]
    out = tmp_path / "day1.h5"
    res = runner.invoke(main, ["convert", "mvsec", str(tmp_path / "day1_data.bag"), "--gt",
                               str(tmp_path / "day1_gt.bag"), "-o", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    with Recording(out) as rec:
        assert rec.n_events > 100_000  # a moving facade makes plenty of events
        assert rec.crs == "EPSG:32618"  # West Philadelphia, UTM 18S
        assert 10 < rec.n_frames < 60
        t0, t1 = rec.time_range()
        assert 1.9 < (t1 - t0) / 1e6 <= 2.0
        track = rec.poses()
        # the car drives along the route: tens of metres in two seconds, not GPS noise around a point
        from evprep.geo import path_length

        assert path_length(track) > 5
    res = runner.invoke(main, ["info", str(out)])
    assert res.exit_code == 0 and "  skipped     nothing" in res.output
