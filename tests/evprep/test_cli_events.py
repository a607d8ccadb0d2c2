"""``evprep convert events`` on real bytes: the chain convert → split → stats, and bad input (exact messages).

The chain uses the real AEDAT4 sample (DVXplorer, 2020-11-16, 0.59 s) and the real NMEA car drive
(St Petersburg, 2016-04-11, 6 min at 1 Hz). They were not recorded together: ``--gps-offset`` shifts the GPS
times by GPS_OFFSET_S so that the drive's 181st second falls on the events (a documented, artificial
alignment; the point is that real bytes pass through every stage unchanged).
"""

import numpy as np
import pytest
from click.testing import CliRunner

from evprep.cli import main
from evprep.events import EventChunk
from evprep.recording import open_recording
from evprep.shards import ShardSet
from evprep.sources.camera_files import CameraFileSource
from tests.cli import evprep as run
from tests.evprep.realdata import real_file

AEDAT4 = "tonic/sample.aedat4"
NMEA = "nmea/leaflet_nmealayer_test.nmea"
EVENTS_T0_US = 1_605_537_493_718_345  # first event of sample.aedat4
GPS_T0_US = 1_460_384_357_000_000  # first fix of the drive (14:19:17 UTC)
GPS_OFFSET_S = 145_152_956.5  # puts the events 180.2 s after the first fix


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_chain_convert_split_stats_on_real_bytes(in_tmp):
    code, out = run("convert", "events", real_file(AEDAT4), "--gps", real_file(NMEA), "--gps-offset", GPS_OFFSET_S,
                    "-o", "rec.h5", "-q")
    assert code == 0, out
    lines = out.splitlines()
    assert lines[:2] == ["wrote rec.h5", "  events 111,954 over 0.6 s, frames 0, poses 360 (EPSG:32636, 2,341 m)"]
    assert lines[3] == ("  positions 2020-11-16 14:35:13.500 to 2020-11-16 14:41:12.500 UTC cover 0.590 s of the "
                        "events' 0.590 s (100.0 %)")
    assert lines[-2:] == ["  AEDAT 4.0, sensor 320x240 (from the header), absolute times",
                          "  GPS NMEA: --gps-offset +145152956.500000 s"]
    file_events = EventChunk.concatenate(CameraFileSource(real_file(AEDAT4)).events())
    with open_recording("rec.h5") as rec:
        assert rec.n_events == 111_954 and rec.sensor_size == (320, 240)
        assert rec.time_range() == (EVENTS_T0_US, 1_605_537_494_308_262)
        stored = EventChunk.concatenate(rec.iter_events())
        poses = rec.poses()
    for name in "xytp":
        assert np.array_equal(getattr(stored, name), getattr(file_events, name))
    assert poses.t[0] == GPS_T0_US + int(GPS_OFFSET_S * 1e6)
    # 47 bins of 2,382 events tile the 111,954 events exactly; test-only (an evaluation set) because the
    # events cover 6 m of road: a geographic train/test split needs more than one cell of road.
    code, out = run("split", "rec.h5", "-o", "shards", "--window", "count:2382", "--test-fraction", "1",
                    "--min-events", "1", "-q")
    assert code == 0, out
    assert out.splitlines()[0] == "wrote shards (1 shards, 47 bins, 111,954 events)"
    with ShardSet("shards") as shards:
        bins = shards.bins.sort_values("t_start")
        assert len(bins) == 47 and bins["n_events"].sum() == 111_954
        assert bins["t_start"].iloc[0] == EVENTS_T0_US and bins["t_end"].iloc[-1] == 1_605_537_494_308_262 + 1
        got = [shards.read_bin(int(i)) for i in bins.index]
        t_abs = np.concatenate([b.t.astype(np.int64) + t0 for b, t0 in zip(got, bins["t_start"], strict=True)])
        x = np.concatenate([b.x for b in got])
    assert np.array_equal(t_abs, file_events.t) and np.array_equal(x, file_events.x)  # none lost or repeated
    code, out = run("stats", "shards")
    assert code == 0
    header, row = out.splitlines()[0].split(), out.splitlines()[1].split()
    stats = dict(zip(header, row, strict=True))
    assert stats["total"] == "47" and stats["events"] == "111954" and stats["dropped_no_pose"] == "0"


def test_poses_are_interpolated_only_inside_the_gps_span(in_tmp):
    # Shift the GPS so that its last fix falls 0.3 s after the first event: later bins have no position.
    gps_end_us = EVENTS_T0_US + 300_000
    offset_s = (gps_end_us - 1_460_384_716_000_000) / 1e6
    code, out = run("convert", "events", real_file(AEDAT4), "--gps", real_file(NMEA), "--gps-offset", offset_s,
                    "-o", "rec.h5", "-q")
    assert code == 0, out
    assert "cover 0.300 s of the events' 0.590 s (50.9 %)" in out
    code, out = run("split", "rec.h5", "-o", "shards", "--window", "time:10ms", "--test-fraction", "1",
                    "--min-events", "1", "-q")
    assert code == 0, out
    with ShardSet("shards") as shards:
        centres = (shards.bins["t_start"] + shards.bins["t_end"]) / 2
        assert len(shards.bins) == 30 and centres.max() <= gps_end_us
        assert np.isfinite(shards.bins["easting"]).all()
    assert "no_pose 28" in out


def bad(args, message, tmp):
    code, out = run("convert", "events", *args, "-o", "out.h5", "-q")
    assert (code, out) == (1, f"Error: {message}\n")
    assert not (tmp / "out.h5").exists() and not list(tmp.glob("*.partial*"))


def test_bad_input_messages(in_tmp):
    aedat, nmea = real_file(AEDAT4), real_file(NMEA)
    bad([aedat, "--gps", nmea],
        f"{aedat}: position fixes (2016-04-11 14:19:17.000 to 2016-04-11 14:25:16.000 UTC) do not overlap the events "
        "(2020-11-16 14:38:13.718 to 2020-11-16 14:38:14.308 UTC); shift the GPS times with --gps-offset SECONDS "
        "(now +0.000000 s) or the event times with --time-offset SECONDS", in_tmp)
    raw = real_file("faery/evt2.raw")
    bad([raw, "--gps", nmea], f"{raw}: the Prophesee RAW EVT 2.0 file does not give the sensor size (camera plugin "
                              "hal_plugin_gen3_fx3); give --width and --height", in_tmp)
    bad([raw, "--gps", nmea, "--width", "640"],
        "give both --width and --height, or neither (then the file's header gives the size)", in_tmp)
    bad([raw, "--gps", nmea, "--width", "640", "--height", "480"],
        f"{nmea}: cannot align the GPS (absolute UTC times) with the events (Prophesee RAW EVT 2.0 times are "
        "relative to the recording's start): give --gps-offset SECONDS (added to the GPS times) to place the fixes "
        "on the event clock", in_tmp)
    bad([aedat], f"{aedat}: a recording needs positions: give --gps FILE (NMEA, GPX, NavSatFix bag or CSV)", in_tmp)
    unknown = in_tmp / "x.raw"
    unknown.write_bytes(b"% evt 4.0\n" + b"\0" * 64)
    bad([unknown, "--gps", nmea], f"{unknown}: unknown RAW event format '% evt 4.0' in the header; supported: "
                                  "evt 2.0, evt 2.1, evt 3.0 (RAW) and DAT", in_tmp)
    head = in_tmp / "head.aedat4"
    head.write_bytes(aedat.read_bytes()[:1000])
    bad([head, "--gps", nmea], f"{head}: truncated AEDAT 4.0 file: the header needs 2,334 bytes, the file has 1,000",
        in_tmp)
    gpx = in_tmp / "t.gpx"
    gpx.write_text('<?xml version="1.0"?><gpx version="1.1" xmlns="http://www.topografix.com/GPX/1/1"><trk><trkseg>'
                   '<trkpt lat="60" lon="30"/><trkpt lat="60.1" lon="30"/></trkseg></trk></gpx>')
    bad([aedat, "--gps", gpx], f"{gpx}: the GPX file has no timestamps: none of its 2 track points has a <time>; "
                               "positions cannot be placed on the events' clock", in_tmp)


def test_truncated_aedat4_converts_what_came_before_the_cut_and_counts_it(in_tmp):
    cut = in_tmp / "cut.aedat4"
    cut.write_bytes(real_file(AEDAT4).read_bytes()[:500_000])
    code, out = run("convert", "events", cut, "--gps", real_file(NMEA), "--gps-offset", GPS_OFFSET_S, "-o",
                    "out.h5", "-q")
    assert code == 0, out
    assert out.splitlines()[1] == "  events 59,065 over 0.3 s, frames 0, poses 360 (EPSG:32636, 2,341 m)"
    assert out.splitlines()[4] == ("  skipped or repaired: aedat_bytes_lost 5,910, aedat_packets_truncated 1, "
                                   "nmea_proprietary 360, nmea_repeated_fixes 360, nmea_sentences_ignored 2,121")


def test_convert_h5_takes_a_gps_file_too(in_tmp):
    code, out = run("convert", "events", real_file(AEDAT4), "--gps", real_file(NMEA), "--gps-offset", GPS_OFFSET_S,
                    "-o", "rec.h5", "-q")
    assert code == 0, out
    # An evprep recording is DSEC layout with an absolute /t_offset: the same GPS offset applies.
    code, out = run("convert", "h5", "rec.h5", "--gps", real_file(NMEA), "--gps-offset", GPS_OFFSET_S, "-o",
                    "again.h5", "-q")
    assert code == 0, out
    assert out.splitlines()[1] == "  events 111,954 over 0.6 s, frames 0, poses 360 (EPSG:32636, 2,341 m)"
    code, out = run("convert", "h5", "rec.h5", "--gps", real_file(NMEA), "--poses", "rec.h5", "-o", "x.h5", "-q")
    assert (code, out) == (1, "Error: give --poses or --gps, not both\n")


def test_csv_events_out_of_order_and_outside_the_sensor_follow_the_project_rules(in_tmp):
    events = in_tmp / "ev.csv"
    events.write_text("t,x,y,p\n" + "".join(f"{t},{t % 8},{t % 6},{t % 2}\n" for t in range(0, 2_000_000, 1000))
                      + "1500000,3,3,1\n2000500,9,1,1\n")  # one event back in time, one outside 8x6
    gps = in_tmp / "gps.csv"
    gps.write_text("t_us,lat,lon\n0,60.0,30.0\n1000000,60.0001,30.0\n2500000,60.0002,30.0\n")
    code, out = run("convert", "events", events, "--gps", gps, "--gps-offset", "0", "--width", "8", "--height", "6",
                    "-o", "out.h5", "-q")
    assert code == 0, out
    lines = out.splitlines()
    assert lines[1] == "  events 2,001 over 2.0 s, frames 0, poses 3 (EPSG:32636, 22 m)"
    assert lines[4] == "  skipped or repaired: chunks_reordered 1, events_out_of_bounds 1"
    assert lines[5] == "  CSV text, sensor 8x6 (from the options), relative times"
    assert lines[6] == "  GPS CSV: --gps-offset +0.000000 s"


@pytest.mark.parametrize(("name", "count", "size"), [
    ("faery/evt2.raw", 521_252, ["--width", "640", "--height", "480"]),
    ("expelliarmus/evt2_sample.raw", 539_481, ["--width", "640", "--height", "480"]),
    ("faery/dvs.es", 473_225, []),
])
def test_every_real_camera_file_converts_with_the_real_navsatfix_bag(in_tmp, name, count, size):
    from evprep.sources.gps_files import read_gps_file

    bag = real_file("rosbags/rl_test1.bag")
    first_fix_us = int(read_gps_file(bag).track.t[0])
    first_event_us = int(next(CameraFileSource(real_file(name), sensor_size=(640, 480)).events()).t[0])
    offset_s = (first_event_us - 1_000_000 - first_fix_us) / 1e6  # the drive starts 1 s before the events
    code, out = run("convert", "events", real_file(name), "--gps", bag, "--gps-offset", offset_s, *size, "-o",
                    "out.h5", "-q")
    assert code == 0, out
    assert out.splitlines()[1].startswith(f"  events {count:,} over ")
    assert out.splitlines()[-1] == f"  GPS BAG /fix: --gps-offset {offset_s:+.6f} s"
    with open_recording("out.h5") as rec:
        assert rec.n_events == count and len(rec.poses()) == 989


def test_time_offset_takes_a_unit_in_both_commands(in_tmp):
    events = in_tmp / "ev.csv"
    events.write_text("t,x,y,p\n" + "".join(f"{t},{t % 8},{t % 6},{t % 2}\n" for t in range(0, 2_000_000, 1000)))
    gps = in_tmp / "gps.csv"
    gps.write_text("t_us,lat,lon\n0,60.0,30.0\n1000000,60.0001,30.0\n2500000,60.0002,30.0\n")
    spans = {}
    for offset in ("2.5", "2.5s", "2500ms", "2500000us"):  # a bare number is seconds for convert events
        code, out = run("convert", "events", events, "--gps", gps, "--gps-offset", "2.5", "--width", "8",
                        "--height", "6", "--time-offset", offset, "-o", "out.h5", "-q", "--overwrite")
        assert code == 0, out
        assert "  CSV text, sensor 8x6 (from the options), relative times shifted by +2.5 s" in out.splitlines()
        spans[offset] = open_recording(in_tmp / "out.h5").time_range()
    assert set(spans.values()) == {(2_500_000, 4_499_000)}
    code, out = run("convert", "events", events, "--gps", gps, "--time-offset", "2.5h", "-o", "x.h5")
    assert code == 1 and ("Error: --time-offset: '2.5h' is not a time offset; expected a number with "
                          "a unit, e.g. 2.5s, 40ms or 1700000000000000us") in out
    code, out = run("convert", "h5", events, "--time-offset", "1e300s", "-o", "x.h5")
    assert code == 1 and "Error: --time-offset: '1e300s' is out of range (at most ±4611686018427387904 µs)" in out


def test_convert_h5_time_offset_with_a_unit_and_the_old_bare_microseconds(in_tmp):
    code, out = run("convert", "events", real_file(AEDAT4), "--gps", real_file(NMEA), "--gps-offset", GPS_OFFSET_S,
                    "-o", "rec.h5", "-q")
    assert code == 0, out
    for offset, note in (("1605537493s", False), ("1605537493000ms", False), ("1605537493000000", True)):
        result = CliRunner().invoke(main, ["convert", "h5", "rec.h5", "--gps", str(real_file(NMEA)), "--gps-offset",
                                           str(GPS_OFFSET_S), "--time-offset", offset, "-o", "again.h5", "-q",
                                           "--overwrite"])
        assert result.exit_code == 0, result.output
        assert open_recording(in_tmp / "again.h5").time_range()[0] == 1_605_537_493_000_000  # its times start at 0
        expected = ("Note: --time-offset 1605537493000000 is read as µs (a bare number's old meaning in convert h5); "
                    "write 1605537493000000us or 1605537493s to be explicit (seconds, as in convert events)\n")
        assert (expected in result.output) is note
