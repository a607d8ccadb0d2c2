"""A tiny, valid shard directory in a few seconds: for the trainer's tests and for trying the tools.

Several traversals of one closed route are written as recording files with :class:`RecordingWriter`
and split with :func:`evprep.split.pipeline.build_split`. The scene is a row of vertical stripes fixed to the
route (positions, heights and polarities drawn from the route seed), seen by a sideways camera: the
same place gives similar events on every traversal, different places give different ones, so a model
can actually learn something from it. GPS (10 Hz, UTM 18N around West Philadelphia, ~0.5 m noise),
the traversal's speed wobble and the sensor noise come from the traversal seed.

:func:`make_learning_dataset` is the world in which training must beat the untrained network: a wide
view with sparse stripes (a place is a pattern that positives within λ share), a day database and a
"night" query traversal whose contrast is inverted (every stripe fires the other polarity, only its lower
half is lit) and whose background noise is higher. A random network matches the two conditions only
partly; a trained one learns what stays the same. ``tests/evvpr/test_learning.py`` holds the numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evprep.geo import track_from_wgs84, unproject_to_wgs84
from evprep.recording import RecordingWriter
from evprep.split.config import SplitConfig

CRS = "EPSG:32618"
ORIGIN_E, ORIGIN_N = 483_497.0, 4_422_470.0
T0_US = 1_600_000_000_000_000


@dataclass(frozen=True)
class TinyRoute:
    width_m: float = 90.0
    height_m: float = 60.0
    sensor_size: tuple[int, int] = (64, 48)
    speed_mps: float = 10.0
    step_us: int = 5_000  # event generation step
    events_per_step: int = 60
    frame_hz: float = 20.0
    gps_hz: float = 10.0
    m_per_px: float = 0.02  # along-route metres per pixel column: the view is sensor width × this
    stripe_gap_m: tuple[float, float] = (0.05, 0.4)  # uniform range of the gap between neighbouring stripes

    @property
    def length_m(self) -> float:
        return 2 * (self.width_m + self.height_m)


def route_xy(route: TinyRoute, s: np.ndarray) -> np.ndarray:
    """Position (local metres) at arc length ``s`` along a rectangle, counter-clockwise from the origin."""
    w, h = route.width_m, route.height_m
    s = np.mod(s, route.length_m)
    x = np.select([s < w, s < w + h, s < 2 * w + h], [s, w, w - (s - w - h)], 0.0)
    y = np.select([s < w, s < w + h, s < 2 * w + h], [0.0, s - w, h], h - (s - 2 * w - h))
    return np.column_stack([x, y])


def stripe_world(route: TinyRoute, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stripes along the route: position (m), top row, bottom row, polarity."""
    rng = np.random.default_rng([seed, 7])
    low, high = route.stripe_gap_m
    gaps = rng.uniform(low, high, int(route.length_m / low))
    pos = np.cumsum(gaps)
    pos = pos[pos < route.length_m]
    height = route.sensor_size[1]
    top = rng.integers(0, height // 2, len(pos))
    bottom = top + rng.integers(height // 4, height // 2 + 1, len(pos))
    return pos, top, np.minimum(bottom, height), rng.integers(0, 2, len(pos)).astype(np.uint8)


@dataclass(frozen=True)
class TinyCondition:
    name: str = "day"
    inverted: bool = False  # the stripes fire the opposite polarity, and only the lower half of each is lit
    noise_fraction: float = 0.1  # share of the events that are background activity (anywhere on the sensor)


DAY = TinyCondition()
NIGHT = TinyCondition("night", inverted=True, noise_fraction=0.3)


def write_traversal(path: Path, route: TinyRoute, *, seed: int, traversal: int, laps: float, frames: bool,
                    condition: TinyCondition = DAY) -> Path:
    rng = np.random.default_rng([seed, traversal])
    width, height = route.sensor_size
    duration_s = laps * route.length_m / route.speed_mps
    n_steps = int(duration_s * 1e6 / route.step_us)
    t_steps = np.arange(n_steps + 1, dtype=np.int64) * route.step_us
    wobble = 1 + 0.1 * np.sin(2 * np.pi * t_steps / 7e6 + rng.uniform(0, 6))
    s = np.concatenate([[0.0], np.cumsum(route.speed_mps * wobble[1:] * route.step_us / 1e6)])
    s += rng.uniform(0, 2.0)  # traversals start at slightly different places
    stripes, top, bottom, polarity = stripe_world(route, seed)
    t0 = T0_US + traversal * 3_600_000_000

    xs, ys, ts, ps = [], [], [], []
    half_view = width / 2 * route.m_per_px
    for k in range(n_steps):
        here = np.mod(s[k], route.length_m)
        rel = np.mod(stripes - here + half_view, route.length_m)
        visible = np.flatnonzero(rel < 2 * half_view)
        n_ev = rng.poisson(route.events_per_step)
        if len(visible):
            pick = visible[rng.integers(0, len(visible), n_ev)]
            col = (rel[pick] / route.m_per_px).astype(np.int64)
            lit = (top[pick] + bottom[pick]) // 2 if condition.inverted else top[pick]
            row = rng.integers(lit, np.maximum(bottom[pick], lit + 1))
            pol = polarity[pick] ^ np.uint8(condition.inverted)
        else:
            col = rng.integers(0, width, n_ev)
            row = rng.integers(0, height, n_ev)
            pol = rng.integers(0, 2, n_ev).astype(np.uint8)
        noise = rng.random(n_ev) < condition.noise_fraction  # background activity
        col = np.where(noise, rng.integers(0, width, n_ev), col)
        xs.append(np.clip(col, 0, width - 1))
        ys.append(np.clip(row, 0, height - 1))
        ts.append(np.sort(t0 + t_steps[k] + rng.integers(0, route.step_us, n_ev)))
        ps.append(pol)

    gps_t = np.arange(0, int(duration_s * 1e6) + 1, int(1e6 / route.gps_hz), dtype=np.int64)
    gps_xy = route_xy(route, np.interp(gps_t, t_steps, s)) + rng.normal(0, 0.5, (len(gps_t), 2))
    lat, lon = unproject_to_wgs84(ORIGIN_E + gps_xy[:, 0], ORIGIN_N + gps_xy[:, 1], CRS)
    track = track_from_wgs84(t0 + gps_t, lat, lon, crs=CRS)

    with RecordingWriter(path, sensor_size=route.sensor_size, source_format="synth-tiny", codec="lzf",
                         overwrite=True) as writer:
        from evprep.events import EventChunk

        writer.add_events(EventChunk.from_arrays(np.concatenate(xs), np.concatenate(ys), np.concatenate(ts),
                                                 np.concatenate(ps)))
        if frames:
            frame_t = np.arange(0, int(duration_s * 1e6), int(1e6 / route.frame_hz), dtype=np.int64)
            images = np.empty((len(frame_t), height, width), np.uint8)
            for i, ft in enumerate(frame_t):
                here = np.mod(np.interp(ft, t_steps, s), route.length_m)
                rel = np.mod(stripes - here + half_view, route.length_m)
                img = np.full((height, width), 90, np.uint8)
                for j in np.flatnonzero(rel < 2 * half_view):
                    lit = (top[j] + bottom[j]) // 2 if condition.inverted else top[j]
                    bright = bool(polarity[j]) != condition.inverted
                    img[lit : bottom[j], int(rel[j] / route.m_per_px)] = 220 if bright else 20
                images[i] = img
            writer.add_frames(t0 + frame_t, images)
        writer.set_poses(track)
        writer.commit()
    return path


def make_tiny_dataset(
    directory: Path, *, seed: int = 0, frames: bool = True, traversals: int = 2, laps: float = 1.0,
    route: TinyRoute | None = None, overwrite: bool = True,
) -> Path:
    """Recordings in ``directory/recordings``, shards in ``directory/shards`` (returned).

    Defaults: 2 traversals of a 300 m loop, 100 ms bins → about 600 bins, about 1,200 events per bin,
    train and test splits with database bins and queries (most with positives), several shards per split.
    """
    drives = [(f"trav{k}", DAY) for k in range(traversals)]
    return _write_and_split(Path(directory), route or TinyRoute(), drives, seed=seed, laps=laps, frames=frames,
                            config=tiny_config(seed=seed, frames=frames), overwrite=overwrite)


def _write_and_split(directory: Path, route: TinyRoute, drives: list[tuple[str, TinyCondition]], *, seed: int,
                     laps: float, frames: bool, config: SplitConfig, overwrite: bool) -> Path:
    """Traversal k of ``drives`` (name, condition) as ``directory/recordings/<name>.h5``, split into
    ``directory/shards`` (returned)."""
    from evprep.split.pipeline import build_split

    rec_dir = directory / "recordings"
    rec_dir.mkdir(parents=True, exist_ok=True)
    paths = [write_traversal(rec_dir / f"{name}.h5", route, seed=seed, traversal=k, laps=laps, frames=frames,
                             condition=condition)
             for k, (name, condition) in enumerate(drives)]
    out = directory / "shards"
    build_split(paths, out, config, overwrite=overwrite, progress=False)
    return out


def tiny_config(*, seed: int = 0, frames: bool = True, queries: str = "random:0.25") -> SplitConfig:
    """The split settings of :func:`make_tiny_dataset` (small cells for a 300 m loop, small shards)."""
    from evprep.split.config import build_config

    return build_config(
        window="time:100ms", min_events=10, cell_m=30.0, test_fraction=0.3, lambda_m=10.0, delta_m=25.0, phi_m=20.0,
        random_negatives=20, hard_negatives=5, seed=seed, shard_bins=128, frames=frames, queries=queries,
    )


#: The learning world's route: the 300 m loop seen 19.2 m wide (0.3 m per column) with a stripe every
#: 0.5–3 m, so a 64-column view holds ~11 stripes and two bins λ = 10 m apart share about half of them.
LEARNING_ROUTE = TinyRoute(m_per_px=0.3, stripe_gap_m=(0.5, 3.0))


def make_learning_dataset(directory: Path, *, seed: int = 0, laps: float = 2.0, overwrite: bool = True) -> Path:
    """A day traversal (the database) and a night one (the queries) of :data:`LEARNING_ROUTE`, split like
    :func:`make_tiny_dataset` but with the night recording as the only queries, so that every training
    positive is a cross-condition pair. Recordings in ``directory/recordings``, shards (returned) in
    ``directory/shards``: about 290 database bins and 290 queries for training, 180 + 190 for the test.
    """
    return _write_and_split(Path(directory), LEARNING_ROUTE, [("day0", DAY), ("night1", NIGHT)], seed=seed,
                            laps=laps, frames=False, config=tiny_config(seed=seed, frames=False, queries="night*"),
                            overwrite=overwrite)


def write_straight_drive(
    path: Path,
    *,
    length_m: float = 400.0,
    speed_mps: float = 10.0,
    events_per_s: int = 2_000,
    pose_hz: float = 10.0,
    northing_m: float = 0.0,
    t0_us: int = T0_US,
    sensor_size: tuple[int, int] = (32, 24),
    silent: tuple[tuple[float, float], ...] = (),
    pose_gaps: tuple[tuple[float, float], ...] = (),
    frames: bool = False,
    crs: str = CRS,
    seed: int = 0,
) -> Path:
    """A noiseless drive east along a straight road: the test case whose bins and positions are known.

    Events are evenly spaced in time (``events_per_s``) except in the ``silent`` intervals (seconds from
    the start, half-open); pose fixes are dropped strictly inside the ``pose_gaps`` intervals. Position
    at time s seconds is ``(ORIGIN_E + speed·s, ORIGIN_N + northing_m)`` (or local metres with
    ``crs="local"``).
    """
    rng = np.random.default_rng(seed)
    duration_us = int(round(length_m / speed_mps * 1e6))
    n = int(events_per_s * duration_us / 1e6)
    # Evenly spaced from 0 to the full duration inclusive, so the last window is complete.
    t_rel = (np.arange(n + 1, dtype=np.int64) * duration_us) // max(n, 1)
    keep = np.ones(n + 1, bool)
    for a, b in silent:
        keep &= ~((t_rel >= a * 1e6) & (t_rel < b * 1e6))
    t_rel = t_rel[keep]
    width, height = sensor_size
    x = rng.integers(0, width, len(t_rel))
    y = rng.integers(0, height, len(t_rel))
    p = rng.integers(0, 2, len(t_rel))
    pose_t = np.arange(0, duration_us + 1, int(round(1e6 / pose_hz)), dtype=np.int64)
    keep_pose = np.ones(len(pose_t), bool)
    for a, b in pose_gaps:
        keep_pose &= ~((pose_t > a * 1e6) & (pose_t < b * 1e6))
    pose_t = pose_t[keep_pose]
    e = speed_mps * pose_t / 1e6
    nn = np.full(len(pose_t), northing_m)
    from evprep.events import EventChunk
    from evprep.geo import LOCAL_CRS, track_from_local

    if crs == LOCAL_CRS:
        track = track_from_local(t0_us + pose_t, e, nn)
    else:
        lat, lon = unproject_to_wgs84(ORIGIN_E + e, ORIGIN_N + nn, crs)
        track = track_from_wgs84(t0_us + pose_t, lat, lon, crs=crs)
        # Exact metres (no projection round trip), so hand-computed distances hold to the micrometre.
        track = type(track)(t=track.t, easting=ORIGIN_E + e, northing=ORIGIN_N + nn, lat=track.lat, lon=track.lon,
                            alt=track.alt, crs=crs)
    with RecordingWriter(path, sensor_size=sensor_size, source_format="synth-straight", codec="lzf",
                         overwrite=True) as writer:
        writer.add_events(EventChunk.from_arrays(x, y, t0_us + t_rel, p))
        if frames:
            ft = np.arange(0, duration_us, 50_000, dtype=np.int64)
            images = (np.arange(len(ft), dtype=np.int64)[:, None, None] % 256 * np.ones((1, height, width))).astype(
                np.uint8)
            writer.add_frames(t0_us + ft, images)
        writer.set_poses(track)
        writer.commit()
    return path
