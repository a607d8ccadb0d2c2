"""The town's per-pixel rendering compiled (numba, the ``fast`` extra): one pass over the pixels instead of
about forty numpy passes (docs/quickstart.md, "Where the time went").

It computes :meth:`evprep.synth.world.Town.render` operation for operation, in the dtypes numpy uses there
(NEP 50: float64 where a numpy float64 scalar meets a float32 array, float32 where a Python float does), with
the same libm functions and no fast-math (no fused multiply-adds), so the images are the same bit for bit
(tests/evprep/synth/test_world.py checks every condition). One caveat: numpy computes ``exp`` (fog) with its
own SIMD code on AVX-512 processors, which may round the last bit differently from libm; on other
processors it calls libm, as this kernel does.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

try:  # pragma: no cover - which branch runs depends on the installation
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None
    HAVE_NUMBA = False

SKY_ALBEDO = -1.0  # world.SKY_ALBEDO (world imports this module, not the other way round)


def _jit(func: Callable[..., Any]) -> Callable[..., Any]:
    if not HAVE_NUMBA:
        return func
    return numba.njit(cache=True, nogil=True)(func)


def _inline(func: Callable[..., Any]) -> Callable[..., Any]:
    """Compiled into its caller: a call per pixel that passes arrays would count their references each time."""
    if not HAVE_NUMBA:
        return func
    return numba.njit(inline="always")(func)


@_inline
def _sample(rows: np.ndarray, cols: np.ndarray, offsets: np.ndarray, flat: np.ndarray, tex: int, row: float,
            col: float) -> np.float32:
    """world.Atlas.sample of texture ``tex`` (of the atlas rows, cols, offsets, flat) at one position."""
    n_rows, n_cols = rows[tex], cols[tex]
    r = min(max(row - 0.5, 0.0), n_rows - 1.001)
    c = min(max(col - 0.5, 0.0), n_cols - 1.001)
    r0, c0 = np.int64(r), np.int64(c)
    wr, wc = np.float32(r - r0), np.float32(c - c0)
    base = offsets[tex] + r0 * n_cols + c0
    t00, t01 = flat[base], flat[base + 1]
    t10, t11 = flat[base + n_cols], flat[base + n_cols + 1]
    if t00 == SKY_ALBEDO or t01 == SKY_ALBEDO or t10 == SKY_ALBEDO or t11 == SKY_ALBEDO:
        return np.float32(SKY_ALBEDO)
    top = t00 + (t01 - t00) * wc
    bot = t10 + (t11 - t10) * wc
    return top + (bot - top) * wr


@_inline
def _python_mod(a: float, b: float) -> float:
    """np.mod for b > 0: the remainder with the divisor's sign."""
    m = np.fmod(a, b)
    if m < 0.0:
        m += b
    return m


def light_params(sky: float, ambient: float, contrast: float, headlights: float, lamps: float, lit_above: float,
                 fog_m: float) -> tuple:
    """A condition's numbers in the dtypes that numpy's expressions in ``Town.render`` give them."""
    sky_value = np.float32(sky * 255.0 * max(ambient, 0.02))
    fog_level = np.float32(255.0 * sky * max(ambient, 0.02))
    return (sky_value, np.float32(ambient), np.float32(contrast), float(headlights), float(lamps), np.float32(lamps),
            np.float32(lit_above), float(fog_m), fog_level)


@_jit
def render_pixels(rays: np.ndarray, pose: tuple, scene: tuple, light: tuple, albedo_atlas: tuple,
                  emission_atlas: tuple, road_atlas: tuple, out: np.ndarray) -> None:
    """Fill ``out`` (float32, H·W) with each ray's linear intensity: ``Town.render`` before the rain streaks.

    ``pose`` = (s, lateral, cos yaw, sin yaw), ``scene`` = (half_width, camera height, footprint at 1 m,
    texel size, facade height, mip levels, lamp spacing, lamp height, lamp phase), ``light`` =
    :func:`light_params`; each atlas = (rows, cols, offsets, flat) of world.Atlas."""
    s, lateral, cy, sy = pose
    half_width, height_m, footprint_1m, tex_m, facade_h_m, mips, spacing, lamp_height, lamp_phase = scene
    sky_value, ambient, contrast, headlights, lamps, lamps32, lit_above, fog_m, fog_level = light
    fa_rows, fa_cols, fa_off, fa_flat = albedo_atlas
    fe_rows, fe_cols, fe_off, fe_flat = emission_atlas
    rd_rows, rd_cols, rd_off, rd_flat = road_atlas
    big, up_limit, h32, half = 1e9, np.float32(-1e-6), np.float32(height_m), np.float32(0.5)  # f32(1e9) == 1e9
    for i in range(rays.shape[1]):
        d0, d1, up = rays[0, i], rays[1, i], rays[2, i]
        fwd = cy * np.float64(d0) - sy * np.float64(d1)
        left = sy * np.float64(d0) + cy * np.float64(d1)
        t_left = (half_width - lateral) / left if left > 1e-6 else big
        t_right = (half_width + lateral) / -left if left < -1e-6 else big
        t_ground = h32 / -up if up < up_limit else np.float32(big)
        t_wall = min(t_left, t_right)
        z_wall = height_m + t_wall * np.float64(up)
        ground = np.float64(t_ground) < t_wall and t_ground < 400
        wall = (not ground) and t_wall < 400 and z_wall >= 0 and z_wall < facade_h_m
        dist = np.float64(t_ground) if ground else t_wall
        value = sky_value
        if ground or wall:
            level = min(max(math.floor(math.log2(max(dist * footprint_1m / tex_m, 1.0))), 0), mips - 1)
            inv_scale = 1.0 / (tex_m * 2.0 ** level)
            emission = np.float32(0.0)
            if wall:
                along = s + t_wall * fwd
                tex = level + (0 if t_left <= t_right else mips)
                row, col = (facade_h_m - z_wall) * inv_scale, along * inv_scale
                albedo = _sample(fa_rows, fa_cols, fa_off, fa_flat, tex, row, col)
                if lamps > 0:
                    emission = _sample(fe_rows, fe_cols, fe_off, fe_flat, tex, row, col)
            else:
                along = s + np.float64(t_ground) * fwd
                y_hit = lateral + np.float64(t_ground) * left
                albedo = _sample(rd_rows, rd_cols, rd_off, rd_flat, level, (half_width - y_hit) * inv_scale,
                                 along * inv_scale)
            if albedo != SKY_ALBEDO and albedo >= 0:  # else above the roof line: sky
                lux = ambient
                if headlights > 0:
                    near = min(max(6.0 / max(dist, 1.0), 0.0), 1.0)
                    ahead = math.pow(min(max(fwd, 0.0), 1.0), 8.0)
                    lux = np.float32(np.float64(lux) + headlights * ahead * (near * near))
                if lamps > 0:
                    q = abs(_python_mod(along + lamp_phase + spacing / 2, spacing) - spacing / 2) / lamp_height
                    lux = np.float32(np.float64(lux) + lamps * math.pow(1.0 + q * q, -1.5))
                value = (half + (albedo - half) * contrast) * lux * np.float32(255.0)
                if lamps > 0 and emission >= lit_above:
                    value += emission * lamps32 * np.float32(255.0) * np.float32(1.5)
        if fog_m > 0:
            k = np.float32(math.exp(-dist / fog_m)) if dist < 400 else np.float32(0.0)
            value = value * k + fog_level * (np.float32(1.0) - k)
        out[i] = value
