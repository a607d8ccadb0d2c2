"""Optional compiled kernels (numba) for the emulator's per-frame work; numpy does the same without them.

Two loops replace about thirty numpy passes per frame:

* :func:`pixel_pass` — one pass over the pixels: the low-pass update, the leak decrement, the difference
  D = P − B and the crossing counts ⌊D/θ⌋ by floor division, collecting the ON and the OFF pixels in
  raster order. The arithmetic is the numpy path's, operation for operation, in the same dtypes (no
  fast-math, so no contraction into fused multiply-adds), and gives the same state bit for bit.
* :func:`grid_events` — the refractory thinning in closed form, v2e's global sub-step grid and the
  crediting of the kept events, writing the events directly into their sub-step's block with an
  inside-out Fisher–Yates shuffle: a uniformly random order inside each sub-step, as v2e's per-sub-step
  ``randperm``, in O(events) without a sort. The order comes from an inline splitmix64 stream seeded per
  frame from the emulator's order stream, so it is reproducible but not the numpy path's order.

``numba`` is an optional dependency (``pip install event-vpr-toolkit[fast]``); without it
:data:`HAVE_NUMBA` is False and the emulator uses numpy.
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


def _jit(func: Callable[..., Any]) -> Callable[..., Any]:
    if not HAVE_NUMBA:
        return func
    return numba.njit(cache=True, nogil=True)(func)


@_jit
def floor_divide(a: float, b: float) -> float:
    """numpy's (and torch's) float floor division for a ≥ 0, b > 0: fmod first, then round the quotient."""
    mod = np.fmod(a, b)
    div = (a - mod) / b
    if div == 0.0:
        return 0.0
    floordiv = math.floor(div)
    if div - floordiv > 0.5:
        floordiv += 1.0
    return floordiv


@_jit
def crossing_count(a: float, b: float) -> int:
    """⌊a/b⌋ exactly as :func:`floor_divide`, with the slow fmod only where the rounded quotient is integral.

    Floor division gives ⌊a/b⌋ of the exact quotient. Rounding is monotone and integers are representable,
    so a rounded quotient that is not an integer lies strictly between the same two integers as the exact
    one; only an integral rounded quotient can be off by one.
    """
    q = a / b
    f = math.floor(q)
    if q != f:
        return int(f)
    return int(floor_divide(a, b))


@_jit
def pixel_pass(
    dn: np.ndarray, brightness: np.ndarray, intensity: np.ndarray, photoreceptor: np.ndarray, memorised: np.ndarray,
    dt_over_tau: float, leak_scale: np.ndarray, jitter: np.ndarray, leak: np.ndarray, theta_leak: np.ndarray,
    theta_on: np.ndarray, theta_off: np.ndarray,
    on_pix: np.ndarray, on_count: np.ndarray, off_pix: np.ndarray, off_count: np.ndarray,
) -> tuple[int, int, float, int]:
    """Low-pass, leak, difference and counts for every pixel (float64 state, float32 lin-log input).

    With a uint8 frame ``dn`` (flat), ``brightness`` and ``intensity`` are its 256-entry look-up tables and
    are read per pixel here (no full-frame maps); with ``dn`` empty they are the per-pixel maps.
    The leak decrement Δt·(mᵢ·R)·(1 − j·ζᵢ)·θ⁺ is computed in float32 in the numpy path's order, from
    ``leak_scale`` (mᵢ; empty without leak), ``jitter`` (ζᵢ; empty without jitter), ``leak`` = float32
    [R, j, Δt] and ``theta_leak`` (θ⁺ as float32, one value or one per pixel). ``theta_on/off`` hold one
    value (uniform, the double scalar) or one per pixel (float32 values as float64). Fills the ON and OFF
    pixel lists and returns (number of ON pixels, number of OFF pixels, largest ε before clamping, largest
    count).
    """
    n = photoreceptor.shape[0]
    lookup = dn.shape[0] > 0
    has_leak = leak_scale.shape[0] > 0
    has_jitter = jitter.shape[0] > 0
    per_pixel_leak = theta_leak.shape[0] > 1
    one = np.float32(1.0)
    per_pixel_on = theta_on.shape[0] > 1
    per_pixel_off = theta_off.shape[0] > 1
    n_on = 0
    n_off = 0
    eps_max = 0.0
    count_max = 0
    for i in range(n):
        j = dn[i] if lookup else i
        eps = intensity[j] * dt_over_tau
        if eps > eps_max:
            eps_max = eps
        if eps > 1.0:
            eps = 1.0
        p = (1.0 - eps) * photoreceptor[i] + eps * np.float64(brightness[j])
        photoreceptor[i] = p
        b = memorised[i]
        if has_leak:
            rate = leak_scale[i] * leak[0]
            if has_jitter:
                rate = rate * (one - leak[1] * jitter[i])
            decrement = leak[2] * rate * (theta_leak[i] if per_pixel_leak else theta_leak[0])
            b = b - np.float64(decrement)
            memorised[i] = b
        d = p - b
        th_on = theta_on[i] if per_pixel_on else theta_on[0]
        th_off = theta_off[i] if per_pixel_off else theta_off[0]
        if d >= th_on:
            c = crossing_count(d, th_on)
            on_pix[n_on] = i
            on_count[n_on] = c
            n_on += 1
            count_max = max(count_max, c)
        elif -d >= th_off:
            c = crossing_count(-d, th_off)
            off_pix[n_off] = i
            off_count[n_off] = c
            n_off += 1
            count_max = max(count_max, c)
    return n_on, n_off, eps_max, count_max


@_jit
def _first_exceeding(limit: float, step: float) -> int:
    """Smallest integer m with m·step > limit, on the float predicate itself (as pixel.first_exceeding)."""
    m = int(math.floor(limit / step)) + 1
    if (m - 1) * step > limit:
        m -= 1
    if m * step <= limit:
        m += 1
    return m


@_jit
def _kept_events(
    pix: np.ndarray, counts: np.ndarray, n: int, last_event_us: np.ndarray, refractory_us: float,
    step_us: float, t_prev_rel: float, first: np.ndarray, kept: np.ndarray,
) -> tuple[int, int]:
    """Refractory thinning of one polarity's pixels: first kept sub-step and number kept, per pixel."""
    total = 0
    stride = 1
    if refractory_us > step_us:
        stride = _first_exceeding(refractory_us, step_us)
    for k in range(n):
        i = pix[k]
        c = counts[k]
        if refractory_us > step_us:
            m1 = max(_first_exceeding(last_event_us[i] + refractory_us - t_prev_rel, step_us), 1)
            kk = (c - m1) // stride + 1 if m1 <= c else 0
            if kk > 0:
                last_event_us[i] = t_prev_rel + (m1 + (kk - 1) * stride) * step_us
        else:
            m1 = 1
            kk = c
            if refractory_us > 0:
                last_event_us[i] = t_prev_rel + c * step_us
        first[k] = m1
        kept[k] = kk
        total += kk
    return total, stride


@_jit
def grid_events(
    on_pix: np.ndarray, on_count: np.ndarray, n_on: int, off_pix: np.ndarray, off_count: np.ndarray,
    n_off: int, substeps: int, times: np.ndarray, last_event_us: np.ndarray, refractory_us: float,
    step_us: float, t_prev_rel: float, memorised: np.ndarray, theta_on: np.ndarray, theta_off: np.ndarray,
    width: int, seed: int, first_on: np.ndarray, kept_on: np.ndarray, first_off: np.ndarray,
    kept_off: np.ndarray, shot_on: np.ndarray, shot_off: np.ndarray, t_frame: int, photoreceptor: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, int]:
    """Events of one frame on the global sub-step grid, each sub-step's block in random order.

    ``theta_on/off`` are the float32 thresholds (one value or one per pixel) for the credit B += n̂·θ.
    ``first_*``/``kept_*`` are scratch buffers (one entry per pixel at least), reused from frame to frame
    so that no fresh memory is touched per frame but the events themselves. The shot-noise pixels
    ``shot_on``/``shot_off`` (raster order) are appended at ``t_frame`` (ON block, then OFF block) and
    their memorised brightness is reset to ``photoreceptor`` after the credit.
    Returns (x, y, t, p, ON events kept, OFF events kept).
    """
    total_on, stride = _kept_events(on_pix, on_count, n_on, last_event_us, refractory_us, step_us, t_prev_rel,
                                    first_on, kept_on)
    total_off, _ = _kept_events(off_pix, off_count, n_off, last_event_us, refractory_us, step_us, t_prev_rel,
                                first_off, kept_off)
    # Block boundaries. A pixel adds one event to sub-steps first, first + q, …: a +1/−1 pair in a
    # difference array whose running sums go in steps of q gives every block's size in O(pixels + M).
    size = np.zeros(substeps + stride + 1, np.int64)
    _mark_substeps(first_on, kept_on, n_on, stride, size)
    _mark_substeps(first_off, kept_off, n_off, stride, size)
    start = np.zeros(substeps + 2, np.int64)
    for m in range(1, substeps + 1):
        if m > stride:
            size[m] += size[m - stride]
        start[m + 1] = start[m] + size[m]
    total = total_on + total_off
    size_all = total + shot_on.shape[0] + shot_off.shape[0]
    x = np.empty(size_all, np.uint16)
    y = np.empty(size_all, np.uint16)
    t = np.empty(size_all, np.int64)
    p = np.empty(size_all, np.uint8)
    fill = np.zeros(substeps + 1, np.int64)
    state = np.uint64(seed)
    state = _shuffle_in(on_pix, first_on, kept_on, n_on, stride, 1, width, start, fill, x, y, p, state)
    state = _shuffle_in(off_pix, first_off, kept_off, n_off, stride, 0, width, start, fill, x, y, p, state)
    for m in range(1, substeps + 1):
        t[start[m]: start[m + 1]] = times[m]
    _credit(on_pix, kept_on, n_on, memorised, theta_on, 1.0)
    _credit(off_pix, kept_off, n_off, memorised, theta_off, -1.0)
    e = total
    for polarity in (1, 0):
        shot = shot_on if polarity == 1 else shot_off
        for k in range(shot.shape[0]):
            i = shot[k]
            x[e] = i % width
            y[e] = i // width
            t[e] = t_frame
            p[e] = polarity
            memorised[i] = photoreceptor[i]
            e += 1
    return x, y, t, p, total_on, total_off


@_jit
def _mark_substeps(first: np.ndarray, kept: np.ndarray, n: int, stride: int, size: np.ndarray) -> None:
    """+1 at each pixel's first kept sub-step and −1 one stride after its last one."""
    for k in range(n):
        if kept[k] > 0:
            size[first[k]] += 1
            size[first[k] + kept[k] * stride] -= 1


@_jit
def _shuffle_in(
    pix: np.ndarray, first: np.ndarray, kept: np.ndarray, n: int, stride: int, polarity: int, width: int,
    start: np.ndarray, fill: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray, state: np.uint64,
) -> np.uint64:
    """Puts each kept event into its sub-step's block by an inside-out Fisher–Yates step.

    Inserting in raster order (ON pixels, then OFF pixels) and swapping each new element with a uniformly
    chosen one of the block so far gives a uniform permutation of v2e's pre-shuffle block order.
    """
    for k in range(n):
        row = pix[k] // width
        col = pix[k] - row * width
        for j in range(kept[k]):
            m = first[k] + j * stride
            pos = fill[m]
            state, u = _uniform(state)
            new = start[m] + pos
            old = start[m] + int(u * (pos + 1))
            x[new] = x[old]
            y[new] = y[old]
            p[new] = p[old]
            x[old] = col
            y[old] = row
            p[old] = polarity
            fill[m] = pos + 1
    return state


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


@_jit
def _uniform(state: np.uint64) -> tuple[np.uint64, float]:
    """splitmix64: the next state and a uniform double in [0, 1) from its top 53 bits.

    Inline and about 4 ns, where numba's ``np.random.random`` costs ~100 ns a call (thread-local state).
    """
    state = state + _GOLDEN
    z = state
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    z = z ^ (z >> np.uint64(31))
    return state, np.float64(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@_jit
def _credit(pix: np.ndarray, kept: np.ndarray, n: int, memorised: np.ndarray, theta: np.ndarray,
            sign: float) -> None:
    """B ± float32(n̂)·θ (a float32 product, as torch's int32 × threshold), for the pixels that fired."""
    per_pixel = theta.shape[0] > 1
    for k in range(n):
        if kept[k] == 0:
            continue
        i = pix[k]
        th = theta[i] if per_pixel else theta[0]
        credit = np.float32(kept[k]) * th
        if sign > 0:
            memorised[i] = memorised[i] + np.float64(credit)
        else:
            memorised[i] = memorised[i] - np.float64(credit)
