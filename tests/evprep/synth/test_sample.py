"""The built-in sample: presets, the `evprep synth` command, and every format through its converter."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from evprep.cli import main
from evprep.errors import EvprepError
from evprep.recording import Recording
from evprep.synth.sample import FORMATS, GPS_RATES, PRESETS, parse_formats, plan


def test_presets_plan_distinct_traversals_at_plausible_hours():
    _, specs = plan("quickstart", seed=7)
    assert [s.name for s in specs] == ["day1", "night1", "rain1"]
    assert [s.condition for s in specs] == ["day", "night", "rain"]
    assert len({s.seed for s in specs}) == len(specs)
    hours = [(s.start_time_us // 3_600_000_000 - 4) % 24 for s in specs]  # EDT = UTC − 4
    assert hours == [11, 22, 16]
    assert set(PRESETS) == {"tiny", "small", "quickstart", "full"}
    assert all(p.traversals for p in PRESETS.values())


def test_parse_formats_keeps_order_and_refuses_unknown_names():
    assert parse_formats("ddd17, mvsec,ddd17") == ("ddd17", "mvsec")
    with pytest.raises(EvprepError, match=r"^formats: expected a comma-separated list of mvsec, ddd17, robotcar, "
                                          r"brisbane, got 'mvsec,hdf5'$"):
        parse_formats("mvsec,hdf5")
    with pytest.raises(EvprepError, match=r"got ' , '$"):
        parse_formats(" , ")


def test_synth_cli_refuses_unknown_preset_and_format(tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["synth", "-o", str(tmp_path), "--formats", "mvsec,rosbag"])
    assert res.exit_code == 1
    assert res.output == ("Error: formats: expected a comma-separated list of mvsec, ddd17, robotcar, brisbane, "
                          "got 'mvsec,rosbag'\n")
    res = runner.invoke(main, ["synth", "-o", str(tmp_path), "--preset", "huge"])
    assert res.exit_code == 2 and "'huge' is not one of" in res.output


@pytest.fixture(scope="module")
def tiny_all_formats(tmp_path_factory):
    out = tmp_path_factory.mktemp("sample")
    res = CliRunner().invoke(main, ["synth", "-o", str(out), "--preset", "tiny", "--formats", ",".join(FORMATS)])
    assert res.exit_code == 0, res.output
    return out, res.output.splitlines()


@pytest.mark.slow(seconds=9)
def test_synth_writes_every_layout_and_reuses_it(tiny_all_formats):
    """Slow because: the module's fixture renders the tiny sample (a street emulated at 346×260) and writes it in all
    four raw layouts; only a real render shows each layout's files and that a second synth reuses them."""
    out, lines = tiny_all_formats
    assert [line.split(" (")[0] for line in lines] == [
        f"wrote {out / 'mvsec' / 'day1_data.bag'} and day1_gt.bag",
        f"wrote {out / 'ddd17' / 'day1.hdf5'}",
        f"wrote {out / 'robotcar' / 'day1'}",
        f"wrote {out / 'brisbane' / 'day1.parquet'} and day1.nmea",
    ]
    assert not list(out.rglob("*.partial*"))
    stamp = (out / "mvsec" / "day1_data.bag").stat().st_mtime_ns
    res = CliRunner().invoke(main, ["synth", "-o", str(out), "--preset", "tiny", "--formats", "mvsec"])
    assert res.exit_code == 0 and res.output.startswith(f"wrote {out / 'mvsec' / 'day1_data.bag'}")
    assert (out / "mvsec" / "day1_data.bag").stat().st_mtime_ns == stamp  # done before: not rendered again


def _convert(args, tmp_path, name):
    out = tmp_path / f"{name}.h5"
    res = CliRunner().invoke(main, ["convert", *args, "-o", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    return out


@pytest.mark.slow(seconds=2)
def test_every_format_passes_through_its_converter(tiny_all_formats, tmp_path):
    """Slow because: it converts the four rendered recordings (over 300 000 events each) with their real converters;
    the converters' tests on hand-made files cannot show that one traversal in four formats agrees on place and time."""
    raw, _ = tiny_all_formats
    m = raw / "mvsec"
    recordings = {
        "mvsec": _convert(["mvsec", str(m / "day1_data.bag"), "--gt", str(m / "day1_gt.bag")], tmp_path, "mvsec"),
        "ddd17": _convert(["ddd17", str(raw / "ddd17" / "day1.hdf5")], tmp_path, "ddd17"),
        "robotcar": _convert(["robotcar", str(raw / "robotcar" / "day1")], tmp_path, "robotcar"),
        "brisbane": _convert(["brisbane", "--events", str(raw / "brisbane" / "day1.parquet"), "--nmea",
                              str(raw / "brisbane" / "day1.nmea"), "--gps-offset", "0"], tmp_path, "brisbane"),
    }
    centres = {}
    for fmt, path in recordings.items():
        with Recording(path) as rec:
            assert rec.crs == "EPSG:32618", fmt  # West Philadelphia, UTM 18N
            assert rec.sensor_size == (346, 260), fmt
            assert rec.n_events > 300_000, fmt  # a street passing by at 10 m/s
            t0, t1 = rec.time_range()
            assert 1.5 < (t1 - t0) / 1e6 < 3.0, fmt
            track = rec.poses()
            inside = (track.t >= t0) & (track.t <= t1)  # absolute µs, like time_range
            # each receiver at its own rate: 1 Hz (MVSEC, DDD17, Brisbane) to 50 Hz (RobotCar INS)
            assert inside.sum() >= int(GPS_RATES[fmt][0] * (t1 - t0) / 1e6) - 1, fmt
            centres[fmt] = np.array([np.median(track.easting[inside]), np.median(track.northing[inside])])
            if fmt in ("mvsec", "ddd17", "robotcar"):
                assert rec.n_frames > 20, fmt
    # the four recordings of one traversal are at the same place (within the receivers' noise)
    spread = max(np.hypot(*(a - b)) for a in centres.values() for b in centres.values())
    assert spread < 15.0
