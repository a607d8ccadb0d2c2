"""The DVS pixel model of v2e (specs/v2e-model.md §1), vectorised with numpy, one frame at a time.

Per frame the model is: lin-log brightness → intensity-dependent first-order low-pass (the photoreceptor)
→ optional photoreceptor noise → leak (the memorised brightness drifts down) → threshold crossings counted
against per-pixel thresholds → events on v2e's global sub-step grid, thinned by the refractory period →
the memorised brightness credited with the kept events → shot noise.

v2e loops over the M sub-steps of a frame in Python. Here every quantity is computed in closed form per
pixel: a pixel with ``n`` crossings fires at sub-steps ``m1, m1 + q, m1 + 2q, …`` (``m1`` from its last event
time, ``q = ⌊R/s⌋ + 1`` from the refractory period), so the events are produced by ``np.repeat`` of the pixel
indices, their sub-step indices by arithmetic, and v2e's "random order within a sub-step" by one sort on
(sub-step, random key). The cost is O(pixels + events) per frame whatever M is.

Deliberate differences from v2e (documented in docs/emulator.md):

* Times are integer µs: sub-step ``m`` of a frame interval (t0, t1] is at ``t0 + ⌊m·(t1 − t0)/M⌋``, so the
  last sub-step is exactly t1; v2e uses float32 seconds.
* The first frame defines the previous time (v2e starts ``t_previous`` at 0, a quirk that only matters when
  the input does not start at t = 0).
* The photoreceptor-noise gain uses the exact variance ratio of the first-order IIR instead of v2e's
  Monte-Carlo estimate, and its ε is clamped to 1 (v2e leaves it unclamped, which diverges for ε > 2).
* Shot noise is drawn by thinning when it is rare (the same per-pixel Bernoulli probabilities as v2e, but
  without one uniform number per pixel per frame).

Numerics follow v2e's (torch) dtypes exactly, so that the noise-free model gives v2e's events one for one:
v2e turns each frame into a float64 tensor, so the intensity factor (I + 20)/275 is float64 and promotes
the low-passed photoreceptor state, the memorised brightness and their difference to float64; the lin-log
value is float32 (v2e rounds it to 8 decimals in float64, then casts). With the low-pass off (cutoff 0)
v2e passes the float32 lin-log frame through, and the whole state stays float32. Crossings are counted
by floor division (``np.floor_divide``, the fmod-based rule torch's ``rounding_mode="floor"`` uses, not
``floor(D/θ)``), a uniform threshold is the double scalar in that division, and the credit n·θ is a
float32 product, as torch computes int32 × threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from evprep.emulator import kernels
from evprep.emulator.params import (
    LINLOG_THRESHOLD_DN,
    MIN_THRESHOLD,
    PHOTORECEPTOR_INTENSITY_OFFSET_DN,
    PHOTORECEPTOR_INTENSITY_SCALE_DN,
    SHOT_NOISE_INTEN_FACTOR,
    DvsParams,
)
from evprep.events import EventChunk

_LINLOG_SLOPE = math.log(LINLOG_THRESHOLD_DN) / LINLOG_THRESHOLD_DN
#: Shot noise is drawn sparsely (thinning) when its largest per-pixel probability is below this.
_SPARSE_SHOT_LIMIT = 0.05
#: Photoreceptor-noise fit (Graca & Delbruck 2021, as used by v2e): log10(θ / v_n) as a cubic in x.
_PRNOISE_FIT = (-0.0026, -0.036, -0.1949, 0.321)
_PRNOISE_THRESHOLD_SAMPLES = 300
BACKENDS = ("auto", "numpy", "numba")


def resolve_backend(backend: str) -> str:
    """``"auto"`` → ``"numba"`` when numba is installed, else ``"numpy"``; an explicit choice is checked."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "auto":
        return "numba" if kernels.HAVE_NUMBA else "numpy"
    if backend == "numba" and not kernels.HAVE_NUMBA:
        raise ValueError("backend 'numba' needs the numba package (pip install event-vpr-toolkit[fast])")
    return backend


def lin_log(intensity: np.ndarray | float) -> np.ndarray:
    """v2e's lin-log map: linear below 20 DN, ln above, rounded to 8 decimals (float64), then float32."""
    x = np.asarray(intensity, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        logged = np.log(np.maximum(x, LINLOG_THRESHOLD_DN))
    out = np.where(x <= LINLOG_THRESHOLD_DN, x * _LINLOG_SLOPE, logged)
    return (np.round(out * 1e8) / 1e8).astype(np.float32)


def inverse_lin_log(value: np.ndarray) -> np.ndarray:
    """DN whose lin-log is ``value`` (used to feed log-domain interpolated frames to the emulator)."""
    v = np.asarray(value, dtype=np.float64)
    return np.where(v <= math.log(LINLOG_THRESHOLD_DN), v / _LINLOG_SLOPE, np.exp(v)).astype(np.float32)


_DN = np.arange(256, dtype=np.float64)
#: For uint8 frames both per-pixel inputs of the model are table look-ups (exactly the computed values).
_LINLOG_LUT = lin_log(_DN)
#: (I + 20)/275 in float64, as v2e computes it on its float64 frame tensor.
_INTENSITY_LUT = (_DN + PHOTORECEPTOR_INTENSITY_OFFSET_DN) / PHOTORECEPTOR_INTENSITY_SCALE_DN


_NO_DN = np.empty(0, np.uint8)
_NO_PIX = np.empty(0, np.int64)


class _Uint8Intensity:
    """(I + 20)/275 of a flat uint8 frame, looked up only where needed (its minimum, a few pixels)."""

    table = _INTENSITY_LUT

    def __init__(self, dn: np.ndarray) -> None:
        self.dn = dn

    def min(self) -> float:
        return float(self.table[int(self.dn.min())])

    def __getitem__(self, index: np.ndarray) -> np.ndarray:
        return np.take(self.table, self.dn[index])

    def __array__(self, dtype: np.dtype | None = None, copy: bool | None = None) -> np.ndarray:
        return np.take(self.table, self.dn).astype(dtype or np.float64, copy=False)


@dataclass
class EmulatorStats:
    """Counters of one emulator run (they go into the recording's counts and the CLI summary)."""

    frames: int = 0
    on_events: int = 0
    off_events: int = 0
    shot_on_events: int = 0
    shot_off_events: int = 0
    refractory_suppressed: int = 0
    max_substeps: int = 0
    frames_lowpass_eps_over_0_3: int = 0
    frames_count_over_100: int = 0
    frames_shot_probability_over_1: int = 0

    def to_dict(self) -> dict[str, int]:
        return {f.name: int(getattr(self, f.name)) for f in fields(self)}

    @property
    def total_events(self) -> int:
        return self.on_events + self.off_events + self.shot_on_events + self.shot_off_events


class DvsEmulator:
    """A streaming DVS emulator: feed grey frames (uint8 or float DN, H×W) with absolute µs times.

    ``step(frame, t_us)`` returns the events of the interval since the previous frame as an
    :class:`~evprep.events.EventChunk` (absolute µs, p 1 = ON, time-ordered). The first frame only
    initialises the state and returns no events. The same seed, input and backend give the same events.

    ``backend``: ``"numpy"``, ``"numba"`` (compiled kernels, needs the optional ``numba`` package) or
    ``"auto"`` (numba when it is installed). Both give the same event set and the same state bit for bit;
    only the (random) order of the events within one sub-step differs between them.
    """

    def __init__(self, params: DvsParams, width: int, height: int, seed: int = 0, backend: str = "auto") -> None:
        if width <= 0 or height <= 0:
            raise ValueError(f"sensor size must be positive, got {width}x{height}")
        self.params = params
        self.width = int(width)
        self.height = int(height)
        self.seed = int(seed)
        self.backend = resolve_backend(backend)
        self.stats = EmulatorStats()
        # Two streams: the model's random draws (thresholds, leak, noise) and the event-order tie-breaks, so
        # that an implementation with another ordering scheme can reproduce the model's draws exactly.
        model_seq, order_seq = np.random.SeedSequence(self.seed).spawn(2)
        self._rng = np.random.default_rng(model_seq)
        self._order_rng = np.random.default_rng(order_seq)
        self._n = self.width * self.height
        self._t_prev: int | None = None
        self._origin = 0
        self._lp_tau_s = 1.0 / (2.0 * math.pi * params.cutoff_hz) if params.cutoff_hz > 0 else 0.0
        # v2e's state dtype: float64 once the float64 intensity factor enters the low-pass, else float32.
        self._dtype = np.dtype(np.float64 if params.cutoff_hz > 0 else np.float32)
        self._photoreceptor: np.ndarray = np.empty(0, self._dtype)
        self._memorised: np.ndarray = np.empty(0, self._dtype)
        self._noise: np.ndarray | None = None
        self._x_prev: np.ndarray = np.empty(0, self._dtype)
        self._last_event_us: np.ndarray = np.empty(0, np.float64)
        # Thresholds as they enter the crossing test and the division (a uniform one is a double scalar in
        # v2e; with the state in float32 torch casts it to float32) ...
        self._theta_on_cmp: np.ndarray | np.floating = self._dtype.type(params.pos_thres)
        self._theta_off_cmp: np.ndarray | np.floating = self._dtype.type(params.neg_thres)
        self._neg_theta_off_cmp: np.ndarray | np.floating = -self._theta_off_cmp
        # ... and as they enter the float32 products n·θ and the leak.
        self._theta_on: np.ndarray | np.float32 = np.float32(params.pos_thres)
        self._theta_off: np.ndarray | np.float32 = np.float32(params.neg_thres)
        self._rho_on: np.ndarray | np.float32 = np.float32(1.0)
        self._rho_off: np.ndarray | np.float32 = np.float32(1.0)
        self._rho_sum_max = 2.0
        self._leak_scale: np.ndarray = np.empty(0, np.float32)
        self._noise_amplitude = 0.0
        self._jitter_pool: np.ndarray = np.empty(0, np.float32)
        self._xy_tables: tuple[np.ndarray, np.ndarray] | None = None
        self._kernel_buffers: tuple[np.ndarray, ...] | None = None
        self._kernel_theta_cmp: tuple[np.ndarray, np.ndarray] = (np.empty(0), np.empty(0))
        self._kernel_theta: tuple[np.ndarray, np.ndarray] = (np.empty(0, np.float32), np.empty(0, np.float32))

    # -- state ----------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self._t_prev is not None

    @property
    def thresholds(self) -> tuple[np.ndarray, np.ndarray]:
        """The frozen per-pixel ON and OFF thresholds as (H, W) float32 arrays (after the first frame)."""
        shape = (self.height, self.width)
        return (np.broadcast_to(self._theta_on, (self._n,)).reshape(shape),
                np.broadcast_to(self._theta_off, (self._n,)).reshape(shape))

    @property
    def memorised_brightness(self) -> np.ndarray:
        return self._memorised.reshape(self.height, self.width)

    @property
    def photoreceptor(self) -> np.ndarray:
        return self._photoreceptor.reshape(self.height, self.width)

    @property
    def uses_compiled_kernels(self) -> bool:
        """Whether frames go through the numba kernels (v2e timing, low-pass on, no photoreceptor noise)."""
        p = self.params
        return self.backend == "numba" and p.timing == "v2e" and p.cutoff_hz > 0 and not p.photoreceptor_noise

    # -- input conditioning ---------------------------------------------------------------------
    def _inputs(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lin-log brightness (flat float32) and the low-pass intensity factor (I + 20)/275 (flat float64)."""
        frame = np.asarray(frame)
        if frame.shape != (self.height, self.width):
            raise ValueError(f"frame must be ({self.height}, {self.width}) grey, got {frame.shape}")
        if frame.dtype == np.uint8:
            flat = frame.reshape(-1)
            return np.take(_LINLOG_LUT, flat), np.take(_INTENSITY_LUT, flat)
        # v2e makes a float64 tensor of the frame; float32 input converts exactly.
        dn = frame.astype(np.float64, copy=False).reshape(-1)
        if not np.isfinite(dn).all():
            raise ValueError("frame has non-finite values")
        intensity = (dn + PHOTORECEPTOR_INTENSITY_OFFSET_DN) / PHOTORECEPTOR_INTENSITY_SCALE_DN
        return lin_log(dn), intensity

    def _initialise(self, brightness: np.ndarray, t_us: int) -> None:
        p = self.params
        rng = self._rng
        self._photoreceptor = brightness.astype(self._dtype)
        self._memorised = self._photoreceptor.copy()
        self._x_prev = self._photoreceptor.copy()
        if p.sigma_thres > 0:
            on = rng.normal(p.pos_thres, p.sigma_thres, self._n)
            off = rng.normal(p.neg_thres, p.sigma_thres, self._n)
            self._theta_on = np.maximum(on, MIN_THRESHOLD).astype(np.float32)
            self._theta_off = np.maximum(off, MIN_THRESHOLD).astype(np.float32)
            self._theta_on_cmp, self._theta_off_cmp = self._theta_on, self._theta_off
        else:
            self._theta_on = np.float32(max(p.pos_thres, MIN_THRESHOLD))
            self._theta_off = np.float32(max(p.neg_thres, MIN_THRESHOLD))
            self._theta_on_cmp = self._dtype.type(max(p.pos_thres, MIN_THRESHOLD))
            self._theta_off_cmp = self._dtype.type(max(p.neg_thres, MIN_THRESHOLD))
        self._neg_theta_off_cmp = -self._theta_off_cmp
        # Low-threshold pixels are noisier: shot-noise prefactor nominal/actual threshold.
        self._rho_on = (np.float32(p.pos_thres) / self._theta_on).astype(np.float32)
        self._rho_off = (np.float32(p.neg_thres) / self._theta_off).astype(np.float32)
        self._rho_sum_max = float(np.max(self._rho_on.astype(np.float64) + self._rho_off))
        # Frozen log-normal spread of the leak rates.
        z = rng.standard_normal(self._n)
        self._leak_scale = (10.0 ** (p.noise_rate_cov_decades * z)).astype(np.float32)
        self._last_event_us = np.full(self._n, -p.refractory_period_s * 1e6, dtype=np.float64)
        if p.leak_rate_hz > 0 and p.leak_jitter_fraction > 0:
            # Fresh N(0,1) per pixel per frame is the costliest draw of the model (≈ 60 % of a frame) for a
            # 10 % jitter on a drift of ~1e-5 ln per frame; a window at a random offset into a frozen pool
            # gives exactly N(0,1) marginals at a fraction of the cost (see docs/emulator.md).
            pool = max(4 * self._n, min(16 * self._n, 1 << 22))
            self._jitter_pool = rng.standard_normal(pool, dtype=np.float32)
        if p.photoreceptor_noise:
            self._noise = np.zeros(self._n, np.float32)
            self._noise_amplitude = _photoreceptor_noise_amplitude(p, rng)
        self._origin = int(t_us)
        self._t_prev = int(t_us)

    # -- one frame ------------------------------------------------------------------------------
    def step(self, frame: np.ndarray, t_us: int) -> EventChunk:
        """Advance the model to the frame at ``t_us`` (absolute µs) and return the events since the last one."""
        t_us = int(t_us)
        frame = np.asarray(frame)
        if self.uses_compiled_kernels and self._t_prev is not None and frame.dtype == np.uint8:
            # The kernel reads the look-up tables per pixel: no full-frame lin-log or intensity maps.
            if frame.shape != (self.height, self.width):
                raise ValueError(f"frame must be ({self.height}, {self.width}) grey, got {frame.shape}")
            dn = frame.reshape(-1)
            brightness, intensity = _LINLOG_LUT, _Uint8Intensity(dn)
        else:
            dn = _NO_DN
            brightness, intensity = self._inputs(frame)
        if self._t_prev is None:
            self._initialise(brightness, t_us)
            self.stats.frames += 1
            return EventChunk.empty()
        if t_us <= self._t_prev:
            raise ValueError(f"frame time {t_us} µs is not after the previous frame ({self._t_prev} µs)")
        p = self.params
        t_prev = self._t_prev
        dt_us = t_us - t_prev
        dt_s = dt_us * 1e-6
        self.stats.frames += 1
        shot_noise = p.shot_noise_rate_hz > 0 and self._noise is None
        if self.uses_compiled_kernels:
            chunk = self._compiled_step(dn, brightness, intensity, t_prev, t_us, shot_noise)
        else:
            chunk = self._numpy_step(brightness, intensity, t_prev, dt_us, dt_s)
            # 10. Shot noise, stamped at the frame time, last in the frame.
            if shot_noise:
                shot = self._shot_chunk(*self._draw_shot_noise(intensity, dt_s), t_us)
                if len(shot):
                    chunk = EventChunk.concatenate([chunk, shot])
        self._t_prev = t_us
        return chunk

    def _numpy_step(self, brightness: np.ndarray, intensity: np.ndarray, t_prev: int, dt_us: int,
                    dt_s: float) -> EventChunk:
        """Steps 1–9 of the model with numpy (every configuration)."""
        x_new = self._update_photoreceptor(brightness, intensity, dt_s)
        self._apply_leak(dt_s)
        # 5.–6. Threshold crossings per pixel (ON and OFF exclude each other: D has one sign).
        diff = x_new - self._memorised
        pix, counts, polarity, n_on = self._crossings(diff)
        if len(counts) and int(counts.max()) > 100:
            self.stats.frames_count_over_100 += 1
        if self.params.timing == "esim":
            chunk, kept = self._esim_events(pix, counts, polarity, diff, x_new, t_prev, dt_us)
        else:
            chunk, kept = self._grid_events(pix, counts, polarity, t_prev, dt_us)
        self._x_prev = x_new
        # 9. Credit the kept events to the memorised brightness; the remainder stays in D.
        if len(pix):
            self._credit(pix[:n_on], kept[:n_on], pix[n_on:], kept[n_on:])
            self.stats.refractory_suppressed += int(counts.sum() - kept.sum())
        return chunk

    def _update_photoreceptor(self, brightness: np.ndarray, intensity: np.ndarray, dt_s: float) -> np.ndarray:
        """Steps 1–2: the intensity-dependent low-pass and the photoreceptor noise; returns P (+ N)."""
        p = self.params
        if p.cutoff_hz > 0:
            # ε = min(1, a·Δt/τ); P ← (1 − ε)·P + ε·L, in v2e's operation order (float64).
            eps = intensity * (dt_s / self._lp_tau_s)
            if float(eps.max()) > 0.3:
                self.stats.frames_lowpass_eps_over_0_3 += 1
            if float(eps.min()) >= 1.0:
                # ε = 1 everywhere: (1 − 1)·P + 1·L is exactly L (a 30 fps video at the 300 Hz default).
                self._photoreceptor = brightness.astype(np.float64)
            else:
                np.minimum(eps, 1.0, out=eps)
                keep = np.subtract(1.0, eps)
                keep *= self._photoreceptor
                eps *= brightness
                keep += eps
                self._photoreceptor = keep
        else:
            self._photoreceptor = brightness.copy()
        x_new = self._photoreceptor
        if self._noise is not None:
            # Low-passed white noise (float32 in v2e), added to the difference, never memorised.
            eps_n = min(dt_s / self._lp_tau_s, 1.0)
            gain = math.sqrt((2.0 - eps_n) / eps_n)
            white = self._rng.standard_normal(self._n, dtype=np.float32) * np.float32(gain * self._noise_amplitude)
            self._noise = np.float32(1.0 - eps_n) * self._noise + np.float32(eps_n) * white
            x_new = x_new + self._noise
        return x_new

    def _apply_leak(self, dt_s: float) -> None:
        """Step 4: the memorised brightness drifts down by one ON threshold every 1/rate seconds."""
        if self.params.leak_rate_hz > 0:
            self._memorised = self._memorised - self._leak_decrement(dt_s)

    def _leak_decrement(self, dt_s: float) -> np.ndarray:
        """Δt·R·mᵢ·(1 − j·ζ)·θ⁺ as a float32 array, computed in float32 as torch does."""
        p = self.params
        rate = self._leak_scale * np.float32(p.leak_rate_hz)
        if p.leak_jitter_fraction > 0:
            rate = rate * (np.float32(1.0) - np.float32(p.leak_jitter_fraction) * self._jitter_normals())
        return np.float32(dt_s) * rate * self._theta_on

    def _compiled_step(self, dn: np.ndarray, brightness: np.ndarray, intensity: np.ndarray | _Uint8Intensity,
                       t_prev: int, t_us: int, shot_noise: bool) -> EventChunk:
        """Steps 1–10 with the numba kernels (v2e timing, float64 state); the numpy path's state and events.

        Shot noise is drawn (from the same random stream, in the same order) before the events are written,
        so that its events go straight to the end of the frame's arrays instead of a concatenation.
        """
        p = self.params
        dt_us = t_us - t_prev
        dt_s = dt_us * 1e-6
        if self._kernel_buffers is None:
            self._kernel_buffers = tuple(np.empty(self._n, np.int64) for _ in range(8))
            self._kernel_theta_cmp = (np.atleast_1d(np.asarray(self._theta_on_cmp, np.float64)),
                                      np.atleast_1d(np.asarray(self._theta_off_cmp, np.float64)))
            self._kernel_theta = (np.atleast_1d(self._theta_on), np.atleast_1d(self._theta_off))
        on_pix, on_count, off_pix, off_count = self._kernel_buffers[:4]
        no_f32 = np.empty(0, np.float32)
        leak_scale, jitter = no_f32, no_f32
        if p.leak_rate_hz > 0:
            leak_scale = self._leak_scale
            jitter = self._jitter_normals() if p.leak_jitter_fraction > 0 else no_f32
        leak = np.array([p.leak_rate_hz, p.leak_jitter_fraction, dt_s], np.float32)
        n_on, n_off, eps_max, count_max = kernels.pixel_pass(
            dn, brightness, intensity.table if isinstance(intensity, _Uint8Intensity) else intensity,
            self._photoreceptor, self._memorised, dt_s / self._lp_tau_s, leak_scale, jitter, leak,
            self._kernel_theta[0], *self._kernel_theta_cmp, on_pix, on_count, off_pix, off_count)
        if eps_max > 0.3:
            self.stats.frames_lowpass_eps_over_0_3 += 1
        if count_max > 100:
            self.stats.frames_count_over_100 += 1
        shot_on, shot_off = self._draw_shot_noise(intensity, dt_s) if shot_noise else (_NO_PIX, _NO_PIX)
        if n_on + n_off == 0:
            return self._shot_chunk(shot_on, shot_off, t_us)
        substeps = max(count_max, 1)
        self.stats.max_substeps = max(self.stats.max_substeps, substeps)
        times = t_prev + (np.arange(substeps + 1, dtype=np.int64) * dt_us) // substeps
        seed = int(self._order_rng.integers(0, 2**63 - 1))
        x, y, t, pol, kept_on, kept_off = kernels.grid_events(
            on_pix, on_count, n_on, off_pix, off_count, n_off, substeps, times, self._last_event_us,
            p.refractory_period_s * 1e6, dt_us / substeps, float(t_prev - self._origin), self._memorised,
            *self._kernel_theta, self.width, seed, *self._kernel_buffers[4:], shot_on, shot_off, t_us,
            self._photoreceptor)
        self.stats.on_events += kept_on
        self.stats.off_events += kept_off
        crossings = int(on_count[:n_on].sum()) + int(off_count[:n_off].sum())
        self.stats.refractory_suppressed += crossings - kept_on - kept_off
        return EventChunk(x, y, t, pol)

    def _crossings(self, diff: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """Pixels with ⌊D/θ⁺⌋ ≥ 1 (ON, raster order), then ⌊−D/θ⁻⌋ ≥ 1 (OFF), with counts and polarity.

        ⌊D/θ⌋ ≥ 1 exactly when D ≥ θ, so a comparison finds the pixels and the floor division runs on them
        only. Returns (pixels, counts, polarity, number of ON pixels).
        """
        on_mask = diff >= self._theta_on_cmp
        off_mask = diff <= self._neg_theta_off_cmp
        on_idx = np.flatnonzero(on_mask)
        off_idx = np.flatnonzero(off_mask)
        th_on = self._theta_on_cmp[on_idx] if isinstance(self._theta_on_cmp, np.ndarray) else self._theta_on_cmp
        th_off = self._theta_off_cmp[off_idx] if isinstance(self._theta_off_cmp, np.ndarray) else self._theta_off_cmp
        n_on = crossing_counts(diff[on_idx], th_on)
        n_off = crossing_counts(-diff[off_idx], th_off)
        pix = np.concatenate([on_idx, off_idx])
        counts = np.concatenate([n_on, n_off])
        polarity = np.zeros(len(pix), np.uint8)
        polarity[: len(on_idx)] = 1
        return pix, counts, polarity, len(on_idx)

    def _credit(self, on_pix: np.ndarray, on_kept: np.ndarray, off_pix: np.ndarray, off_kept: np.ndarray) -> None:
        """Step 9: B += n̂⁺·θ⁺ − n̂⁻·θ⁻, each product in float32 as torch's int32 × threshold."""
        theta_on = self._theta_on[on_pix] if isinstance(self._theta_on, np.ndarray) else self._theta_on
        theta_off = self._theta_off[off_pix] if isinstance(self._theta_off, np.ndarray) else self._theta_off
        self._memorised[on_pix] += on_kept.astype(np.float32) * theta_on
        self._memorised[off_pix] -= off_kept.astype(np.float32) * theta_off
        self.stats.on_events += int(on_kept.sum())
        self.stats.off_events += int(off_kept.sum())

    def _jitter_normals(self) -> np.ndarray:
        offset = int(self._rng.integers(0, len(self._jitter_pool) - self._n + 1))
        return self._jitter_pool[offset: offset + self._n]

    # -- v2e timing: the global sub-step grid -----------------------------------------------------
    def _grid_events(
        self, pix: np.ndarray, counts: np.ndarray, polarity: np.ndarray, t_prev: int, dt_us: int
    ) -> tuple[EventChunk, np.ndarray]:
        if not len(pix):
            return EventChunk.empty(), counts
        substeps = max(int(counts.max()), 1)
        self.stats.max_substeps = max(self.stats.max_substeps, substeps)
        step_us = dt_us / substeps
        refractory_us = self.params.refractory_period_s * 1e6
        t_prev_rel = float(t_prev - self._origin)
        if refractory_us > step_us:
            # Kept sub-steps: the first m with t_prev + m·s − T > R (strict), then every q-th.
            stride = int(first_exceeding(np.array([float(refractory_us)]), step_us)[0])
            first = first_exceeding(self._last_event_us[pix] + refractory_us - t_prev_rel, step_us)
            np.maximum(first, 1, out=first)
            kept = np.where(first <= counts, (counts - first) // stride + 1, 0)
            fired = kept > 0
            last_m = first[fired] + (kept[fired] - 1) * stride
            self._last_event_us[pix[fired]] = t_prev_rel + last_m * step_us
        else:
            stride = 1
            first = np.ones(len(pix), np.int64)
            kept = counts
            if refractory_us > 0:
                # The test is only needed when R > s, but the memory always follows the last event, so that
                # the next frame's first sub-step is tested against it.
                self._last_event_us[pix] = t_prev_rel + counts * step_us
        total = int(kept.sum())
        if total == 0:
            return EventChunk.empty(), kept
        # One row per event: the index of its pixel's row, and its sub-step (first kept one plus j·stride).
        if total == len(pix) and int(kept.max()) == 1:  # one event per pixel (common at high frame rates)
            owner = np.arange(total)
            substep = first
        else:
            owner = np.repeat(np.arange(len(pix)), kept)
            starts = np.cumsum(kept) - kept
            substep = first[owner] + (np.arange(total, dtype=np.int64) - starts[owner]) * stride
        # v2e emits sub-step by sub-step, each block in a random order. A random permutation followed by a
        # stable (radix) sort on the sub-step gives exactly that: uniform order inside each block.
        order = self._order_rng.permutation(total)
        if substeps > 1:
            key = substep[order].astype(np.uint16 if substeps < 1 << 16 else np.int64)
            order = order[np.argsort(key, kind="stable")]
        owner = owner[order]
        ev_pix = pix[owner]
        # Sub-step times as a table (M + 1 values) instead of a division per event.
        times = t_prev + (np.arange(substeps + 1, dtype=np.int64) * dt_us) // substeps
        x_of, y_of = self._pixel_xy()
        return EventChunk(x_of[ev_pix], y_of[ev_pix], times[substep[order]], polarity[owner]), kept

    def _pixel_xy(self) -> tuple[np.ndarray, np.ndarray]:
        if self._xy_tables is None:
            flat = np.arange(self._n)
            self._xy_tables = ((flat % self.width).astype(np.uint16), (flat // self.width).astype(np.uint16))
        return self._xy_tables

    # -- ESIM timing: every crossing at its own linearly interpolated time ----------------------
    def _esim_events(
        self, pix: np.ndarray, counts: np.ndarray, polarity: np.ndarray, diff: np.ndarray, x_new: np.ndarray,
        t_prev: int, dt_us: int,
    ) -> tuple[EventChunk, np.ndarray]:
        if not len(pix):
            return EventChunk.empty(), counts
        sign = np.where(polarity == 1, 1.0, -1.0)
        theta_all_on = np.broadcast_to(self._theta_on, (self._n,))
        theta_all_off = np.broadcast_to(self._theta_off, (self._n,))
        theta = np.where(polarity == 1, theta_all_on[pix], theta_all_off[pix]).astype(np.float64)
        # Signed distances (in the event's direction) from the reference to the start and the end of the frame.
        start = sign * (self._x_prev[pix].astype(np.float64) - (x_new[pix] - diff[pix]).astype(np.float64))
        travel = sign * (x_new[pix].astype(np.float64) - self._x_prev[pix].astype(np.float64))
        moving = travel > 0
        # Crossing j (1-based) is at fraction (j·θ − start)/travel; crossings already passed at the start
        # (leak drift, suppressed change) are at the start; without motion towards them, at the end.
        safe_travel = np.where(moving, travel, 1.0)
        passed = np.where(moving, np.clip(np.floor(start / theta), 0, counts), counts).astype(np.int64)
        first_frac = np.where(moving, ((passed + 1) * theta - start) / safe_travel, 1.0)
        step_frac = np.where(moving, theta / safe_travel, 0.0)
        at_start = np.where(moving, passed, counts)
        at_start_time = np.where(moving, 0.0, 1.0)  # the crossings of a pixel not moving towards them: at the end
        rest = counts - at_start
        refractory_us = self.params.refractory_period_s * 1e6
        t_prev_rel = float(t_prev - self._origin)
        last = self._last_event_us[pix].copy()
        # Group A: the crossings stacked at one time (at most one survives a refractory period > 0).
        a_time = t_prev_rel + at_start_time * dt_us
        a_kept = at_start
        if refractory_us > 0:
            a_kept = ((at_start > 0) & (a_time - last > refractory_us)).astype(np.int64)
        last = np.where(a_kept > 0, a_time, last)
        # Group B: an arithmetic progression of crossing times; the refractory rule keeps every q-th.
        b_first = t_prev_rel + np.minimum(first_frac, 1.0) * dt_us
        b_step = step_frac * dt_us
        if refractory_us > 0:
            with np.errstate(divide="ignore", invalid="ignore"):
                skip = np.where(b_step > 0, np.floor((last + refractory_us - b_first) / b_step) + 1, 0)
                stride = np.where(b_step > 0, np.floor(refractory_us / b_step) + 1, 1)
            skip = np.maximum(skip, 0).astype(np.int64)
            stride = stride.astype(np.int64)
            # A zero step (cannot happen for moving pixels) would make all crossings simultaneous.
            b_kept = np.where(skip < rest, (rest - 1 - skip) // stride + 1, 0)
        else:
            skip = np.zeros(len(pix), np.int64)
            stride = np.ones(len(pix), np.int64)
            b_kept = rest
        b_last = b_first + (skip + (b_kept - 1) * stride) * b_step
        last = np.where(b_kept > 0, b_last, last)
        if refractory_us > 0:
            self._last_event_us[pix] = last
        kept = a_kept + b_kept
        total = int(kept.sum())
        if total == 0:
            return EventChunk.empty(), kept
        owner_a = np.repeat(np.arange(len(pix)), a_kept)
        owner_b = np.repeat(np.arange(len(pix)), b_kept)
        starts_b = np.cumsum(b_kept) - b_kept
        within_b = np.arange(len(owner_b), dtype=np.int64) - starts_b[owner_b]
        t_a = a_time[owner_a]
        t_b = b_first[owner_b] + (skip[owner_b] + within_b * stride[owner_b]) * b_step[owner_b]
        owner = np.concatenate([owner_a, owner_b])
        t_rel = np.concatenate([t_a, t_b]) - t_prev_rel
        offset = np.clip(np.floor(t_rel), 0, dt_us).astype(np.uint16 if dt_us < 1 << 16 else np.int64)
        # Time order with a random tie-break: a random permutation, then a stable sort on the time.
        order = self._order_rng.permutation(total)
        order = order[np.argsort(offset[order], kind="stable")]
        owner = owner[order]
        ev_pix = pix[owner]
        x_of, y_of = self._pixel_xy()
        t = t_prev + offset[order].astype(np.int64)
        return EventChunk(x_of[ev_pix], y_of[ev_pix], t, polarity[owner]), kept

    # -- shot noise -----------------------------------------------------------------------------
    def _draw_shot_noise(self, intensity: np.ndarray | _Uint8Intensity, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The pixels with an ON and with an OFF shot-noise event this frame (each in raster order)."""
        p = self.params
        rng = self._rng
        if p.shot_noise_rate_hz * dt_s > 1.0:
            self.stats.frames_shot_probability_over_1 += 1
        scale = p.shot_noise_rate_hz / 2.0 * dt_s
        dim = 1.0 - SHOT_NOISE_INTEN_FACTOR  # q = scale·(1 − 0.75·a): largest at the darkest pixel
        # An upper bound of qρ⁺ + qρ⁻ over the frame (a hair above it against rounding), without full-frame maps.
        bound = scale * (1.0 - dim * float(intensity.min())) * self._rho_sum_max * (1.0 + 1e-9)
        if bound <= 0:
            return _NO_PIX, _NO_PIX
        if bound < _SPARSE_SHOT_LIMIT:
            # Thinning: each pixel is a candidate with probability `bound` (binomial count, uniform subset),
            # then kept with p_any/bound and made ON with p_on/p_any — the same per-pixel probabilities.
            k = int(rng.binomial(self._n, bound))
            cand = np.sort(rng.choice(self._n, size=k, replace=False)) if k else np.empty(0, np.int64)
            u = rng.random(k) * bound
            q = scale * (1.0 - dim * intensity[cand])
            p_on = q * (self._rho_on[cand] if isinstance(self._rho_on, np.ndarray) else self._rho_on)
            p_any = p_on + q * (self._rho_off[cand] if isinstance(self._rho_off, np.ndarray) else self._rho_off)
            fire = u < p_any
            on_mask = u < p_on
            on_pix = cand[fire & on_mask]
            off_pix = cand[fire & ~on_mask]
        else:
            q = scale * (1.0 - dim * np.asarray(intensity))
            u = rng.random(self._n, dtype=np.float32)
            on_pix = np.flatnonzero(u > 1.0 - q * self._rho_on)
            off_pix = np.flatnonzero(u < q * self._rho_off)
        self.stats.shot_on_events += len(on_pix)
        self.stats.shot_off_events += len(off_pix)
        return on_pix, off_pix

    def _shot_chunk(self, on_pix: np.ndarray, off_pix: np.ndarray, t_us: int) -> EventChunk:
        """The shot-noise events (ON block, then OFF block, at t_k); each such pixel's B is reset to P."""
        noisy = np.concatenate([on_pix, off_pix])
        if not len(noisy):
            return EventChunk.empty()
        # A noise event resets the pixel's reference to the photoreceptor (and wipes its residual).
        self._memorised[noisy] = self._photoreceptor[noisy]
        pol = np.concatenate([np.ones(len(on_pix), np.uint8), np.zeros(len(off_pix), np.uint8)])
        return EventChunk.from_arrays(noisy % self.width, noisy // self.width, np.full(len(noisy), t_us), pol)


def crossing_counts(excess: np.ndarray, theta: np.ndarray | np.floating) -> np.ndarray:
    """``np.floor_divide(excess, theta)`` as int64, with the slow fmod-based division only where needed.

    Floor division gives ⌊D/θ⌋ of the exact quotient (v2e's count). A rounded quotient D/θ that is not an
    integer lies strictly between the same two integers as the exact one (rounding is monotone, integers
    are representable), so only the pixels whose rounded quotient is integral need the exact division.
    """
    quotient = excess / theta
    counts = np.floor(quotient)
    exact = np.flatnonzero(counts == quotient)
    if len(exact):
        th = theta[exact] if isinstance(theta, np.ndarray) else theta
        counts[exact] = np.floor_divide(excess[exact], th)
    return counts.astype(np.int64)


def first_exceeding(limit: np.ndarray, step: float) -> np.ndarray:
    """Smallest integer m with ``m * step > limit`` (float predicate, exactly; not just ⌊limit/step⌋ + 1).

    Division and multiplication round differently; correcting the quotient by one either way makes the
    closed form agree bit for bit with a loop that tests ``m * step > limit`` sub-step by sub-step.
    """
    m = np.floor(limit / step).astype(np.int64) + 1
    m -= ((m - 1) * step > limit).astype(np.int64)
    m += (m * step <= limit).astype(np.int64)
    return m


def _photoreceptor_noise_amplitude(params: DvsParams, rng: np.random.Generator) -> float:
    """v_n of v2e's photoreceptor-noise model: the noise rms that gives the target event rate."""
    x = math.log10(params.shot_noise_rate_hz / (2.0 * params.cutoff_hz))
    a3, a2, a1, a0 = _PRNOISE_FIT
    y = a3 * x**3 + a2 * x**2 + a1 * x + a0
    on = params.pos_thres + params.sigma_thres * rng.standard_normal(_PRNOISE_THRESHOLD_SAMPLES)
    off = params.neg_thres + params.sigma_thres * rng.standard_normal(_PRNOISE_THRESHOLD_SAMPLES)
    return float(np.mean(np.minimum(on, off) * 10.0 ** (-y)))
