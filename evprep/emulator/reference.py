"""A straightforward per-sub-step implementation of the event generation, the way v2e does it.

:class:`LoopDvsEmulator` shares everything with :class:`~evprep.emulator.pixel.DvsEmulator` except the step
that turns counts into events: it walks the sub-steps m = 1..M in Python, builds full-frame masks of the
pixels still firing, applies the refractory test pixel by pixel at each sub-step, and shuffles each
sub-step's block. It is the oracle of the closed-form implementation in the tests and the baseline of
pipelines/bench/bench_emulator.py — not meant for production use (it is O(M · pixels) per frame).
"""

from __future__ import annotations

import numpy as np

from evprep.emulator.pixel import DvsEmulator
from evprep.events import EventChunk


class LoopDvsEmulator(DvsEmulator):
    """The same model, with v2e's Python loop over sub-steps (global time grid only)."""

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
