"""A straightforward per-sub-step implementation of the event generation, the way v2e does it.

:class:`LoopDvsEmulator` shares the random draws (thresholds, leak, shot noise) with
:class:`~evprep.emulator.pixel.DvsEmulator` and writes the rest as v2e does, in v2e's dtypes and operation
order: the low-pass (1 − ε)·P + ε·L on every pixel, with no shortcut; full-frame counts
⌊relu(±D)/θ⌋ by floor division; full-frame credits B += n̂⁺·θ⁺ then B −= n̂⁻·θ⁻ with float32 products;
and a Python loop over the sub-steps m = 1..M with full-frame masks of the pixels still firing, the
refractory test pixel by pixel at each sub-step, and a shuffle of each sub-step's block. It is the oracle
of the closed-form implementation (and of its compiled kernels) in the tests and the baseline of
pipelines/bench/bench_emulator.py — not meant for production use (it is O(M · pixels) per frame).
"""

from __future__ import annotations

import numpy as np

from evprep.emulator.params import DvsParams
from evprep.emulator.pixel import DvsEmulator
from evprep.events import EventChunk


class LoopDvsEmulator(DvsEmulator):
    """The same model, with v2e's full-frame arithmetic and Python loop over sub-steps (global grid only)."""

    def __init__(self, params: DvsParams, width: int, height: int, seed: int = 0) -> None:
        super().__init__(params, width, height, seed, backend="numpy")

    def _update_photoreceptor(self, brightness: np.ndarray, intensity: np.ndarray, dt_s: float) -> np.ndarray:
        if self.params.cutoff_hz <= 0 or self._noise is not None:
            return super()._update_photoreceptor(brightness, intensity, dt_s)
        eps = intensity * (dt_s / self._lp_tau_s)
        if float(eps.max()) > 0.3:
            self.stats.frames_lowpass_eps_over_0_3 += 1
        eps = np.minimum(eps, 1.0)
        self._photoreceptor = (1.0 - eps) * self._photoreceptor + eps * brightness
        return self._photoreceptor

    def _crossings(self, diff: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        n_on = np.floor_divide(np.maximum(diff, 0), self._theta_on_cmp).astype(np.int32)
        n_off = np.floor_divide(np.maximum(-diff, 0), self._theta_off_cmp).astype(np.int32)
        on_idx = np.flatnonzero(n_on)
        off_idx = np.flatnonzero(n_off)
        pix = np.concatenate([on_idx, off_idx])
        counts = np.concatenate([n_on[on_idx], n_off[off_idx]]).astype(np.int64)
        polarity = np.concatenate([np.ones(len(on_idx), np.uint8), np.zeros(len(off_idx), np.uint8)])
        return pix, counts, polarity, len(on_idx)

    def _credit(self, on_pix: np.ndarray, on_kept: np.ndarray, off_pix: np.ndarray, off_kept: np.ndarray) -> None:
        final_on = np.zeros(self._n, np.int32)
        final_off = np.zeros(self._n, np.int32)
        final_on[on_pix] = on_kept
        final_off[off_pix] = off_kept
        # int32 × threshold is a float32 product in torch, added to (subtracted from) the float64 state.
        self._memorised += final_on.astype(np.float32) * self._theta_on
        self._memorised -= final_off.astype(np.float32) * self._theta_off
        self.stats.on_events += int(on_kept.sum())
        self.stats.off_events += int(off_kept.sum())

    def _grid_events(
        self, pix: np.ndarray, counts: np.ndarray, polarity: np.ndarray, t_prev: int, dt_us: int
    ) -> tuple[EventChunk, np.ndarray]:
        n_on = np.zeros(self._n, np.int64)
        n_off = np.zeros(self._n, np.int64)
        is_on = polarity == 1
        n_on[pix[is_on]] = counts[is_on]
        n_off[pix[~is_on]] = counts[~is_on]
        substeps = max(int(counts.max()) if len(counts) else 0, 1)
        if len(pix):
            self.stats.max_substeps = max(self.stats.max_substeps, substeps)
        step_us = dt_us / substeps
        refractory_us = self.params.refractory_period_s * 1e6
        use_refractory = refractory_us > step_us
        t_prev_rel = float(t_prev - self._origin)
        kept_on = np.zeros(self._n, np.int64)
        kept_off = np.zeros(self._n, np.int64)
        # The refractory test t_prev + m·s − T > R, written as m·s > T + R − t_prev so that it is the same
        # float predicate as the closed form's; within the frame, (m − m_last)·s > R.
        limit = self._last_event_us + refractory_us - t_prev_rel
        last_m = np.zeros(self._n, np.int64)
        blocks: list[EventChunk] = []
        for m in range(1, substeps + 1):
            on = n_on >= m
            off = n_off >= m
            if use_refractory:
                ready = np.where(last_m > 0, (m - last_m) * step_us > refractory_us, m * step_us > limit)
                on &= ready
                off &= ready
            last_m[on | off] = m
            kept_on += on
            kept_off += off
            on_pix = np.flatnonzero(on)
            off_pix = np.flatnonzero(off)
            flat = np.concatenate([on_pix, off_pix])
            if not len(flat):
                continue
            pol = np.concatenate([np.ones(len(on_pix), np.uint8), np.zeros(len(off_pix), np.uint8)])
            perm = self._order_rng.permutation(len(flat))
            t = np.full(len(flat), t_prev + (m * dt_us) // substeps, np.int64)
            blocks.append(EventChunk.from_arrays(flat[perm] % self.width, flat[perm] // self.width, t, pol[perm]))
        if refractory_us > 0:
            fired = last_m > 0
            self._last_event_us[fired] = t_prev_rel + last_m[fired] * step_us
        kept = np.where(is_on, kept_on[pix], kept_off[pix])
        return EventChunk.concatenate(blocks), kept
