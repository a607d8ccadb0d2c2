from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from evprep.cli import main
from evprep.cli.common import error_line
from evprep.errors import ConfigError, FormatError, SourceError
from evprep.events import EventChunk
from evprep.recording import Recording
from evprep.sources.h5events import H5EventsSource, read_pose_csv
from evprep.synth.h5_writer import write_dsec_events, write_v2e_h5
from tests.evprep.sources.helpers import assert_events_equal, convert_to_recording

T0 = 1_620_000_000_123_457  # µs
LAT0, LON0 = 47.377, 8.542


def make_events(n: int = 20_000, seconds: float = 3.0, size: tuple[int, int] = (640, 480), t0: int = T0,
                seed: int = 0) -> EventChunk:
    rng = np.random.default_rng(seed)
    t = np.sort(t0 + rng.integers(0, int(seconds * 1e6), n)).astype(np.int64)
    return EventChunk.from_arrays(rng.integers(0, size[0], n), rng.integers(0, size[1], n), t,
                                  rng.integers(0, 2, n))


def write_latlon_csv(path: Path, t0: int, seconds: float = 4.0) -> Path:
    rows = ["timestamp_us,latitude,longitude,altitude"]
    for k in range(int(seconds * 10)):
        rows.append(f"{t0 + k * 100_000},{LAT0 + k * 1e-5:.8f},{LON0 + k * 2e-5:.8f},410.5")
    path.write_text("\n".join(rows) + "\n")
    return path


def write_local_csv(path: Path, t0: int, seconds: float = 4.0) -> Path:
    rows = ["timestamp_us,easting,northing"]
    rows += [f"{t0 + k * 100_000},{k * 1.5},{-k * 0.5}" for k in range(int(seconds * 10))]
    path.write_text("\n".join(rows) + "\n")
    return path


def run(tmp_path: Path, src: H5EventsSource, files: list[Path]) -> Recording:
    return convert_to_recording(tmp_path, src, files)


@pytest.mark.parametrize("compression", ["none", "gzip", "blosc-zstd"])
def test_dsec_round_trip(tmp_path, compression):
    ev = make_events()
    path = write_dsec_events(tmp_path / "events.h5", ev, compression=compression, chunk=4096)
    poses = write_latlon_csv(tmp_path / "poses.csv", T0 - 500_000)
    src = H5EventsSource(path, poses)
    assert src.layout == "dsec" and src.sensor_size == (640, 480) and src.time_offset_us == int(ev.t[0])
    with run(tmp_path, src, [path, poses]) as rec:
        assert_events_equal(EventChunk.concatenate(rec.iter_events()), ev)
        track = rec.poses()
        assert rec.crs == "EPSG:32632" and len(track) == 40
        assert np.allclose(track.lat, LAT0 + np.arange(40) * 1e-5)
        assert np.allclose(track.alt, 410.5)
        assert rec.sensor_size == (640, 480)


@pytest.mark.parametrize("name", ["events", "event"])
def test_v2e_round_trip_with_frames_and_local_poses(tmp_path, name):
    rel = make_events(size=(346, 260), t0=0)
    rng = np.random.default_rng(1)
    frames = [(k * 500_000, rng.integers(0, 256, (260, 346), dtype=np.uint8)) for k in range(4)]
    path = write_v2e_h5(tmp_path / "v2e.h5", rel, name=name, frames=frames)
    poses = write_local_csv(tmp_path / "poses.csv", T0 - 200_000)
    src = H5EventsSource(path, poses, time_offset_us=T0)
    assert src.layout == "v2e" and src.sensor_size == (346, 260)
    with run(tmp_path, src, [path, poses]) as rec:
        expected = EventChunk(rel.x, rel.y, rel.t + T0, rel.p)
        assert_events_equal(EventChunk.concatenate(rec.iter_events()), expected)
        assert rec.n_frames == 4 and rec.frame_times().tolist() == [t + T0 for t, _ in frames]
        assert np.array_equal(rec.frame(3), frames[3][1])
        assert rec.crs == "local"
        assert np.allclose(rec.poses().easting, np.arange(40) * 1.5)
        assert f'"events_dataset": "{name}"' in rec.attrs["source"]


def test_an_evprep_recording_reads_back_with_its_own_poses(tmp_path):
    ev = make_events(size=(346, 260))
    first = write_dsec_events(tmp_path / "events.h5", ev)
    poses = write_latlon_csv(tmp_path / "poses.csv", T0 - 500_000)
    rec = run(tmp_path, H5EventsSource(first, poses, sensor_size=(346, 260)), [first, poses])
    rec.close()
    again = tmp_path / "again"
    again.mkdir()
    src = H5EventsSource(tmp_path / "out.h5")
    assert src.sensor_size == (346, 260)
    with run(again, src, [tmp_path / "out.h5"]) as back, Recording(tmp_path / "out.h5") as orig:
        assert_events_equal(EventChunk.concatenate(back.iter_events()), ev)
        assert np.array_equal(back.poses().easting, orig.poses().easting) and back.crs == orig.crs


def test_events_outside_the_sensor_are_dropped_and_counted(tmp_path):
    ev = make_events(size=(640, 480))
    path = write_dsec_events(tmp_path / "events.h5", ev)
    poses = write_latlon_csv(tmp_path / "poses.csv", T0 - 500_000)
    with run(tmp_path, H5EventsSource(path, poses, sensor_size=(320, 240)), [path, poses]) as rec:
        inside = (ev.x < 320) & (ev.y < 240)
        assert rec.n_events == int(inside.sum())
        assert rec.counts["events_out_of_bounds"] == int((~inside).sum())


def test_unknown_layout_says_what_was_found(tmp_path):
    path = tmp_path / "weird.h5"
    with h5py.File(path, "w") as h5:
        h5.create_dataset("stuff/values", data=np.zeros((5, 3), np.float32))
        h5.create_dataset("ts", data=np.zeros(5, np.int64))
    with pytest.raises(FormatError) as err:
        H5EventsSource(path)
    assert str(err.value) == (
        f"{path}: unknown event HDF5 layout: expected /events/{{x,y,t,p}} (DSEC) or an N×4 dataset events or "
        "event (v2e); found stuff/values (5, 3) float32, ts (5,) int64"
    )


def test_mvsec_and_ddd_files_get_a_pointer_to_their_command(tmp_path):
    path = tmp_path / "seq_data.hdf5"
    with h5py.File(path, "w") as h5:
        h5.create_dataset("davis/left/events", data=np.zeros((5, 4)))
    with pytest.raises(FormatError, match=r"found davis/left/events \(5, 4\) float64 \(this looks like an MVSEC "
                                          r"HDF5 file: use 'evprep convert mvsec'\)$"):
        H5EventsSource(path)


def test_v2e_dataset_with_the_wrong_shape(tmp_path):
    path = tmp_path / "v2e.h5"
    with h5py.File(path, "w") as h5:
        h5.create_dataset("events", data=np.zeros((5, 3), np.uint32))
    with pytest.raises(FormatError) as err:
        H5EventsSource(path)
    assert str(err.value) == f"{path}: dataset events is (5, 3) uint32, expected v2e's (N, 4) uint32 [t_us, x, y, p]"


def test_dsec_fields_of_different_length(tmp_path):
    path = write_dsec_events(tmp_path / "events.h5", make_events(100))
    with h5py.File(path, "r+") as h5:
        del h5["events/p"]
        h5.create_dataset("events/p", data=np.zeros(99, np.uint8))
    src = H5EventsSource(path)
    with pytest.raises(FormatError) as err:
        list(src.events())
    assert str(err.value) == f"{path}: events/x, y, t, p differ in length (x 100, y 100, t 100, p 99)"


def test_no_positions(tmp_path):
    path = write_dsec_events(tmp_path / "events.h5", make_events(100))
    with pytest.raises(SourceError) as err:
        H5EventsSource(path).poses()
    assert error_line(err.value) == (
        f"{path}: no positions: DSEC event files carry none; give --poses CSV with timestamp_us,latitude,longitude "
        "or timestamp_us,easting,northing"
    )


def test_pose_csv_errors(tmp_path):
    bad_header = tmp_path / "a.csv"
    bad_header.write_text("time,lat,lon\n1,2,3\n")
    with pytest.raises(FormatError) as err:
        read_pose_csv(bad_header)
    assert str(err.value) == (
        f"{bad_header}: pose CSV header is time,lat,lon; expected timestamp_us,latitude,longitude or "
        "timestamp_us,easting,northing"
    )
    bad_value = tmp_path / "b.csv"
    bad_value.write_text("timestamp_us,easting,northing\n1,2,3\n2,x,4\n")
    with pytest.raises(FormatError) as err:
        read_pose_csv(bad_value)
    assert str(err.value) == (
        f"{bad_value}: line 3: expected timestamp_us, easting, northing as numbers, got ['2', 'x', '4']"
    )
    short = tmp_path / "c.csv"
    short.write_text("timestamp_us,easting,northing\n1,2,3\n")
    with pytest.raises(SourceError) as err:
        read_pose_csv(short)
    assert str(err.value) == f"{short}: only 1 pose rows; at least two are needed"


def test_cli_convert_h5(tmp_path):
    ev = make_events()
    path = write_dsec_events(tmp_path / "events.h5", ev, compression="blosc-zstd")
    poses = write_latlon_csv(tmp_path / "poses.csv", T0 - 500_000)
    out = tmp_path / "out.h5"
    result = CliRunner().invoke(main, ["convert", "h5", str(path), "-o", str(out), "--poses", str(poses), "-q"])
    assert result.exit_code == 0, result.output
    assert result.output.splitlines()[0] == f"wrote {out}"
    assert result.output.splitlines()[-1] == "  layout dsec, sensor 640x480"
    result = CliRunner().invoke(main, ["convert", "h5", str(path), "-o", str(out), "--overwrite"])
    assert result.exit_code == 1
    assert result.output.startswith(f"Error: {path}: no positions: DSEC event files carry none")
    result = CliRunner().invoke(main, ["convert", "h5", str(path), "-o", str(out), "--sensor-size", "640by480"])
    assert result.exit_code == 1
    assert result.output == ("Error: --sensor-size: expected WIDTHxHEIGHT with positive integers, such as 346x260, "
                             "got '640by480'\n")


def test_sensor_size_parsing_is_a_config_error():
    from evprep.config_tools import parse_size  # the one size parser --sensor-size uses

    assert parse_size("346x260") == (346, 260)
    with pytest.raises(ConfigError):
        parse_size("0x260")
