"""Writers of Oxford RobotCar-layout traversals (specs/formats.md §3.5), for tests, benchmarks and samples.

* ``stereo/centre/<µs>.png``: 8-bit single-channel PNG holding a Bayer mosaic of a known colour image
  (stereo GBRG: row 0 = G B G B…, row 1 = R G R G…; mono RGGB);
* ``stereo.timestamps``: ``<µs> <chunk>`` lines;
* ``gps/ins.csv`` (15 columns) and ``gps/gps.csv`` (12 columns) with the dataset's exact headers, northing /
  easting projected with pyproj in zone 30U (Oxford).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from evprep.geo import project_wgs84

INS_HEADER = ("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
              "velocity_north,velocity_east,velocity_down,roll,pitch,yaw")
GPS_HEADER = ("timestamp,num_satellites,latitude,longitude,altitude,latitude_sigma,longitude_sigma,altitude_sigma,"
              "northing,easting,down,utm_zone")
OXFORD_LAT, OXFORD_LON = 51.752, -1.258
OXFORD_CRS = "EPSG:32630"
OXFORD_ZONE = "30U"
STEREO_SIZE = (1280, 960)
TRAVERSAL_T0_US = 1_416_316_812_000_000  # 2014-11-18 13:20:12 UTC


def bayer_mosaic(rgb: np.ndarray, pattern: str = "gbrg") -> np.ndarray:
    """The single-channel mosaic a camera with ``pattern`` (top-left 2×2, row-major) records of ``rgb``."""
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got {rgb.shape}")
    pattern = pattern.lower()
    if sorted(pattern) != ["b", "g", "g", "r"]:
        raise ValueError(f"not a Bayer pattern: {pattern!r}")
    channel = {"r": 0, "g": 1, "b": 2}
    out = np.empty(rgb.shape[:2], rgb.dtype)
    for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, channel[pattern[k]]]
    return out


def write_bayer_png(path: Path, rgb: np.ndarray, pattern: str = "gbrg") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # Low PNG compression: the files are for tests, and encoding dominates writing them.
    if not cv2.imwrite(str(path), bayer_mosaic(rgb, pattern), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"could not write {path}")


def write_timestamps(path: Path, times_us: Sequence[int], chunks: Sequence[int] | None = None) -> None:
    chunks = chunks if chunks is not None else [1] * len(times_us)
    path.write_text("".join(f"{int(t)} {int(c)}\n" for t, c in zip(times_us, chunks, strict=True)))


@dataclass(frozen=True)
class Fixes:
    t: np.ndarray  # µs
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    status: Sequence[str] | None = None  # ins_status per row (default all INS_SOLUTION_GOOD)


def write_ins_csv(path: Path, fixes: Fixes, *, header: str = INS_HEADER, crs: str = OXFORD_CRS,
                  zone: str = OXFORD_ZONE) -> None:
    """``crs``/``zone``: the UTM frame of the northing/easting columns (Oxford's 30U unless told)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    e, n = project_wgs84(fixes.lat, fixes.lon, crs)
    status = fixes.status or ["INS_SOLUTION_GOOD"] * len(fixes.t)
    rows = [header]
    for i in range(len(fixes.t)):
        rows.append(f"{int(fixes.t[i])},{status[i]},{fixes.lat[i]:.9f},{fixes.lon[i]:.9f},{fixes.alt[i]:.3f},"
                    f"{n[i]:.4f},{e[i]:.4f},{-fixes.alt[i]:.3f},{zone},0.0,0.0,0.0,0.0,0.0,0.0")
    path.write_text("\n".join(rows) + "\n")


def write_gps_csv(path: Path, fixes: Fixes, *, crs: str = OXFORD_CRS, zone: str = OXFORD_ZONE) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    e, n = project_wgs84(fixes.lat, fixes.lon, crs)
    rows = [GPS_HEADER]
    for i in range(len(fixes.t)):
        rows.append(f"{int(fixes.t[i])},9,{fixes.lat[i]:.9f},{fixes.lon[i]:.9f},{fixes.alt[i]:.3f},0.5,0.5,1.0,"
                    f"{n[i]:.4f},{e[i]:.4f},{-fixes.alt[i]:.3f},{zone}")
    path.write_text("\n".join(rows) + "\n")


def street_scene(width: int, height: int, offset_px: float, seed: int = 0) -> np.ndarray:
    """A colour (RGB uint8) street facade seen sideways, shifted by ``offset_px``: blocks, windows, sky."""
    rng = np.random.default_rng(seed)
    period = 4 * width
    cols = np.arange(width) + offset_px
    block = (np.floor(cols / 160) % 97).astype(int)
    palette = rng.integers(40, 230, size=(97, 3))
    img = palette[block][None, :, :].repeat(height, 0).astype(np.float32)
    rows = np.arange(height)[:, None]
    windows = ((np.floor(cols / 40) % 2 == 0)[None, :] & (rows % 120 < 60) & (rows > height // 4))
    img[windows] *= 0.35
    img[: height // 5] = (170, 200, 235)  # sky
    texture = 0.85 + 0.3 * np.sin(2 * np.pi * (cols % period) / 23.0)[None, :, None]
    return np.clip(img * texture, 0, 255).astype(np.uint8)


def write_traversal(
    root: Path,
    name: str = "2014-11-18-13-20-12",
    *,
    n_images: int = 12,
    frame_hz: float = 16.0,
    speed_px_per_frame: float = 24.0,
    image_size: tuple[int, int] = STEREO_SIZE,
    camera: str = "stereo/centre",
    missing: Iterable[int] = (),
    corrupt: Iterable[int] = (),
    ins_status: Sequence[str] | None = None,
    gps_hz: float = 50.0,
    seed: int = 0,
) -> Path:
    """A small traversal: ``n_images`` Bayer PNGs of a street moving sideways, timestamps, ins.csv, gps.csv.

    ``missing`` image indices are listed in the timestamps but not written (a chunk not downloaded);
    ``corrupt`` ones are written as truncated PNGs.
    """
    folder = root / name
    width, height = image_size
    times = [TRAVERSAL_T0_US + round(k * 1e6 / frame_hz) for k in range(n_images)]
    pattern = "gbrg" if camera.startswith("stereo") else "rggb"
    missing_set, corrupt_set = set(missing), set(corrupt)
    image_dir = folder / camera
    image_dir.mkdir(parents=True, exist_ok=True)
    for k, t in enumerate(times):
        if k in missing_set:
            continue
        path = image_dir / f"{t}.png"
        write_bayer_png(path, street_scene(width, height, k * speed_px_per_frame, seed), pattern)
        if k in corrupt_set:
            data = path.read_bytes()
            path.write_bytes(data[: len(data) // 3])
    ts_name = "stereo.timestamps" if camera.startswith("stereo") else f"{camera}.timestamps"
    write_timestamps(folder / ts_name, times, [1 + k // 100 for k in range(n_images)])
    # Drive east along a street at about 8 m/s, fixes from before the first image to after the last.
    duration_s = n_images / frame_hz + 1.0
    n_fix = int(duration_s * gps_hz) + 1
    t_fix = TRAVERSAL_T0_US - 500_000 + np.round(np.arange(n_fix) * 1e6 / gps_hz).astype(np.int64)
    s = (t_fix - t_fix[0]) / 1e6 * 8.0
    lat = OXFORD_LAT + 0.0 * s
    lon = OXFORD_LON + s / (111_320.0 * np.cos(np.radians(OXFORD_LAT)))
    alt = np.full(n_fix, 62.0)
    status = list(ins_status) if ins_status is not None else None
    if status is not None and len(status) < n_fix:
        status += ["INS_SOLUTION_GOOD"] * (n_fix - len(status))
    fixes = Fixes(t_fix, lat, lon, alt, status[:n_fix] if status else None)
    write_ins_csv(folder / "gps" / "ins.csv", fixes)
    every = max(1, round(gps_hz / 5.0))  # raw GPS at about 5 Hz
    write_gps_csv(folder / "gps" / "gps.csv", Fixes(t_fix[::every], lat[::every], lon[::every], alt[::every]))
    return folder
