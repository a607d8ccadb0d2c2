"""``evprep emulate``: inputs, outputs, options, messages and exit codes."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from evprep.emulator import DvsParams, emulate, kernels
from evprep.emulator.v2e_text import read_v2e_text
from evprep.events import EventChunk
from evprep.recording import Recording
from tests.cli import evprep as run

W, H = 64, 48


def scene(k: int) -> np.ndarray:
    """A BGR frame of a bar pattern moving 2 px per frame."""
    xx = np.arange(W)[None, :].repeat(H, 0)
    grey = np.where(((xx + 2 * k) // 8) % 2 == 0, 200, 40).astype(np.uint8)
    return np.dstack([grey, grey, grey])


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    d = tmp_path / "frames"
    d.mkdir()
    for k in range(10):
        cv2.imwrite(str(d / f"frame_{k:04d}.png"), scene(k))
    return d


def test_image_folder_with_frame_rate_to_recording(folder: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.h5"
    code, output = run("emulate", folder, "-o", out, "--frame-rate", "100", "--dvs-params", "clean", "-q")
    assert code == 0, output
    assert output.splitlines()[0] == f"wrote {out}"
    assert "frames 10 (emulated 10)" in output
    with Recording(out) as rec:
        assert rec.sensor_size == (W, H)
        assert rec.n_frames == 10
        assert rec.frame_times().tolist() == [k * 10_000 for k in range(10)]
        t0, t1 = rec.time_range()
        assert t0 > 0 and t1 <= 90_000  # frame k at k/F s, time offset 0
        emulator = json.loads(rec.attrs["emulator"])
        assert emulator["params"]["sigma_thres"] == 0.02
        assert emulator["statistics"]["source_frames"] == 10
        assert emulator["backend"] == ("numba" if kernels.HAVE_NUMBA else "numpy")
        events = EventChunk.concatenate(rec.iter_events())
    # The CLI adds nothing to the library: the same frames through emulate() give the same events.
    frames = [(k * 10_000, cv2.cvtColor(scene(k), cv2.COLOR_BGR2GRAY)) for k in range(10)]
    from evprep.emulator import params_from_preset

    lib = EventChunk.concatenate(emulate(frames, params_from_preset("clean"), seed=0))
    for name in ("x", "y", "t", "p"):
        assert np.array_equal(getattr(events, name), getattr(lib, name))


def test_same_seed_same_file_other_seed_other_events(folder: Path, tmp_path: Path) -> None:
    outs = []
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        out = tmp_path / f"{name}.h5"
        assert run("emulate", folder, "-o", out, "--frame-rate", "500", "--seed", seed, "-q")[0] == 0
        with Recording(out) as rec:
            outs.append(EventChunk.concatenate(rec.iter_events()))
    assert np.array_equal(outs[0].t, outs[1].t) and np.array_equal(outs[0].x, outs[1].x)
    assert not (len(outs[0]) == len(outs[2]) and np.array_equal(outs[0].x, outs[2].x))


def test_timestamps_file_and_output_size(folder: Path, tmp_path: Path) -> None:
    ts = tmp_path / "times.txt"
    ts.write_text("# seconds\n" + "".join(f"{1000 + 0.004 * k:.3f}\n" for k in range(10)))
    out = tmp_path / "out.h5"
    code, output = run("emulate", folder, "-o", out, "--timestamps", ts, "--output-width", 32, "--output-height",
                       24, "-q")
    assert code == 0, output
    with Recording(out) as rec:
        assert rec.sensor_size == (32, 24)
        assert rec.frame_times()[0] == 1_000_000_000 and rec.frame_times()[1] == 1_000_004_000


def test_dvs_size_flag(folder: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.h5"
    assert run("emulate", folder, "-o", out, "--frame-rate", 30, "--dvs128", "-q")[0] == 0
    with Recording(out) as rec:
        assert rec.sensor_size == (128, 128)


def test_v2e_hdf5_output_with_frames(folder: Path, tmp_path: Path) -> None:
    out = tmp_path / "v2e.h5"
    code, output = run("emulate", folder, "-o", out, "--frame-rate", 200, "--format", "v2e", "-q")
    assert code == 0, output
    with h5py.File(out, "r") as h5:
        ev = h5["events"][:]
        assert h5["events"].dtype == np.uint32 and ev.shape[1] == 4
        assert set(np.unique(ev[:, 3]).tolist()) == {0, 1}
        assert np.all(np.diff(ev[:, 0].astype(np.int64)) >= 0)
        assert ev[:, 0].max() <= 45_000
        idx = h5["frame_idx"][:]
        ts = h5["frame_ts"][:]
        assert h5["frame"].shape == (10, H, W)
        assert idx.tolist() == [int((ev[:, 0] <= t).sum()) for t in ts]
        assert idx[-1] == len(ev)


def test_v2e_text_output(folder: Path, tmp_path: Path) -> None:
    out = tmp_path / "events.txt"
    assert run("emulate", folder, "-o", out, "--frame-rate", 200, "--format", "v2e-text", "-q")[0] == 0
    t, x, _y, p = read_v2e_text(out)
    assert len(t) > 0 and x.max() < W and set(p.tolist()) <= {0, 1}
    assert out.read_text().startswith("#!events.txt\n")


def test_video_input(tmp_path: Path) -> None:
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (W, H))
    for k in range(8):
        writer.write(scene(k))
    writer.release()
    out = tmp_path / "out.h5"
    code, output = run("emulate", video, "-o", out, "-q")
    assert code == 0, output
    with Recording(out) as rec:
        assert rec.n_frames == 8
        assert rec.frame_times()[1] == 40_000  # the container's 25 fps
        assert rec.n_events > 0


def test_preset_with_an_explicit_flag(folder: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.h5"
    assert run("emulate", folder, "-o", out, "--frame-rate", 100, "--dvs-params", "noisy", "--pos-thres", 0.3,
               "--esim", "-q")[0] == 0
    with Recording(out) as rec:
        params = json.loads(rec.attrs["emulator"])["params"]
    assert params["pos_thres"] == 0.3  # given explicitly: wins over the preset
    assert params["sigma_thres"] == 0.05 and params["shot_noise_rate_hz"] == 5.0  # from the preset
    assert params["timing"] == "esim"
    assert DvsParams(**params).cutoff_hz == 30.0


def test_interpolation_flow_and_linear(folder: Path, tmp_path: Path) -> None:
    for mode in ("linear", "flow"):
        out = tmp_path / f"{mode}.h5"
        code, output = run("emulate", folder, "-o", out, "--frame-rate", 30, "--interpolation", mode,
                           "--upsampling", 4, "-q")
        assert code == 0, output
        assert "frames 10 (emulated 37)" in output


def test_corrupt_image_is_skipped_and_counted(folder: Path, tmp_path: Path) -> None:
    (folder / "frame_0003.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    out = tmp_path / "out.h5"
    code, output = run("emulate", folder, "-o", out, "--frame-rate", 100, "-q")
    assert code == 0, output
    assert "skipped or repaired: frames_unreadable 1" in output
    with Recording(out) as rec:
        assert rec.counts["frames_unreadable"] == 1
        assert rec.n_frames == 9


@pytest.mark.parametrize(("extra", "message"), [
    ([], "Error: {folder}: an image folder needs frame times: give --timestamps FILE or --frame-rate F"),
    (["--frame-rate", "30", "--dvs128", "--dvs346"],
     "Error: give at most one sensor size flag, got --dvs128, --dvs346"),
    (["--frame-rate", "30", "--output-width", "10"],
     "Error: give both --output-width and --output-height (or neither, for the input size)"),
    (["--frame-rate", "30", "--upsampling", "3"],
     "Error: --upsampling and --timestamp-resolution need --interpolation linear or flow"),
    (["--frame-rate", "30", "--pos-thres", "0"], "Error: pos_thres must be a positive number of ln units, got 0.0"),
    (["--frame-rate", "30", "--photoreceptor-noise", "--shot-noise-rate-hz", "0"],
     "Error: photoreceptor noise needs shot_noise_rate_hz > 0 (its target rate) and cutoff_hz > 0 (its filter)"),
    (["--frame-rate", "-5"], "Error: frame rate must be positive, got -5.0 (--frame-rate)"),
])
def test_bad_options(folder: Path, tmp_path: Path, extra: list[str], message: str) -> None:
    code, output = run("emulate", folder, "-o", tmp_path / "o.h5", *extra)
    assert code == 1
    assert output.strip().splitlines()[-1] == message.format(folder=folder)
    assert not (tmp_path / "o.h5").exists()


def test_bad_timestamps(folder: Path, tmp_path: Path) -> None:
    ts = tmp_path / "t.txt"
    ts.write_text("0.0\n0.1\n")
    code, output = run("emulate", folder, "-o", tmp_path / "o.h5", "--timestamps", ts)
    assert code == 1
    assert output.strip() == (f"Error: {ts}: 2 timestamps for 10 images in {folder}; they must match one to one "
                              "(file-name order)")
    ts.write_text("0.0\n0.1\n0.1\n")
    code, output = run("emulate", folder, "-o", tmp_path / "o.h5", "--timestamps", ts)
    assert output.strip() == f"Error: {ts}: line 3: time 0.1 s is not after the previous line's"
    ts.write_text("0.0\nabc\n")
    code, output = run("emulate", folder, "-o", tmp_path / "o.h5", "--timestamps", ts)
    assert output.strip() == f"Error: {ts}: line 2: expected a time in s, got 'abc'"


def test_bad_inputs(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    code, output = run("emulate", empty, "-o", tmp_path / "o.h5", "--frame-rate", 30)
    assert code == 1
    assert output.strip().startswith(f"Error: {empty}: no images (.png, .jpg")
    not_video = tmp_path / "notes.mp4"
    not_video.write_text("hello")
    code, output = run("emulate", not_video, "-o", tmp_path / "o.h5")
    assert code == 1
    assert output.strip() == f"Error: {not_video}: cannot open the video (not a video file, or no codec for it)"
    code, output = run("emulate", tmp_path / "nope", "-o", tmp_path / "o.h5")
    assert output.strip() == f"Error: {tmp_path / 'nope'}: no such file or folder"


def test_folder_of_unreadable_images(tmp_path: Path) -> None:
    d = tmp_path / "broken"
    d.mkdir()
    (d / "a.png").write_bytes(b"not a png")
    code, output = run("emulate", d, "-o", tmp_path / "o.h5", "--frame-rate", 30, "-q")
    assert code == 1
    assert output.strip() == f"Error: {d}: no readable frames"
    assert not (tmp_path / "o.h5").exists()


def test_existing_output_needs_overwrite(folder: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.h5"
    out.write_text("keep me")
    code, output = run("emulate", folder, "-o", out, "--frame-rate", 30, "-q")
    assert code == 1
    assert output.strip() == f"Error: {out}: output exists (use --overwrite to replace it)"
    assert out.read_text() == "keep me"
    assert run("emulate", folder, "-o", out, "--frame-rate", 30, "--overwrite", "-q")[0] == 0


def test_v2e_output_round_trips_through_the_event_file_reader(folder: Path, tmp_path: Path) -> None:
    from evprep.sources.h5events import H5EventsSource

    rec_path, v2e_path = tmp_path / "rec.h5", tmp_path / "v2e.h5"
    for out, fmt in ((rec_path, "recording"), (v2e_path, "v2e")):
        assert run("emulate", folder, "-o", out, "--frame-rate", 100, "--format", fmt, "--seed", 2, "-q")[0] == 0
    with Recording(rec_path) as rec:
        ours = EventChunk.concatenate(rec.iter_events())
    source = H5EventsSource(v2e_path)
    try:
        back = EventChunk.concatenate(source.events())
        assert source.sensor_size == (W, H)  # from the frames v2e's layout stores
    finally:
        source.close()
    assert len(back) == len(ours) > 0
    assert np.array_equal(back.x, ours.x) and np.array_equal(back.y, ours.y) and np.array_equal(back.p, ours.p)
    assert np.abs(back.t - ours.t).max() <= 1  # v2e's float32 µs column
