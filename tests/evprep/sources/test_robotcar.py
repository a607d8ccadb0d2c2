"""Oxford RobotCar: fixtures in the real layout, the demosaic pattern, poses, end-to-end convert, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from evprep.emulator import params_from_preset, prepare_frame
from evprep.errors import FormatError, SourceError
from evprep.recording import Recording
from evprep.sources.base import Source
from evprep.sources.robotcar import CAMERAS, RobotcarSource, read_positions
from evprep.synth.robotcar_writer import (
    GPS_HEADER,
    INS_HEADER,
    TRAVERSAL_T0_US,
    bayer_mosaic,
    street_scene,
    write_bayer_png,
    write_traversal,
)
from tests.cli import evprep as run

NAME = "2014-11-18-13-20-12"


@pytest.fixture(scope="module")
def traversal(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """8 images listed; #3 missing (chunk not downloaded), #5 a truncated PNG."""
    return write_traversal(tmp_path_factory.mktemp("robotcar"), NAME, n_images=8, missing=[3], corrupt=[5])


def test_fixture_layout_and_headers(traversal: Path) -> None:
    lines = (traversal / "stereo.timestamps").read_text().splitlines()
    assert len(lines) == 8 and lines[0] == f"{TRAVERSAL_T0_US} 1"
    assert (traversal / "gps" / "ins.csv").read_text().splitlines()[0] == INS_HEADER
    assert (traversal / "gps" / "gps.csv").read_text().splitlines()[0] == GPS_HEADER
    assert len(INS_HEADER.split(",")) == 15 and len(GPS_HEADER.split(",")) == 12
    png = cv2.imread(str(traversal / "stereo" / "centre" / f"{TRAVERSAL_T0_US}.png"), cv2.IMREAD_UNCHANGED)
    assert png.shape == (960, 1280) and png.dtype == np.uint8


@pytest.mark.parametrize(("camera", "pattern"), [("stereo/centre", "gbrg"), ("mono_left", "rggb")])
def test_demosaic_recovers_the_colours(camera: str, pattern: str) -> None:
    rgb = np.zeros((16, 16, 3), np.uint8)
    rgb[...] = (200, 120, 30)  # distinct R, G, B
    mosaic = bayer_mosaic(rgb, pattern)
    assert mosaic[0, 0] == (120 if pattern == "gbrg" else 200)
    bgr = cv2.cvtColor(mosaic, CAMERAS[camera].bayer_to_bgr)
    assert bgr[4:-4, 4:-4].reshape(-1, 3).tolist() == [[30, 120, 200]] * 64
    # The naive reading of OpenCV's names (GBRG → COLOR_BayerGB2BGR) swaps red and blue: the trap it avoids.
    naive = cv2.COLOR_BayerGB2BGR if pattern == "gbrg" else cv2.COLOR_BayerRG2BGR
    assert cv2.cvtColor(mosaic, naive)[8, 8].tolist() != [30, 120, 200]


def test_convert_end_to_end(traversal: Path, tmp_path: Path) -> None:
    out = tmp_path / "rc.h5"
    code, output = run("convert", "robotcar", traversal, "-o", out, "--dvs-params", "clean", "-q")
    assert code == 0, output
    assert "skipped or repaired: images_missing 1, images_unreadable 1" in output
    with Recording(out) as rec:
        assert rec.source_format == "robotcar"
        assert rec.sensor_size == (346, 260)
        assert rec.crs == "EPSG:32630"
        assert rec.n_frames == 6
        times = [TRAVERSAL_T0_US + round(k * 1e6 / 16) for k in range(8)]
        assert rec.frame_times().tolist() == [t for k, t in enumerate(times) if k not in (3, 5)]
        t0, t1 = rec.time_range()
        assert times[0] < t0 and t1 <= times[-1]
        assert rec.n_events > 10_000
        assert rec.counts["images_missing"] == 1 and rec.counts["images_unreadable"] == 1
        source = json.loads(rec.attrs["source"])
        assert source["utm_cross_check_median_m"] < 0.01
        assert source["emulator_statistics"]["source_frames"] == 6
        assert json.loads(rec.attrs["emulator"])["params"]["sigma_thres"] == 0.02
        poses = rec.poses()
        assert poses.northing.mean() == pytest.approx(5_734_892, abs=50)
        assert poses.easting.mean() == pytest.approx(620_265, abs=50)
        # The stored frames are the conditioned images: demosaic → area resize → grey.
        raw = cv2.imread(str(traversal / "stereo" / "centre" / f"{times[0]}.png"), cv2.IMREAD_UNCHANGED)
        expected = prepare_frame(cv2.cvtColor(raw, cv2.COLOR_BayerGR2BGR), 346, 260)
        assert np.array_equal(rec.frame(0), expected)


def test_source_events_are_deterministic_and_frames_without_event_pass(traversal: Path) -> None:
    def events() -> np.ndarray:
        with RobotcarSource(traversal, params=params_from_preset("noisy"), seed=5, width=64, height=48) as src:
            chunks = list(src.events(chunk=5000))
            assert all(len(c) <= 5000 for c in chunks)
            return np.concatenate([c.t * 100_000 + c.y.astype(np.int64) * 100 + c.x for c in chunks])

    assert np.array_equal(events(), events())
    with RobotcarSource(traversal, width=64, height=48) as src:
        assert isinstance(src, Source)
        frames = list(src.frames())  # no event pass: decoded directly
        assert len(frames) == 6 and frames[0].image.shape == (48, 64)
        assert src.counts()["images_missing"] == 1


def test_gps_csv_instead_of_ins(traversal: Path, tmp_path: Path) -> None:
    out = tmp_path / "gps.h5"
    code, output = run("convert", "robotcar", traversal, "-o", out, "--gps", traversal / "gps" / "gps.csv",
                       "--no-frames", "--width", 80, "--height", 60, "-q")
    assert code == 0, output
    with Recording(out) as rec:
        assert rec.n_frames == 0 and rec.sensor_size == (80, 60)
        assert len(rec.poses()) == len((traversal / "gps" / "gps.csv").read_text().splitlines()) - 1


def test_ins_status_not_good_is_skipped_and_counted(tmp_path: Path) -> None:
    status = ["INS_ALIGNING"] * 5 + ["INS_SOLUTION_GOOD"] * 20 + ["INS_BAD_GPS_AGREEMENT"] * 3
    trav = write_traversal(tmp_path, NAME, n_images=2, ins_status=status)
    track, counts, _ = read_positions(trav / "gps" / "ins.csv")
    assert counts["ins_status_not_good"] == 8
    rows = len((trav / "gps" / "ins.csv").read_text().splitlines()) - 1
    assert len(track) == rows - 8


def test_lut_undistortion(tmp_path: Path) -> None:
    trav = write_traversal(tmp_path, NAME, n_images=2)
    yy, xx = np.mgrid[0:960, 0:1280].astype(np.float64)
    identity = tmp_path / "identity_lut.bin"
    np.concatenate([xx.ravel(), yy.ravel()]).astype("<f8").tofile(identity)
    shifted = tmp_path / "shifted_lut.bin"
    np.concatenate([(xx + 40).ravel(), yy.ravel()]).astype("<f8").tofile(shifted)
    plain = next(iter(RobotcarSource(trav).frames())).image
    same = next(iter(RobotcarSource(trav, lut=identity).frames())).image
    moved = next(iter(RobotcarSource(trav, lut=shifted).frames())).image
    assert np.abs(plain.astype(int) - same.astype(int)).max() <= 1
    assert np.abs(plain.astype(int) - moved.astype(int)).mean() > 5
    bad = tmp_path / "bad_lut.bin"
    bad.write_bytes(b"\0" * 800)
    with pytest.raises(FormatError, match=r"expected 19,660,800 bytes \(2·960·1280 float64\) for 1280x960 images, "
                                          r"got 800"):
        RobotcarSource(trav, lut=bad)


def test_mono_camera(tmp_path: Path) -> None:
    trav = write_traversal(tmp_path, NAME, n_images=3, camera="mono_left", image_size=(1024, 1024))
    out = tmp_path / "mono.h5"
    code, output = run("convert", "robotcar", trav, "-o", out, "--camera", "mono_left", "-q")
    assert code == 0, output
    with Recording(out) as rec:
        assert rec.n_frames == 3


# -- bad input -------------------------------------------------------------------------------------
def test_missing_timestamps_and_images(tmp_path: Path) -> None:
    trav = write_traversal(tmp_path, NAME, n_images=2)
    (trav / "stereo.timestamps").unlink()
    code, output = run("convert", "robotcar", trav, "-o", tmp_path / "o.h5", "-q")
    assert code == 1
    assert output.strip() == (f"Error: {trav}: no stereo.timestamps next to stereo/centre (looked in "
                              f"{trav / 'stereo'} and {trav})")
    trav2 = write_traversal(tmp_path / "b", NAME, n_images=3, missing=[0, 1, 2])
    code, output = run("convert", "robotcar", trav2, "-o", tmp_path / "o.h5", "-q")
    assert code == 1
    assert output.strip() == (f"Error: {trav2 / 'stereo' / 'centre'}: none of the 3 listed images could be read "
                              "(missing 3, unreadable 0)")
    assert not (tmp_path / "o.h5").exists()
    code, output = run("convert", "robotcar", tmp_path / "nowhere", "-o", tmp_path / "o.h5")
    assert output.strip() == f"Error: {tmp_path / 'nowhere'}: no such traversal folder"


def test_malformed_timestamps_line(tmp_path: Path) -> None:
    trav = write_traversal(tmp_path, NAME, n_images=2)
    with (trav / "stereo.timestamps").open("a") as fh:
        fh.write("garbage 1\n")
    with pytest.raises(FormatError, match=r"stereo.timestamps: line 3: expected '<unix µs> <chunk>', got 'garbage 1'"):
        RobotcarSource(trav)


@pytest.mark.parametrize(("image", "message"), [
    (np.zeros((480, 640), np.uint8), "expected 1280x960 for stereo/centre, got 640x480"),
    (np.zeros((960, 1280), np.uint16), "expected 8-bit samples, got 16-bit"),
    (np.zeros((960, 1280, 3), np.uint8), "expected a single-channel raw Bayer image, got 3 channels"),
])
def test_wrong_image_size_or_depth(tmp_path: Path, image: np.ndarray, message: str) -> None:
    trav = write_traversal(tmp_path, NAME, n_images=3)
    path = trav / "stereo" / "centre" / f"{TRAVERSAL_T0_US + 62_500}.png"
    cv2.imwrite(str(path), image)
    code, output = run("convert", "robotcar", trav, "-o", tmp_path / "o.h5", "-q")
    assert code == 1
    assert output.strip() == f"Error: {path}: {message}"
    assert not (tmp_path / "o.h5").exists()
    assert not list(tmp_path.glob("o.h5.partial*"))


def test_csv_without_needed_columns(tmp_path: Path) -> None:
    trav = write_traversal(tmp_path, NAME, n_images=2)
    ins = trav / "gps" / "ins.csv"
    lines = ins.read_text().splitlines()
    header = lines[0].replace("latitude", "lat").replace("easting", "east")
    ins.write_text("\n".join([header, *lines[1:]]) + "\n")
    code, output = run("convert", "robotcar", trav, "-o", tmp_path / "o.h5", "-q")
    assert code == 1
    assert output.strip().startswith(f"Error: {ins}: header: missing columns latitude, easting (has: timestamp,")


def test_inconsistent_northing_easting(tmp_path: Path) -> None:
    trav = write_traversal(tmp_path, NAME, n_images=2)
    ins = trav / "gps" / "ins.csv"
    lines = ins.read_text().splitlines()
    rows = []
    for line in lines[1:]:
        cols = line.split(",")
        cols[5] = f"{float(cols[5]) + 250.0:.4f}"  # northing 250 m off
        rows.append(",".join(cols))
    ins.write_text("\n".join([lines[0], *rows]) + "\n")
    with pytest.raises(SourceError, match=r"latitude/longitude and northing/easting disagree by 250.0 m"):
        read_positions(ins)


def test_too_few_usable_fixes(tmp_path: Path) -> None:
    trav = write_traversal(tmp_path, NAME, n_images=2, ins_status=["INS_ALIGNING"] * 200)
    with pytest.raises(SourceError, match=r"only 0 of \d+ rows are usable fixes \(INS_SOLUTION_GOOD and numeric\)"):
        read_positions(trav / "gps" / "ins.csv")


def test_street_scene_and_png_writer(tmp_path: Path) -> None:
    rgb = street_scene(64, 48, 0.0)
    path = tmp_path / "x.png"
    write_bayer_png(path, rgb)
    back = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(back, bayer_mosaic(rgb, "gbrg"))
    with pytest.raises(ValueError, match="not a Bayer pattern"):
        bayer_mosaic(rgb, "rgbb")


def test_traversal_without_the_image_folder(tmp_path: Path) -> None:
    trav = write_traversal(tmp_path, NAME, n_images=2)
    for png in (trav / "stereo" / "centre").iterdir():
        png.unlink()
    (trav / "stereo" / "centre").rmdir()
    with pytest.raises(SourceError, match=r"no image folder stereo/centre"):
        RobotcarSource(trav)
    with pytest.raises(SourceError, match=r"no mono_left.timestamps next to mono_left"):
        RobotcarSource(trav, camera="mono_left")
