"""A procedural town for place recognition: a street corridor along a looped route, seen by a
forward-looking DAVIS346-geometry camera under several conditions.

The town is a function of its seed only, so every traversal sees the same places; a traversal's own seed
changes its speed profile, lateral position, yaw wobble, GPS noise and sensor noise.

Geometry ("straightened corridor"): the street is parameterised by the route's arc length ``s``. In the
vehicle's street frame (forward = along the route, left, up) the facades are two vertical planes at
``±half_width`` and the road is the plane ``z = 0``. Each camera ray is intersected with the three planes
analytically, so a frame costs a few vectorised passes over the 90 k pixels. At corners the corridor is
straightened (the facade texture continues around the corner), a deliberate simplification: places stay
consistent and distinct, which is what place recognition needs, and the GPS track still turns.

What a place looks like: buildings of varied width, height, tone and window grid; doors; shop signs with
individual stripe/block patterns; trees and poles painted in front of the facades; parked cars at the kerb;
road markings (dashed centre line, edge lines, kerbs, pedestrian crossings at junctions).

Conditions: ``day``, ``dusk`` (dimmer, lower contrast), ``night`` (low ambient light, street lamps,
lit windows, headlights; frames dark and noisy), ``fog`` (contrast falls with distance), ``rain``
(lower contrast, darker, streaks in the frames).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from evprep.synth import render_kernel

WIDTH, HEIGHT = 346, 260
TEX_M = 0.1  # facade and road texture resolution (m per texel)
FACADE_H_M = 16.0  # texture height of the facades
SKY_ALBEDO = -1.0  # marker in the facade texture for "above the roof line"
MIP_LEVELS = 6  # texture pyramid: a texel stays about one pixel wide out to ~400 m
LAMP_SPACING_M, LAMP_HEIGHT_M = 25.0, 6.0  # street lamps along both kerbs


# ------------------------------------------------------------------------------------------------
# Route
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Route:
    """A closed polyline in local metres (east, north), with its arc length."""

    points: np.ndarray  # (K, 2), closed: points[0] == points[-1]
    junction_s: np.ndarray  # arc lengths of the corners (where cars stop)

    @cached_property
    def arc(self) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(self.points, axis=0).T))])

    @property
    def length(self) -> float:
        return float(self.arc[-1])

    def position(self, s: np.ndarray) -> np.ndarray:
        s = np.mod(np.asarray(s, float), self.length)
        return np.column_stack([np.interp(s, self.arc, self.points[:, 0]), np.interp(s, self.arc, self.points[:, 1])])

    def heading(self, s: np.ndarray) -> np.ndarray:
        """Direction of travel (radians, counter-clockwise from east) at arc length s."""
        s = np.mod(np.asarray(s, float), self.length)
        seg = np.clip(np.searchsorted(self.arc, s, side="right") - 1, 0, len(self.points) - 2)
        d = self.points[seg + 1] - self.points[seg]
        return np.arctan2(d[:, 1], d[:, 0])


def make_route(seed: int, approx_length_m: float) -> Route:
    """A rectilinear loop about ``approx_length_m`` long: a rectangle of blocks with one notch (a jog out
    and back) in its south and its north side, so the route has left and right turns and legs of different
    lengths. Corners are rounded (radius 8 m); their arc lengths are the junctions where cars stop."""
    rng = np.random.default_rng(seed)
    jog_s, jog_n = rng.uniform(30, 60), rng.uniform(30, 60)
    perimeter = approx_length_m - 2 * (jog_s + jog_n)
    width = perimeter / 2 * rng.uniform(0.55, 0.7)
    height = perimeter / 2 - width
    a, b = sorted(rng.uniform(0.2, 0.8, 2) * width)
    c, d = sorted(rng.uniform(0.2, 0.8, 2) * width)
    if b - a < 40:
        b = min(width - 20, a + 40)
    if d - c < 40:
        d = min(width - 20, c + 40)
    pts = np.array([
        (0, 0), (a, 0), (a, -jog_s), (b, -jog_s), (b, 0), (width, 0),
        (width, height), (d, height), (d, height + jog_n), (c, height + jog_n), (c, height), (0, height), (0, 0),
    ], dtype=float)
    rounded, junctions = _round_corners(pts, radius=8.0)
    return Route(rounded, junctions)


def _round_corners(pts: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Replace each corner of a closed polyline by a short Bézier arc; returns (polyline, corners' arc lengths).

    The start point (pts[0], itself a corner) is kept as the polyline's start so arc length 0 stays there.
    """
    n = len(pts) - 1
    out: list[np.ndarray] = []
    corner_index = []
    for i in range(n):
        prev, cur, nxt = pts[i - 1 if i else n - 1], pts[i], pts[i + 1]
        a, b = cur - prev, nxt - cur
        la, lb = np.hypot(*a), np.hypot(*b)
        r = min(radius, la / 2.5, lb / 2.5)
        start, end = cur - a / la * r, cur + b / lb * r
        corner_index.append(len(out) + 2)
        for w in np.linspace(0, 1, 5):
            out.append((1 - w) ** 2 * start + 2 * (1 - w) * w * cur + w**2 * end)
    poly = np.vstack([np.array(out), out[0]])
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poly, axis=0).T))])
    return poly, arc[corner_index]


# ------------------------------------------------------------------------------------------------
# Textures
# ------------------------------------------------------------------------------------------------
def _box_down(tex: np.ndarray) -> np.ndarray:
    """Half-resolution version (2×2 box filter), keeping sky texels where all four are sky."""
    h, w = (tex.shape[0] // 2) * 2, (tex.shape[1] // 2) * 2
    t = tex[:h, :w]
    sky = t == SKY_ALBEDO
    vals = np.where(sky, 0.0, t)
    cnt = (~sky).reshape(h // 2, 2, w // 2, 2).sum(axis=(1, 3))
    s = vals.reshape(h // 2, 2, w // 2, 2).sum(axis=(1, 3))
    out = np.where(cnt > 0, s / np.maximum(cnt, 1), SKY_ALBEDO).astype(np.float32)
    return out


def facade_texture(length_m: float, rng: np.random.Generator, junction_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(albedo (rows, cols), lamp/window emission (rows, cols)) for one side of the street.

    Row 0 is the top of the texture (FACADE_H_M above the road), so images need no flipping.
    """
    rows = int(FACADE_H_M / TEX_M)
    cols = int(length_m / TEX_M) + 1
    alb = np.full((rows, cols), SKY_ALBEDO, np.float32)
    emit = np.zeros((rows, cols), np.float32)
    z = (rows - 1 - np.arange(rows)) * TEX_M  # height of each texture row (m)
    c = 0
    while c < cols:
        width = int(rng.uniform(7, 28) / TEX_M)
        near_junction = np.any(np.abs(junction_s - c * TEX_M) < 10)
        if near_junction:  # a gap in the facade at junctions: low wall, open sky
            alb[z <= 1.0, c : c + width // 3] = rng.uniform(0.3, 0.5)
            c += width // 3
            continue
        height = rng.uniform(5, FACADE_H_M - 1)
        tone = rng.uniform(0.22, 0.82)
        block = np.full((rows, width), SKY_ALBEDO, np.float32)
        wall = z <= height
        block[wall] = np.clip(tone + rng.normal(0, 0.025, (int(wall.sum()), width)), 0, 1)
        em = np.zeros_like(block)
        # Windows: a grid per building, each window with its own frame/glass contrast.
        win_w, win_h = rng.uniform(0.8, 2.0), rng.uniform(1.0, 1.8)
        gap_x, floor_h = rng.uniform(0.8, 2.5), rng.uniform(2.8, 3.6)
        glass = rng.uniform(0.05, 0.3) if tone > 0.45 else rng.uniform(0.55, 0.9)
        lit_fraction = rng.uniform(0.2, 0.6)
        zf = 3.2
        while zf + win_h < height - 0.5:
            xw = rng.uniform(0.4, 1.2)
            while xw + win_w < width * TEX_M - 0.4:
                r0, r1 = _rows(zf + win_h, rows), _rows(zf, rows)
                c0, c1 = int(xw / TEX_M), int((xw + win_w) / TEX_M)
                block[r0:r1, c0:c1] = glass + rng.normal(0, 0.02)
                block[r0 : r0 + 1, c0:c1] = tone * 0.6  # lintel shadow
                if rng.random() < lit_fraction:
                    em[r0:r1, c0:c1] = rng.uniform(0.4, 1.0)
                xw += win_w + gap_x
            zf += floor_h
        # Ground floor: a door, and often a shop sign with its own pattern.
        door = int(rng.uniform(0.5, max(0.6, width * TEX_M - 2)) / TEX_M)
        block[_rows(2.2, rows) :, door : door + int(1.2 / TEX_M)] = tone * 0.35
        if rng.random() < 0.55 and width * TEX_M > 6:
            sx0 = int(rng.uniform(0.5, width * TEX_M - 5.5) / TEX_M)
            sw = int(rng.uniform(3, 5) / TEX_M)
            r0, r1 = _rows(3.1, rows), _rows(2.4, rows)
            pattern = rng.integers(0, 3)
            xs = np.arange(sw)
            if pattern == 0:  # stripes
                period = int(rng.integers(3, 9))
                vals = np.where((xs // period) % 2 == 0, rng.uniform(0.7, 1.0), rng.uniform(0.0, 0.3))
                block[r0:r1, sx0 : sx0 + sw] = vals[None, :]
            elif pattern == 1:  # lettering-like blocks
                letters = rng.random(max(1, sw // 4)) < 0.6
                vals = np.repeat(letters, 4)[:sw].astype(np.float32) * 0.8 + 0.1
                block[r0:r1, sx0 : sx0 + len(vals)] = vals[None, :]
            else:  # a plain bright panel with a dark border
                block[r0:r1, sx0 : sx0 + sw] = rng.uniform(0.75, 1.0)
                block[r0, sx0 : sx0 + sw] = block[r1 - 1, sx0 : sx0 + sw] = 0.1
            em[r0:r1, sx0 : sx0 + sw] = np.where(block[r0:r1, sx0 : sx0 + sw] > 0.5, 0.8, 0.0)
        take = min(width, cols - c)
        alb[:, c : c + take] = block[:, :take]
        emit[:, c : c + take] = em[:, :take]
        c += take
    _street_furniture(alb, emit, rng, z)
    return alb, emit


def _rows(z_m: float, rows: int) -> int:
    """Texture row index of height z (row 0 = top)."""
    return int(np.clip(rows - 1 - z_m / TEX_M, 0, rows - 1))


def _street_furniture(alb: np.ndarray, emit: np.ndarray, rng: np.random.Generator, z: np.ndarray) -> None:
    """Trees, poles with lamps and parked cars painted in front of the facade."""
    rows, cols = alb.shape
    c = int(rng.uniform(5, 20) / TEX_M)
    while c < cols:
        kind = rng.choice(["tree", "pole", "car", "none"], p=[0.3, 0.3, 0.25, 0.15])
        if kind == "tree":
            crown_r = rng.uniform(1.5, 3.0) / TEX_M
            crown_z = rng.uniform(4.0, 6.5)
            rr, cc = np.ogrid[:rows, -int(crown_r) : int(crown_r) + 1]
            cz = _rows(crown_z, rows)
            inside = (rr - cz) ** 2 + cc**2 < crown_r**2
            cols_idx = np.clip(c + cc[0], 0, cols - 1)
            sub = alb[:, cols_idx]
            leaves = 0.12 + 0.1 * rng.random(inside.shape)
            sub[inside] = leaves[inside]
            alb[:, cols_idx] = sub
            alb[_rows(crown_z - crown_r * TEX_M, rows) :, max(0, c - 2) : c + 2] = 0.1  # trunk
        elif kind == "pole":
            top = rng.uniform(5, 7)
            alb[_rows(top, rows) :, c : c + 2] = 0.15
            lamp_r0 = _rows(top, rows)
            alb[lamp_r0 : lamp_r0 + 3, c - 4 : c + 6] = 0.9
            emit[lamp_r0 : lamp_r0 + 3, c - 4 : c + 6] = 1.0
        elif kind == "car":
            length = int(rng.uniform(3.8, 4.8) / TEX_M)
            body = rng.uniform(0.05, 0.95)
            alb[_rows(1.0, rows) :, c : c + length] = body
            alb[_rows(1.45, rows) : _rows(1.0, rows), c + length // 5 : c + 4 * length // 5] = 0.15  # windows
            alb[_rows(0.45, rows) :, c + length // 8 : c + length // 8 + 6] = 0.05  # wheels
            alb[_rows(0.45, rows) :, c + 7 * length // 8 - 6 : c + 7 * length // 8] = 0.05
        c += int(rng.uniform(6, 18) / TEX_M)


def road_texture(length_m: float, half_width: float, rng: np.random.Generator, junction_s: np.ndarray) -> np.ndarray:
    """Albedo of the road plane: (lateral texels across 2·half_width, along texels); row 0 = left edge."""
    lat = int(2 * half_width / TEX_M)
    cols = int(length_m / TEX_M) + 1
    y = half_width - (np.arange(lat) + 0.5) * TEX_M  # lateral coordinate of each row (left positive)
    # Asphalt is nearly uniform at 10 cm: a weak grain, so the road does not drown the facades in events.
    tex = (0.32 + rng.normal(0, 0.012, (lat, cols))).astype(np.float32)
    s = np.arange(cols) * TEX_M
    kerb = half_width - 2.5
    sidewalk = np.abs(y) > kerb
    tex[sidewalk] = 0.55 + rng.normal(0, 0.02, (int(sidewalk.sum()), cols))
    tex[(np.abs(y) > kerb - 0.15) & (np.abs(y) <= kerb)] = 0.75  # kerb stones
    edge = (np.abs(np.abs(y) - (kerb - 0.4)) < 0.08)
    tex[edge] = 0.85
    dashes = ((s // 3.0) % 2 == 0)[None, :] & (np.abs(y) < 0.08)[:, None]
    tex[dashes] = 0.85
    for js in junction_s:  # pedestrian crossing before each junction
        for k in range(8):
            c0 = int((js - 14 + k * 1.0) / TEX_M)
            if 0 <= c0 < cols - 5:
                tex[~sidewalk, c0 : c0 + 5] = 0.85
    return np.clip(tex, 0, 1)


def _mips(tex: np.ndarray, levels: int) -> list[np.ndarray]:
    out = [tex]
    for _ in range(levels - 1):
        out.append(_box_down(out[-1]))
    return out


# ------------------------------------------------------------------------------------------------
# Conditions
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Condition:
    name: str
    ambient: float  # scene illumination (day = 1)
    contrast: float = 1.0  # albedo contrast around its mean
    sky: float = 0.95
    lamps: float = 0.0  # street lamp and window emission gain
    headlights: float = 0.0
    fog_m: float = 0.0  # visibility scale (0 = clear)
    frame_noise_dn: float = 1.5  # APS read noise
    streaks: float = 0.0  # rain streak density in frames
    shot_noise_hz: float = 0.001  # DVS shot noise (grows in the dark)
    cutoff_hz: float = 300.0  # DVS photoreceptor bandwidth at full scale (falls with the scene's light)
    lit_above: float = 0.0  # windows with a lower emission (0.4–1) are dark


CONDITIONS: dict[str, Condition] = {
    "day": Condition("day", ambient=1.0),
    "dusk": Condition("dusk", ambient=0.35, contrast=0.8, sky=0.55, lamps=0.15, headlights=0.1, frame_noise_dn=3.0,
                      shot_noise_hz=0.5, cutoff_hz=200.0),
    # Night: unlit surfaces stay below ~3 DN, where v2e's lin-log response is flat, so the events come from
    # lamp pools, lit windows, signs and the headlight cone; shot noise and a narrower photoreceptor
    # bandwidth (DAVIS pixels are slow in the dark) add noise and smear edges. The headlight-lit road and
    # lit windows on black walls are high-contrast edges, so night gives more events than day here, where
    # MVSEC's night has ~4× fewer: darker nights (a 20–30 Hz cutoff, dimmer lamps) came closer to that but
    # made the quickstart's night queries unrecognisable even after training (README, "Limits of the world").
    "night": Condition("night", ambient=0.004, contrast=0.9, sky=0.03, lamps=0.08, headlights=0.15,
                       frame_noise_dn=6.0, shot_noise_hz=1.0, cutoff_hz=60.0, lit_above=0.75),
    "fog": Condition("fog", ambient=0.8, contrast=0.75, sky=0.8, fog_m=80.0, frame_noise_dn=2.0, shot_noise_hz=0.05),
    "rain": Condition("rain", ambient=0.55, contrast=0.65, sky=0.5, headlights=0.1, fog_m=120.0, frame_noise_dn=3.0,
                      streaks=0.002, shot_noise_hz=0.2, cutoff_hz=250.0),
}


# ------------------------------------------------------------------------------------------------
# Town and camera
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraModel:
    width: int = WIDTH
    height: int = HEIGHT
    hfov_deg: float = 70.0
    height_m: float = 1.45  # above the road
    pitch_deg: float = -2.0  # slightly down

    @cached_property
    def rays(self) -> np.ndarray:
        """Unit ray directions (3, H·W) in the camera's street frame before yaw: forward, left, up."""
        f = (self.width / 2) / np.tan(np.radians(self.hfov_deg) / 2)
        u = np.arange(self.width) + 0.5 - self.width / 2
        v = np.arange(self.height) + 0.5 - self.height / 2
        uu, vv = np.meshgrid(u, v)
        d = np.stack([np.full(uu.shape, f), -uu, -vv]).reshape(3, -1)
        pitch = np.radians(self.pitch_deg)
        rot = np.array([[np.cos(pitch), 0, -np.sin(pitch)], [0, 1, 0], [np.sin(pitch), 0, np.cos(pitch)]])
        d = rot @ d
        return (d / np.linalg.norm(d, axis=0)).astype(np.float32)


@dataclass
class Town:
    """Everything that makes the places: route, facades (both sides), road; a function of the seed."""

    seed: int
    approx_length_m: float = 1200.0
    half_width: float = 9.0
    camera: CameraModel = field(default_factory=CameraModel)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        self.route = make_route(self.seed, self.approx_length_m)
        length = self.route.length + 250.0  # the far end of the corridor looks past the loop's seam
        left, left_emit = facade_texture(length, rng, self.route.junction_s)
        right, right_emit = facade_texture(length, rng, self.route.junction_s)
        self._facade_albedo = Atlas(_mips(left, MIP_LEVELS) + _mips(right, MIP_LEVELS))
        self._facade_emission = Atlas(_mips(left_emit, MIP_LEVELS) + _mips(right_emit, MIP_LEVELS))
        self._road = Atlas(_mips(road_texture(length, self.half_width, rng, self.route.junction_s), MIP_LEVELS))

    # -- rendering ------------------------------------------------------------------------------------
    def render(self, s: float, lateral: float, yaw: float, cond: Condition, rng: np.random.Generator | None = None,
               lamp_phase: float = 0.0, camera: CameraModel | None = None) -> np.ndarray:
        """Linear intensity image in DN (float32, (H, W), not clipped) at arc length ``s``.

        ``camera`` replaces the town's DAVIS camera (e.g. RobotCar's Bumblebee: other size and field of view).
        """
        cam = camera or self.camera
        if render_kernel.HAVE_NUMBA:
            img = self._render_compiled(s, lateral, yaw, cond, lamp_phase, cam)
        else:
            img = self._render_numpy(s, lateral, yaw, cond, lamp_phase, cam)
        if cond.streaks > 0 and rng is not None:
            img = _rain_streaks(img, cond.streaks, rng)
        return img

    def _render_compiled(self, s: float, lateral: float, yaw: float, cond: Condition, lamp_phase: float,
                         cam: CameraModel) -> np.ndarray:
        """:meth:`_render_numpy` in one compiled pass over the pixels (evprep/synth/render_kernel.py)."""
        footprint_1m = 1.0 / ((cam.width / 2) / np.tan(np.radians(cam.hfov_deg) / 2))
        out = np.empty(cam.width * cam.height, np.float32)
        light = render_kernel.light_params(cond.sky, cond.ambient, cond.contrast, cond.headlights, cond.lamps,
                                           cond.lit_above, cond.fog_m)
        scene = (float(self.half_width), float(cam.height_m), float(footprint_1m), TEX_M, FACADE_H_M, MIP_LEVELS,
                 LAMP_SPACING_M, LAMP_HEIGHT_M, float(lamp_phase))
        render_kernel.render_pixels(cam.rays, (float(s), float(lateral), float(np.cos(yaw)), float(np.sin(yaw))),
                                    scene, light, self._facade_albedo.arrays, self._facade_emission.arrays,
                                    self._road.arrays, out)
        return out.reshape(cam.height, cam.width)

    def _render_numpy(self, s: float, lateral: float, yaw: float, cond: Condition, lamp_phase: float,
                      cam: CameraModel) -> np.ndarray:
        d = cam.rays
        footprint_1m = 1.0 / ((cam.width / 2) / np.tan(np.radians(cam.hfov_deg) / 2))
        cy, sy = np.cos(yaw), np.sin(yaw)
        fwd = cy * d[0] - sy * d[1]
        left = sy * d[0] + cy * d[1]
        up = d[2]
        h = cam.height_m
        big = np.float32(1e9)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_left = np.where(left > 1e-6, (self.half_width - lateral) / left, big)
            t_right = np.where(left < -1e-6, (self.half_width + lateral) / -left, big)
            t_ground = np.where(up < -1e-6, h / -up, big)
        t_wall = np.minimum(t_left, t_right)
        on_left = t_left <= t_right
        z_wall = h + t_wall * up
        along_wall = s + t_wall * fwd
        out = np.full(d.shape[1], cond.sky * 255.0 * max(cond.ambient, 0.02), np.float32)
        ground = (t_ground < t_wall) & (t_ground < 400)
        wall = ~ground & (t_wall < 400) & (z_wall >= 0) & (z_wall < FACADE_H_M)
        albedo = np.full(d.shape[1], np.nan, np.float32)
        emission = np.zeros(d.shape[1], np.float32)
        dist = np.where(ground, t_ground, t_wall)
        footprint = dist * footprint_1m / TEX_M
        level = np.clip(np.floor(np.log2(np.maximum(footprint, 1.0))), 0, MIP_LEVELS - 1).astype(np.int8)
        # One gather per surface: the pyramids of both facades are one atlas, levels 0–5 left, 6–11 right.
        idx = np.flatnonzero(wall)
        if len(idx):
            lv = level[idx].astype(np.int64) + np.where(on_left[idx], 0, MIP_LEVELS)
            inv_scale = 1.0 / (TEX_M * 2.0 ** level[idx])
            col = along_wall[idx] * inv_scale
            row = (FACADE_H_M - z_wall[idx]) * inv_scale
            albedo[idx] = self._facade_albedo.sample(lv, row, col)
            if cond.lamps > 0:  # emission (lit windows, lamps, signs) only shows where there is lamp light
                emission[idx] = self._facade_emission.sample(lv, row, col)
        idx = np.flatnonzero(ground)
        if len(idx):
            lv = level[idx].astype(np.int64)
            inv_scale = 1.0 / (TEX_M * 2.0 ** level[idx])
            y_hit = lateral + t_ground[idx] * left[idx]
            albedo[idx] = self._road.sample(lv, (self.half_width - y_hit) * inv_scale,
                                            (s + t_ground[idx] * fwd[idx]) * inv_scale)
        surface = ~np.isnan(albedo) & (albedo != SKY_ALBEDO) & (albedo >= 0)
        a = albedo[surface]
        a = 0.5 + (a - 0.5) * cond.contrast
        light = np.full(a.shape, cond.ambient, np.float32)
        if cond.headlights > 0:
            # Headlight cone: strong close ahead, falling with distance squared and off-axis angle.
            ahead = np.clip(fwd[surface], 0, 1) ** 8
            light += cond.headlights * ahead * np.clip(6.0 / np.maximum(dist[surface], 1.0), 0, 1.0) ** 2
        if cond.lamps > 0:
            # Pools of light under the street lamps (every LAMP_SPACING_M, LAMP_HEIGHT_M high): the
            # illuminance of a point source on the ground, h³ / (d² + h²)^1.5, from the nearest lamp.
            along = np.where(ground[surface], s + t_ground[surface] * fwd[surface], along_wall[surface])
            d = np.abs(np.mod(along + lamp_phase + LAMP_SPACING_M / 2, LAMP_SPACING_M) - LAMP_SPACING_M / 2)
            light += cond.lamps * (1.0 + (d / LAMP_HEIGHT_M) ** 2) ** -1.5
        val = a * light * 255.0
        if cond.lamps > 0:
            # Late at night only the brighter-lit windows are still on (the emission map is fixed per town).
            em = emission[surface]
            val += np.where(em >= cond.lit_above, em, 0.0) * cond.lamps * 255.0 * 1.5
        out[surface] = val
        if cond.fog_m > 0:
            fog_level = 255.0 * cond.sky * max(cond.ambient, 0.02)
            k = np.exp(-dist / cond.fog_m).astype(np.float32)
            k[dist >= 400] = 0.0
            out = out * k + fog_level * (1 - k)
        return out.reshape(cam.height, cam.width)


class Atlas:
    """Several textures (the levels of mip pyramids) in one flat array, sampled bilinearly in one gather."""

    def __init__(self, textures: list[np.ndarray]) -> None:
        self.rows = np.array([t.shape[0] for t in textures], np.int64)
        self.cols = np.array([t.shape[1] for t in textures], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.rows * self.cols)[:-1]]).astype(np.int64)
        # one spare texel so the +1 neighbours of the last texel stay inside the array
        self.flat = np.concatenate([t.ravel() for t in textures] + [np.zeros(1, np.float32)]).astype(np.float32)

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, offsets, flat): what the compiled renderer samples."""
        return self.rows, self.cols, self.offsets, self.flat

    def sample(self, tex: np.ndarray, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Bilinear sample of texture ``tex[i]`` at (row, col) in its texels; sky wherever a corner is sky."""
        rows, cols = self.rows[tex], self.cols[tex]
        r = np.clip(row - 0.5, 0, rows - 1.001)
        c = np.clip(col - 0.5, 0, cols - 1.001)
        r0, c0 = r.astype(np.int64), c.astype(np.int64)
        wr, wc = (r - r0).astype(np.float32), (c - c0).astype(np.float32)
        base = self.offsets[tex] + r0 * cols + c0
        t00, t01 = self.flat[base], self.flat[base + 1]
        t10, t11 = self.flat[base + cols], self.flat[base + cols + 1]
        top = t00 + (t01 - t00) * wc
        bot = t10 + (t11 - t10) * wc
        val = top + (bot - top) * wr
        sky = (t00 == SKY_ALBEDO) | (t01 == SKY_ALBEDO) | (t10 == SKY_ALBEDO) | (t11 == SKY_ALBEDO)
        return np.where(sky, SKY_ALBEDO, val)


def _rain_streaks(img: np.ndarray, density: float, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape
    n = int(density * h * w)
    ys, xs = rng.integers(0, h - 12, n), rng.integers(0, w, n)
    out = img.copy()
    for k in range(10):
        out[ys + k, xs] = out[ys + k, xs] * 0.7 + 255 * 0.3 * 0.4
    return out
