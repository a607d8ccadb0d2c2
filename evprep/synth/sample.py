"""The built-in sample: several traversals of one synthetic town, written in the raw layouts evprep reads.

A preset fixes the town (its loop length), the traversals (name, condition, time of day) and how they are
rendered. Every traversal is rendered once; its events, intensity frames and GPS are then written through
the fixture writers of each requested format, into one folder per format:

* ``mvsec/<name>_data.bag`` + ``<name>_gt.bag`` — DAVIS events and frames; ``/gps/fix`` and the local pose;
* ``ddd17/<name>.hdf5`` — libcaer packets on a device clock, GPS on the host clock;
* ``robotcar/<name>/`` — Bayer PNGs at the Bumblebee's 16 Hz, ``gps/ins.csv`` and ``gps/gps.csv`` (no
  events: ``evprep convert robotcar`` emulates them, as for the real dataset);
* ``brisbane/<name>.parquet`` + ``<name>.nmea`` — events and the consumer camera's NMEA track.

GPS rates follow each dataset's receiver (see :data:`GPS_RATES`). The noise of each receiver is the
traversal's own (correlated wander), so two traversals of one place disagree by metres, as real ones do.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from evprep.errors import ConfigError
from evprep.events import EventChunk
from evprep.synth.traverse import ORIGIN_CRS, Traversal, TraversalSpec
from evprep.synth.world import CameraModel, Town

FORMATS = ("mvsec", "ddd17", "robotcar", "brisbane")

#: Fix rate (Hz) and stationary noise (m) of each dataset's position source. MVSEC: u-blox NEO-M8N at
#: its default 1 Hz navigation rate (an assumption: the dataset does not state it); DDD17: the car's
#: OpenXC latitude/longitude at ~1 Hz (formats.md §2); RobotCar: the NovAtel SPAN INS at 50 Hz (ins.csv;
#: the raw gps.csv is written at 5 Hz from it); Brisbane: the consumer camera's NMEA at 1 Hz.
GPS_RATES: dict[str, tuple[float, float]] = {
    "mvsec": (1.0, 1.5), "ddd17": (1.0, 2.5), "robotcar": (50.0, 0.4), "brisbane": (1.0, 2.5),
}
ROBOTCAR_HZ = 16.0  # Bumblebee XB3 frame rate
ROBOTCAR_SIZE = (1280, 960)  # the Bumblebee's resolution, which the converter checks; it resizes to 346×260
#: The DDD17 recorder stores each channel in blocks of 128 rows and loses the last partial block, so a
#: 1 Hz GPS channel needs more than two minutes of recording to keep anything. The recorder stays on this
#: long after the drive, the car parked at its last position (no DVS rows: the drive is what was recorded).
DDD17_PARKED_S = 135


@dataclass(frozen=True)
class PlannedTraversal:
    name: str
    condition: str
    seed: int  # the traversal's own seed (speed profile, GPS and sensor noise)
    hour: float  # local clock hour of the start (24 h), so timestamps are plausible for the condition


@dataclass(frozen=True)
class Preset:
    name: str
    loop_m: float  # approximate length of the town's loop
    traversals: tuple[PlannedTraversal, ...]
    distance_m: float | None = None  # None: one loop
    start_speed_mps: float = 0.0
    cruise_mps: float = 10.0
    render_hz: float = 200.0
    aps_hz: float = 20.0
    description: str = ""


def _t(name: str, condition: str, seed: int, hour: float) -> PlannedTraversal:
    return PlannedTraversal(name, condition, seed, hour)


PRESETS: dict[str, Preset] = {
    "tiny": Preset("tiny", 300.0, (_t("day1", "day", 1, 11.0),), distance_m=20.0, start_speed_mps=10.0,
                   description="2 s of one day traversal (tests)"),
    "small": Preset("small", 300.0, (_t("day1", "day", 1, 11.0), _t("night1", "night", 2, 22.5)),
                    distance_m=170.0, cruise_mps=12.0, render_hz=50.0,
                    description="170 m of a 300 m loop by day and by night (the CI end-to-end test)"),
    # 1.5 km: on a 900 m loop the 235 training places get memorised (train R@1 ~90 %) and the trained network
    # beat the untrained one by 11.5 test R@1 points (56.1 vs 44.6); with 448 training places, by 20.3.
    "quickstart": Preset("quickstart", 1500.0, (_t("day1", "day", 1, 11.0), _t("night1", "night", 2, 22.5),
                                                _t("rain1", "rain", 3, 16.0)),
                         cruise_mps=12.0, render_hz=60.0,
                         description="a 1.5 km loop by day, by night and in the rain"),
    "full": Preset("full", 3000.0, (_t("day1", "day", 1, 10.0), _t("day2", "day", 2, 14.5),
                                    _t("dusk1", "dusk", 3, 19.0), _t("night1", "night", 4, 23.0),
                                    _t("fog1", "fog", 5, 7.5), _t("rain1", "rain", 6, 16.0)),
                   description="a 3 km loop in every condition"),
}

#: 2017-09-22 00:00 EDT (UTC−4) in µs: the day MVSEC's outdoor sequences were recorded, more or less.
DAY_START_US = 1_506_052_800_000_000


@dataclass(frozen=True)
class Written:
    traversal: str
    fmt: str
    paths: tuple[Path, ...]
    events: int
    duration_s: float


def plan(preset: str, seed: int) -> tuple[Preset, list[TraversalSpec]]:
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    p = PRESETS[preset]
    specs = [TraversalSpec(t.name, condition=t.condition, seed=seed * 1000 + t.seed,
                           start_time_us=DAY_START_US + int(t.hour * 3600e6), distance_m=p.distance_m,
                           start_speed_mps=p.start_speed_mps, cruise_mps=p.cruise_mps, render_hz=p.render_hz,
                           aps_hz=p.aps_hz)
             for t in p.traversals]
    return p, specs


def parse_formats(text: str) -> tuple[str, ...]:
    """``mvsec,ddd17`` → ("mvsec", "ddd17"); unknown or missing names are refused."""
    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    if not names or any(n not in FORMATS for n in names):
        raise ConfigError(f"expected a comma-separated list of {', '.join(FORMATS)}, got {text!r}", where="formats")
    return names


def write_sample(out_dir: Path, preset: str = "quickstart", seed: int = 7, formats: Sequence[str] = ("mvsec",),
                 jobs: int = 1, log: Callable[[str], None] = lambda line: None) -> list[Written]:
    """Render every traversal of ``preset`` and write it in each of ``formats`` under ``out_dir/<format>/``.

    Traversals run in ``jobs`` processes (each renders and emulates on one core). A traversal whose
    outputs all exist is skipped, so an interrupted run continues where it stopped.
    """
    p, specs = plan(preset, seed)
    for fmt in formats:
        if fmt not in FORMATS:
            raise ConfigError(f"unknown format {fmt!r}; choose from {', '.join(FORMATS)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = max(1, min(jobs, len(specs)))
    args = [(out_dir, p.loop_m, seed, spec, tuple(formats)) for spec in specs]
    results: list[Written] = []
    if jobs == 1:
        for a in args:
            results += _write_traversal(*a)
            for w in results[-len(formats):]:
                log(_line(w))
    else:
        with ProcessPoolExecutor(jobs) as pool:
            for written in pool.map(_write_traversal, *zip(*args, strict=True)):
                results += written
                for w in written:
                    log(_line(w))
    return results


def _line(w: Written) -> str:
    names = " and ".join([str(w.paths[0])] + [q.name for q in w.paths[1:]])
    what = f"{w.events:,} events, " if w.events else ""
    return f"wrote {names} ({w.traversal}: {what}{w.duration_s:.1f} s)"


def outputs(out_dir: Path, name: str, fmt: str) -> tuple[Path, ...]:
    """The files (or folder) a traversal becomes in one format."""
    d = out_dir / fmt
    return {
        "mvsec": (d / f"{name}_data.bag", d / f"{name}_gt.bag"),
        "ddd17": (d / f"{name}.hdf5",),
        "robotcar": (d / name,),
        "brisbane": (d / f"{name}.parquet", d / f"{name}.nmea"),
    }[fmt]


def _write_traversal(out_dir: Path, loop_m: float, seed: int, spec: TraversalSpec,
                     formats: tuple[str, ...]) -> list[Written]:
    todo = [f for f in formats if not all(q.exists() for q in outputs(out_dir, spec.name, f))]
    town = Town(seed=seed, approx_length_m=loop_m)
    trav = Traversal(town, spec)
    done = [Written(spec.name, f, outputs(out_dir, spec.name, f), 0, trav.duration_s)
            for f in formats if f not in todo]
    if not todo:
        return done
    for f in todo:
        (out_dir / f).mkdir(parents=True, exist_ok=True)
    # Events are needed by every format but RobotCar. One rendering pass makes the events and the DAVIS
    # frames; the events go to a spill file first (the bag writers want every frame before the first
    # event), then stream from it into each writer, so memory stays bounded by the frames.
    event_formats = [f for f in todo if f != "robotcar"]
    written: list[Written] = []
    if event_formats:
        frames: list[tuple[int, np.ndarray]] = []
        spill = out_dir / f".{spec.name}.events.partial"
        try:
            _spill_events(spill, trav.events(frames_out=frames))
            for f in event_formats:
                written.append(_WRITERS[f](out_dir, trav, _Counter(_read_spill(spill)), frames))
        finally:
            spill.unlink(missing_ok=True)
    if "robotcar" in todo:
        written.append(_write_robotcar(out_dir, trav))
    order = {f: k for k, f in enumerate(formats)}
    return sorted(done + written, key=lambda w: order[w.fmt])


_SPILL_DTYPE = np.dtype([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])


def _spill_events(path: Path, chunks: Iterator[EventChunk]) -> None:
    with open(path, "wb") as fh:
        for c in chunks:
            rec = np.empty(len(c), _SPILL_DTYPE)
            rec["t"], rec["x"], rec["y"], rec["p"] = c.t, c.x, c.y, c.p
            rec.tofile(fh)


def _read_spill(path: Path, chunk: int = 2_000_000) -> Iterator[EventChunk]:
    n = path.stat().st_size // _SPILL_DTYPE.itemsize
    for lo in range(0, n, chunk):
        rec = np.fromfile(path, _SPILL_DTYPE, count=min(chunk, n - lo), offset=lo * _SPILL_DTYPE.itemsize)
        yield EventChunk(rec["x"].copy(), rec["y"].copy(), rec["t"].copy(), rec["p"].copy())


class _Counter:
    """An event-chunk iterator that counts what passed through it."""

    def __init__(self, chunks: Iterator[EventChunk]) -> None:
        self._chunks = chunks
        self.n = 0

    def __iter__(self) -> Iterator[EventChunk]:
        for c in self._chunks:
            self.n += len(c)
            yield c


def _gps(trav: Traversal, fmt: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    hz, noise = GPS_RATES[fmt]
    sub = Traversal.__new__(Traversal)  # same motion, this receiver's rate and noise
    sub.town, sub.motion, sub.condition = trav.town, trav.motion, trav.condition
    sub.spec = replace(trav.spec, gps_hz=hz, gps_noise_m=noise, seed=trav.spec.seed + 10 * (1 + FORMATS.index(fmt)))
    return sub.gps()


def _parked_tail(t: np.ndarray, lat: np.ndarray, lon: np.ndarray, seconds: float,
                 hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixes continued for ``seconds`` at the last position (a parked car, the recorder still running)."""
    n = int(seconds * hz)
    extra = t[-1] + np.round(np.arange(1, n + 1) * 1e6 / hz).astype(np.int64)
    return (np.concatenate([t, extra]), np.concatenate([lat, np.full(n, lat[-1])]),
            np.concatenate([lon, np.full(n, lon[-1])]))


def _atomic(path: Path) -> Path:
    return path.with_name(path.name + ".partial")


def _write_mvsec(out_dir: Path, trav: Traversal, events: _Counter, frames: list) -> Written:
    from evprep.synth.mvsec_writer import GpsFixes, LocalPoses, write_mvsec_data_bag, write_mvsec_gt_bag

    data, gt = outputs(out_dir, trav.spec.name, "mvsec")
    write_mvsec_data_bag(_atomic(data), events, frames)
    t, lat, lon = _gps(trav, "mvsec")
    gps = GpsFixes(t, lat, lon, np.full(len(t), 12.0), np.zeros(len(t), np.int8))
    # Cartographer's local pose at 10 Hz (noise-free: it is the dataset's smoothed trajectory).
    tp = np.arange(int(trav.motion.t_us[0]), int(trav.motion.t_us[-1]) + 1, 100_000, dtype=np.int64)
    xy = trav.local_positions(tp)
    poses = LocalPoses(tp, xy[:, 0], xy[:, 1], np.zeros(len(tp)))
    write_mvsec_gt_bag(_atomic(gt), gps=gps, poses=poses)
    os.replace(_atomic(gt), gt)
    os.replace(_atomic(data), data)
    return Written(trav.spec.name, "mvsec", (data, gt), events.n, trav.duration_s)


def _write_ddd17(out_dir: Path, trav: Traversal, events: _Counter, frames: list) -> Written:
    from evprep.synth.ddd17_writer import write_ddd17

    (path,) = outputs(out_dir, trav.spec.name, "ddd17")
    ev = EventChunk.concatenate(list(events))
    t, lat, lon = _gps(trav, "ddd17")
    t, lat, lon = _parked_tail(t, lat, lon, DDD17_PARKED_S, GPS_RATES["ddd17"][0])
    rng = np.random.default_rng(trav.spec.seed + 11)
    # USB latency of each packet's host stamp; enough values for every packet the writer can cut.
    delays = rng.integers(200, 2000, int(trav.duration_s * 100) + len(ev) // 8192 + 100)
    write_ddd17(_atomic(path), ev, gps_t=t, gps_lat=lat, gps_lon=lon, frames=frames, host_delay_us=delays,
                seed=trav.spec.seed)
    os.replace(_atomic(path), path)
    return Written(trav.spec.name, "ddd17", (path,), len(ev), trav.duration_s)


def _write_brisbane(out_dir: Path, trav: Traversal, events: _Counter, frames: list) -> Written:
    from evprep.synth.brisbane_writer import write_brisbane_parquet, write_nmea

    parquet, nmea = outputs(out_dir, trav.spec.name, "brisbane")
    write_brisbane_parquet(_atomic(parquet), events)
    t, lat, lon = _gps(trav, "brisbane")
    write_nmea(_atomic(nmea), t, lat, lon)
    os.replace(_atomic(nmea), nmea)
    os.replace(_atomic(parquet), parquet)
    return Written(trav.spec.name, "brisbane", (parquet, nmea), events.n, trav.duration_s)


def _write_robotcar(out_dir: Path, trav: Traversal) -> Written:
    import shutil

    from evprep.synth.robotcar_writer import Fixes, write_bayer_png, write_gps_csv, write_ins_csv, write_timestamps

    (folder,) = outputs(out_dir, trav.spec.name, "robotcar")
    tmp = _atomic(folder)
    shutil.rmtree(tmp, ignore_errors=True)
    camera = CameraModel(width=ROBOTCAR_SIZE[0], height=ROBOTCAR_SIZE[1], hfov_deg=66.0)  # the XB3's 66°
    times = []
    for t_us, rgb in trav.colour_frames(camera, ROBOTCAR_HZ):
        write_bayer_png(tmp / "stereo" / "centre" / f"{t_us}.png", rgb)
        times.append(t_us)
    write_timestamps(tmp / "stereo.timestamps", times)
    t, lat, lon = _gps(trav, "robotcar")
    alt = np.full(len(t), 12.0)
    write_ins_csv(tmp / "gps" / "ins.csv", Fixes(t, lat, lon, alt), crs=ORIGIN_CRS, zone="18S")
    every = 10  # raw GPS at 5 Hz
    write_gps_csv(tmp / "gps" / "gps.csv", Fixes(t[::every], lat[::every], lon[::every], alt[::every]),
                  crs=ORIGIN_CRS, zone="18S")
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(tmp, folder)
    return Written(trav.spec.name, "robotcar", (folder,), 0, trav.duration_s)


_WRITERS = {"mvsec": _write_mvsec, "ddd17": _write_ddd17, "brisbane": _write_brisbane}

__all__ = ["FORMATS", "GPS_RATES", "PRESETS", "Preset", "Written", "outputs", "parse_formats", "plan", "write_sample"]
