"""Driving a traversal through the synthetic town: speed profile, camera pose, frames, events, GPS.

A traversal is deterministic for its :class:`TraversalSpec` (and the town). The motion is computed first
(cheap scalars), then rendered twice: at ``render_hz`` for the DVS emulator (small motion per frame, as
the emulator needs) and at ``aps_hz`` for the intensity frames a DAVIS records.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np

from evprep.emulator import DvsEmulator, DvsParams, default_params
from evprep.events import EventChunk
from evprep.geo import unproject_to_wgs84, utm_epsg
from evprep.synth.world import CONDITIONS, CameraModel, Condition, Town

#: Where the town is: West Philadelphia (MVSEC's home), with its UTM 18S frame.
ORIGIN_LAT, ORIGIN_LON = 39.9530, -75.1960
ORIGIN_CRS = utm_epsg(ORIGIN_LAT, ORIGIN_LON)  # EPSG:32618


#: Colour balance (R, G, B gains) of the colour frames per condition.
TINTS: dict[str, tuple[float, float, float]] = {
    "day": (1.0, 1.0, 0.97), "dusk": (1.08, 0.97, 0.88), "night": (1.15, 0.95, 0.7),
    "fog": (0.97, 1.0, 1.03), "rain": (0.93, 0.98, 1.05),
}


@dataclass(frozen=True)
class TraversalSpec:
    name: str
    condition: str = "day"
    seed: int = 0
    start_time_us: int = 1_506_117_000_000_000
    start_s_m: float = 0.0
    start_speed_mps: float = 0.0  # 0: the traversal starts from a standstill
    distance_m: float | None = None  # default: one loop
    cruise_mps: float = 10.0
    stop_probability: float = 0.4  # chance of a stop at each junction (a red light)
    render_hz: float = 200.0
    aps_hz: float = 20.0
    gps_hz: float = 5.0
    gps_noise_m: float = 1.5
    lane_offset_m: float = -1.8  # right-hand traffic


@dataclass
class Motion:
    t_us: np.ndarray  # render times (absolute µs)
    s: np.ndarray  # arc length along the route (unwrapped: may exceed one loop)
    lateral: np.ndarray
    yaw: np.ndarray  # relative to the street direction (radians)
    speed: np.ndarray


def plan_motion(town: Town, spec: TraversalSpec) -> Motion:
    """Speed profile with accelerations, cruising variation and stops at some junctions."""
    rng = np.random.default_rng(spec.seed)
    dt = 1.0 / spec.render_hz
    distance = spec.distance_m if spec.distance_m is not None else town.route.length
    length = town.route.length
    laps = range(int(distance // length) + 2)
    junctions = np.sort(np.concatenate([town.route.junction_s + k * length for k in laps]))
    junctions = junctions[junctions > spec.start_s_m + 5]
    stops = set(np.flatnonzero(rng.random(len(junctions)) < spec.stop_probability).tolist())
    accel, brake, corner_speed = 1.6, 2.4, 5.0
    s, v, t = spec.start_s_m, spec.start_speed_mps, 0.0
    wait = 0.0
    next_j = 0
    out_s, out_v = [], []
    cruise_phase = rng.uniform(0, 2 * np.pi)
    while s < spec.start_s_m + distance:
        while next_j < len(junctions) and junctions[next_j] < s:
            next_j += 1
        target = spec.cruise_mps * (1 + 0.12 * np.sin(2 * np.pi * t / 17.0 + cruise_phase))
        if next_j < len(junctions):
            to_go = junctions[next_j] - s
            limit = 0.0 if next_j in stops else corner_speed
            target = min(target, np.sqrt(limit**2 + 2 * brake * max(to_go - 1.0, 0.0)))
            if next_j in stops and to_go < 1.5 and wait <= 0 and v < 0.3:
                wait = rng.uniform(1.0, 3.0)
                stops.discard(next_j)
        if wait > 0:
            wait -= dt
            v = 0.0
        elif v < target:
            v = min(target, v + accel * dt)
        else:
            v = max(target, v - brake * dt)
        s += v * dt
        t += dt
        out_s.append(s)
        out_v.append(v)
    n = len(out_s)
    t_rel = np.arange(1, n + 1) * dt
    # Smooth lateral wander inside the lane and the small yaw it implies, plus steering jitter.
    wander = 0.25 * np.sin(2 * np.pi * t_rel / rng.uniform(6, 11) + rng.uniform(0, 6))
    lateral = spec.lane_offset_m + wander + rng.normal(0, 0.05)
    speed = np.array(out_v)
    dlat = np.gradient(lateral, dt)
    yaw = np.arctan2(dlat, np.maximum(speed, 0.5)) + 0.01 * np.sin(2 * np.pi * t_rel / 2.3 + rng.uniform(0, 6))
    t_us = spec.start_time_us + np.round(t_rel * 1e6).astype(np.int64)
    return Motion(t_us, np.array(out_s), lateral.astype(np.float64), yaw, speed)


#: Contrast thresholds of the sample's DAVIS (ln units). v2e's CLI default is 0.2; 0.3 is closer to a
#: DAVIS346 at its default biases and gives MVSEC-like rates (a few hundred thousand events per second).
SAMPLE_THRESHOLD = 0.3


def dvs_params_for(cond: Condition, base: DvsParams | None = None) -> DvsParams:
    """``base`` (default: v2e's CLI defaults with :data:`SAMPLE_THRESHOLD`) with the condition's shot-noise
    rate (noise grows in the dark) and photoreceptor cutoff (the bandwidth follows the photocurrent; v2e
    scales it with DN inside a frame, this scales it with the scene's absolute light, which the DN range of
    a night rendering does not show)."""
    if base is None:
        base = replace(default_params(), pos_thres=SAMPLE_THRESHOLD, neg_thres=SAMPLE_THRESHOLD)
    return replace(base, shot_noise_rate_hz=cond.shot_noise_hz, cutoff_hz=cond.cutoff_hz)


@dataclass
class Traversal:
    """A planned traversal: call :meth:`events` and :meth:`aps_frames` to render it."""

    town: Town
    spec: TraversalSpec
    motion: Motion = field(init=False)

    def __post_init__(self) -> None:
        self.motion = plan_motion(self.town, self.spec)
        self.condition = CONDITIONS[self.spec.condition]

    @property
    def duration_s(self) -> float:
        return (self.motion.t_us[-1] - self.motion.t_us[0]) / 1e6

    def _render_dn(self, k: int, rng: np.random.Generator) -> np.ndarray:
        m = self.motion
        return self.town.render(float(m.s[k]), float(m.lateral[k]), float(m.yaw[k]), self.condition, rng)

    def events(self, params: DvsParams | None = None, batch_frames: int = 50,
               frames_out: list[tuple[int, np.ndarray]] | None = None) -> Iterator[EventChunk]:
        """DVS events of the whole traversal, in time-ordered chunks (one per ``batch_frames`` frames).

        With ``frames_out`` the intensity frames (as :meth:`aps_frames`, at ``aps_hz``) are taken from the
        same renderings and appended to it, which saves rendering them a second time.
        """
        emu = DvsEmulator(dvs_params_for(self.condition, params), self.town.camera.width,
                          self.town.camera.height, seed=self.spec.seed + 1)
        rng = np.random.default_rng(self.spec.seed + 2)
        aps_rng = np.random.default_rng(self.spec.seed + 3)
        every = self._aps_every
        pending: list[EventChunk] = []
        for k in range(len(self.motion.t_us)):
            img = self._render_dn(k, rng)
            if frames_out is not None and k % every == 0:
                frames_out.append((int(self.motion.t_us[k]), self._aps_noise(img, aps_rng)))
            chunk = emu.step(np.clip(img, 0, 255), int(self.motion.t_us[k]))
            if len(chunk):
                pending.append(chunk)
            if len(pending) >= batch_frames:
                yield EventChunk.concatenate(pending)
                pending = []
        if pending:
            yield EventChunk.concatenate(pending)

    @property
    def _aps_every(self) -> int:
        return max(1, round(self.spec.render_hz / self.spec.aps_hz))

    def _noise_sigma(self, img: np.ndarray) -> np.ndarray:
        # Read noise plus signal-dependent shot noise (DN): dark frames get grainy.
        return np.sqrt(self.condition.frame_noise_dn**2 + 0.5 * np.clip(img, 0, None))

    def _aps_noise(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        noisy = img + rng.normal(0, 1, img.shape) * self._noise_sigma(img)
        return np.clip(noisy, 0, 255).astype(np.uint8)

    def aps_frames(self) -> Iterator[tuple[int, np.ndarray]]:
        """Intensity frames (absolute µs, uint8) at ``aps_hz``, with the condition's sensor noise."""
        rng = np.random.default_rng(self.spec.seed + 3)
        for k in range(0, len(self.motion.t_us), self._aps_every):
            yield int(self.motion.t_us[k]), self._aps_noise(self._render_dn(k, rng), rng)

    def colour_frames(self, camera: CameraModel, hz: float) -> Iterator[tuple[int, np.ndarray]]:
        """RGB uint8 frames from another camera (RobotCar's Bumblebee) at ``hz``, with the condition's noise.

        The world is grey; a per-condition tint (warm sodium lamps at night, blue-grey rain) and per-channel
        noise make three distinct channels, so a demosaicing converter has real work to do.
        """
        every = max(1, round(self.spec.render_hz / hz))
        rng = np.random.default_rng(self.spec.seed + 5)
        tint = np.array(TINTS.get(self.spec.condition, (1.0, 1.0, 1.0)), np.float32)
        m = self.motion
        for k in range(0, len(m.t_us), every):
            img = self.town.render(float(m.s[k]), float(m.lateral[k]), float(m.yaw[k]), self.condition, rng,
                                   camera=camera)
            sigma = self._noise_sigma(img)
            rgb = img[:, :, None] * tint + rng.normal(0, 1, (*img.shape, 3)).astype(np.float32) * sigma[:, :, None]
            yield int(m.t_us[k]), np.clip(rgb, 0, 255).astype(np.uint8)

    def local_positions(self, t_us: np.ndarray) -> np.ndarray:
        """(N, 2) local east/north metres of the vehicle at the given times (lateral offset included)."""
        m = self.motion
        s = np.interp(t_us, m.t_us, m.s)
        lat_off = np.interp(t_us, m.t_us, m.lateral)
        centre = self.town.route.position(s)
        heading = self.town.route.heading(s)
        normal = np.column_stack([-np.sin(heading), np.cos(heading)])  # to the left of travel
        return centre + normal * lat_off[:, None]

    def gps(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t µs, lat, lon) fixes at ``gps_hz`` with correlated noise (a consumer receiver's wander)."""
        m = self.motion
        step = int(round(1e6 / self.spec.gps_hz))
        t = np.arange(int(m.t_us[0]), int(m.t_us[-1]) + 1, step, dtype=np.int64)
        rng = np.random.default_rng(self.spec.seed + 4)
        xy = self.local_positions(t)
        # First-order Gauss–Markov noise with a ~10 s correlation time and the given stationary std.
        a = np.exp(-1.0 / (self.spec.gps_hz * 10.0))
        noise = np.zeros((len(t), 2))
        for i in range(1, len(t)):
            noise[i] = a * noise[i - 1] + np.sqrt(1 - a * a) * rng.normal(0, self.spec.gps_noise_m, 2)
        lat, lon = local_to_wgs84(xy + noise)
        return t, lat, lon


def local_to_wgs84(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local metres (east, north) from the town origin → WGS84 degrees, through the origin's UTM zone."""
    from evprep.geo import project_wgs84

    e0, n0 = project_wgs84(np.array([ORIGIN_LAT]), np.array([ORIGIN_LON]), ORIGIN_CRS)
    return unproject_to_wgs84(e0[0] + xy[:, 0], n0[0] + xy[:, 1], ORIGIN_CRS)
