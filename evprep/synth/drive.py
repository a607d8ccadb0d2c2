"""A small procedural drive: a loop route, a street facade, a moving camera and DVS-like events.

This is the first, deliberately simple synthetic world (the full town with conditions comes with
``evprep synth --preset full``). Places along the route look different from each other and the same on
every traversal, because the facade is generated from the route seed alone; the traversal seed only
changes the speed profile, the GPS noise and the sensor noise.

The camera looks sideways at the facade (so the image moves horizontally with the car); frames are
rendered with linear interpolation at ``render_hz`` and turned into events by a per-pixel log-intensity
reference with a contrast threshold — a compact DVS model, not the v2e emulator.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from evprep.events import EventChunk
from evprep.geo import unproject_to_wgs84

WIDTH, HEIGHT = 346, 260
#: West Philadelphia (MVSEC's home), UTM 18S.
ORIGIN_LAT, ORIGIN_LON = 39.952, -75.193
ORIGIN_CRS = "EPSG:32618"
ORIGIN_E, ORIGIN_N = 483_497.0, 4_422_470.0
TEXTURE_M_PER_PX = 0.05  # facade resolution along the route


@dataclass(frozen=True)
class DriveConfig:
    loop_width_m: float = 240.0
    loop_height_m: float = 160.0
    duration_s: float = 12.0
    cruise_mps: float = 9.0
    render_hz: float = 500.0
    frame_hz: float = 20.0
    gps_hz: float = 5.0
    gps_noise_m: float = 1.5
    threshold: float = 0.25
    brightness: float = 1.0  # 1 = day; night uses ~0.15
    noise_events_hz: float = 0.2  # background activity per pixel
    start_s_m: float = 0.0
    route_seed: int = 7
    traversal_seed: int = 0
    t0_us: int = 1_506_117_000_000_000  # a plausible MVSEC-era Unix time


def route_polyline(cfg: DriveConfig) -> np.ndarray:
    """Corners of a rounded rectangle (local metres, counter-clockwise), closed."""
    w, h, r = cfg.loop_width_m, cfg.loop_height_m, 15.0
    pts: list[tuple[float, float]] = []
    for cx, cy, a0 in ((w - r, r, -90), (w - r, h - r, 0), (r, h - r, 90), (r, r, 180)):
        for a in np.linspace(a0, a0 + 90, 8):
            pts.append((cx + r * np.cos(np.radians(a)), cy + r * np.sin(np.radians(a))))
    pts.append(pts[0])
    return np.array(pts)


def _arc_length(poly: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poly, axis=0).T))])


def position_at(poly: np.ndarray, s: np.ndarray) -> np.ndarray:
    arc = _arc_length(poly)
    s = np.mod(s, arc[-1])
    return np.column_stack([np.interp(s, arc, poly[:, 0]), np.interp(s, arc, poly[:, 1])])


def facade_texture(length_m: float, seed: int) -> np.ndarray:
    """A (HEIGHT, columns) float32 facade in 0..1: buildings, windows, signs, trees, poles."""
    rng = np.random.default_rng(seed)
    cols = int(length_m / TEXTURE_M_PER_PX) + WIDTH * 4
    tex = np.empty((HEIGHT, cols), np.float32)
    rows = np.arange(HEIGHT)[:, None]
    c = 0
    while c < cols:
        bw = int(rng.integers(120, 420))
        base = rng.uniform(0.25, 0.8)
        roof = int(rng.integers(20, 90))
        block = np.full((HEIGHT, bw), base, np.float32)
        block[:roof] = 0.9  # sky
        win_w, win_h = int(rng.integers(10, 26)), int(rng.integers(14, 30))
        gap_x, gap_y = int(rng.integers(8, 20)), int(rng.integers(10, 22))
        shade = rng.uniform(0.05, 0.3)
        for wy in range(roof + 10, HEIGHT - 70, win_h + gap_y):
            for wx in range(6, bw - win_w, win_w + gap_x):
                block[wy : wy + win_h, wx : wx + win_w] = shade + rng.uniform(0, 0.15)
        if rng.random() < 0.5:  # shop sign
            sx = int(rng.integers(0, max(1, bw - 80)))
            block[HEIGHT - 70 : HEIGHT - 50, sx : sx + 80] = rng.uniform(0.0, 1.0)
        if rng.random() < 0.4:  # tree in front
            tx, tr = int(rng.integers(20, bw - 20)), int(rng.integers(18, 40))
            yy, xx = np.ogrid[:HEIGHT, :bw]
            crown = (yy - (HEIGHT - 110)) ** 2 + (xx - tx) ** 2 < tr**2
            block[crown] = 0.18 + 0.1 * rng.random()
            block[HEIGHT - 110 :, tx - 3 : tx + 3] = 0.12
        block[HEIGHT - 25 :] = 0.35 + 0.2 * ((np.arange(bw) // 30) % 2)  # kerb and road markings
        take = min(bw, cols - c)
        tex[:, c : c + take] = block[:, :take]
        c += take
    tex += 0.03 * np.sin(rows / 3.0).astype(np.float32)
    return np.clip(tex, 0.0, 1.0)


def speed_profile(cfg: DriveConfig, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Along-route distance at times t: accelerate, cruise with gentle variation, brake to a stop."""
    ramp = np.clip(t / 3.0, 0, 1) * np.clip((cfg.duration_s - t) / 2.5, 0, 1)
    wobble = 1 + 0.15 * np.sin(2 * np.pi * t / rng.uniform(6, 10) + rng.uniform(0, 6))
    v = cfg.cruise_mps * ramp * wobble
    dt = np.diff(t, prepend=t[0])
    return cfg.start_s_m + np.cumsum(v * dt)


@dataclass
class Drive:
    events: list[EventChunk]
    frames: list[tuple[int, np.ndarray]]
    gps_t: np.ndarray
    gps_lat: np.ndarray
    gps_lon: np.ndarray
    pose_t: np.ndarray
    pose_x: np.ndarray
    pose_y: np.ndarray


def _render(tex: np.ndarray, s_m: float, brightness: float) -> np.ndarray:
    """Linear-interpolated view of the facade centred at route position ``s_m`` (intensity 0..255)."""
    col = s_m / TEXTURE_M_PER_PX + np.arange(WIDTH, dtype=np.float64)
    c0 = np.floor(col).astype(np.int64) % (tex.shape[1] - 1)
    w = (col - np.floor(col)).astype(np.float32)
    img = tex[:, c0] * (1 - w) + tex[:, c0 + 1] * w
    return img * (255.0 * brightness)


def generate_drive(cfg: DriveConfig) -> Drive:
    rng = np.random.default_rng(cfg.traversal_seed)
    poly = route_polyline(cfg)
    length = _arc_length(poly)[-1]
    tex = facade_texture(length, cfg.route_seed)
    n_steps = int(cfg.duration_s * cfg.render_hz)
    t_s = np.arange(n_steps + 1) / cfg.render_hz
    s = speed_profile(cfg, t_s, rng)
    step_us = int(round(1e6 / cfg.render_hz))
    frame_every = max(1, int(round(cfg.render_hz / cfg.frame_hz)))

    events = list(_events_stream(cfg, tex, s % length, step_us, rng))
    frames = []
    for k in range(0, n_steps + 1, frame_every):
        img = _render(tex, s[k] % length, cfg.brightness)
        noisy = img + rng.normal(0, 2.0 + 6.0 * (1 - cfg.brightness), img.shape)
        frames.append((cfg.t0_us + k * step_us, np.clip(noisy, 0, 255).astype(np.uint8)))

    pose_t = cfg.t0_us + (np.arange(0, cfg.duration_s, 0.1) * 1e6).astype(np.int64)
    pose_xy = position_at(poly, np.interp((pose_t - cfg.t0_us) / 1e6, t_s, s))
    gps_t = cfg.t0_us + (np.arange(0, cfg.duration_s, 1 / cfg.gps_hz) * 1e6).astype(np.int64)
    gps_xy = position_at(poly, np.interp((gps_t - cfg.t0_us) / 1e6, t_s, s))
    gps_xy = gps_xy + rng.normal(0, cfg.gps_noise_m, gps_xy.shape)
    lat, lon = unproject_to_wgs84(ORIGIN_E + gps_xy[:, 0], ORIGIN_N + gps_xy[:, 1], ORIGIN_CRS)
    return Drive(events, frames, gps_t, lat, lon, pose_t, pose_xy[:, 0], pose_xy[:, 1])


def _events_stream(
    cfg: DriveConfig, tex: np.ndarray, s: np.ndarray, step_us: int, rng: np.random.Generator
) -> Iterator[EventChunk]:
    ref = np.log1p(_render(tex, s[0], cfg.brightness))
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH]
    xs, ys = xs.ravel().astype(np.uint16), ys.ravel().astype(np.uint16)
    theta = cfg.threshold
    noise_p = cfg.noise_events_hz * step_us / 1e6
    batch: list[EventChunk] = []
    for k in range(1, len(s)):
        cur = np.log1p(_render(tex, s[k], cfg.brightness)).ravel()
        diff = cur - ref.ravel()
        n = np.floor(np.abs(diff) / theta).astype(np.int64)
        noise = rng.random(n.size) < noise_p
        fired = np.flatnonzero((n > 0) | noise)
        if len(fired):
            counts = np.maximum(n[fired], 1)
            pix = np.repeat(fired, counts)
            pol = np.repeat((diff[fired] > 0) | ((n[fired] == 0) & (rng.random(len(fired)) < 0.5)), counts)
            t = cfg.t0_us + (k - 1) * step_us + rng.integers(1, step_us + 1, len(pix))
            order = np.argsort(t, kind="stable")
            batch.append(EventChunk.from_arrays(xs[pix[order]], ys[pix[order]], t[order], pol[order]))
        ref_flat = ref.ravel()
        ref_flat += np.sign(diff) * n * theta
        ref = ref_flat.reshape(HEIGHT, WIDTH)
        if len(batch) >= 50:
            yield EventChunk.concatenate(batch)
            batch = []
    if batch:
        yield EventChunk.concatenate(batch)
