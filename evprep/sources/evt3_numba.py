"""The EVT3 state machine as one compiled loop over the words (numba), the fast path of :mod:`evprep.sources.evt3`.

Imported only when numba is installed (the optional ``fast`` extra); :class:`~evprep.sources.evt3.Evt3Decoder`
falls back to its numpy path otherwise. Both give the same events, counts and carried state (tests). One
word per iteration, on one core: the numpy path needs several whole-array scans per word, this loop none.
The compiled code is cached beside the module (``cache=True``), so only the first run compiles.
"""

from __future__ import annotations

import numba
import numpy as np

# the state vector shared with Evt3Decoder: indices
TIME_VALID, SEEN_HIGH, HIGH, LOW, ROW, BASE_X, POLARITY = range(7)
# the counts vector: indices
UNDEFINED, OUT_OF_BOUNDS, BEFORE_TIME = range(3)


@numba.njit(cache=True, nogil=True)
def event_capacity(words: np.ndarray) -> int:  # pragma: no cover - compiled
    """The most events ``words`` can hold: one per ADDR_X, 12 per VECT_12, 8 per VECT_8."""
    n = 0
    for word in words:
        code = word >> 12
        if code == 2:
            n += 1
        elif code == 4:
            n += 12
        elif code == 5:
            n += 8
    return n


UNDEFINED_CODES = sum(1 << c for c in (1, 11, 12, 13))  # bit c set: code c is undefined
VECTOR_CODES = (1 << 3) | (1 << 4) | (1 << 5)


@numba.njit(cache=True, nogil=True)
def decode_plain(words: np.ndarray, width: int, height: int, state: np.ndarray, counts: np.ndarray,
                 x: np.ndarray, y: np.ndarray, t: np.ndarray, p: np.ndarray) -> int:  # pragma: no cover - compiled
    """:func:`decode_words` for words without vector codes (3, 4, 5), as the real bags are, once the time is
    known; room for ``len(words) + 1`` events. Returns -1, with ``state`` and ``counts`` untouched, where
    the words hold a vector code after all.

    The state updates are arithmetic on 0/1 flags, not branches: the code sequence is irregular (an
    ADDR_Y, ADDR_X, TIME_LOW, sometimes a TIME_HIGH per event), so branches on it mispredict; measured
    here this loop ran at 0.95× to 1.4× the speed of :func:`decode_words` (``bench_rosbag.py --parts``),
    and its outputs need no sizing pass. Every word writes an event slot, which only an in-bounds ADDR_X
    keeps (k advances).
    """
    high, low, row = state[HIGH], state[LOW], state[ROW]
    k = outside = present = 0
    for i in range(len(words)):
        word = np.int64(words[i])
        code = word >> 12
        payload = word & 0xFFF
        is_row, is_low, is_high = np.int64(code == 0), np.int64(code == 6), np.int64(code == 8)
        high += (is_high & np.int64(payload + 10 < ((high >> 12) & 0xFFF))) << 24  # a rollover
        high += is_high * ((high >> 24 << 24 | payload << 12) - high)
        low += is_low * (payload - low)
        row += is_row * ((payload & 0x7FF) - row)
        column = payload & 0x7FF
        x[k], y[k], t[k], p[k] = column, row, high | low, payload >> 11
        keep = (code == 2) & (column < width) & (row < height)
        k += keep
        outside += (code == 2) & ~keep
        present |= 1 << code
    if present & VECTOR_CODES:  # not plain after all: nothing is written back, the caller decodes again
        return -1
    if present & UNDEFINED_CODES:
        for word in words:
            counts[UNDEFINED] += (UNDEFINED_CODES >> (word >> 12)) & 1
    counts[OUT_OF_BOUNDS] += outside
    state[HIGH], state[LOW], state[ROW] = high, low, row
    return k


@numba.njit(cache=True, nogil=True)
def decode_words(words: np.ndarray, width: int, height: int, state: np.ndarray, counts: np.ndarray,
                 x: np.ndarray, y: np.ndarray, t: np.ndarray, p: np.ndarray) -> int:  # pragma: no cover - compiled
    """Decode any ``words`` into ``x, y, t, p`` (room for :func:`event_capacity` events); returns the event count.

    ``state`` (int64, the indices above) is read and written back; ``counts`` is added to. The rules are
    those of :func:`~evprep.sources.evt3.decode_per_word`: nothing before the first TIME_LOW after a
    TIME_HIGH, a TIME_HIGH more than 10 below the last one is a 2²⁴ µs rollover.
    """
    high, low, row, base_x, polarity = state[HIGH], state[LOW], state[ROW], state[BASE_X], state[POLARITY]
    start = first_timed_word(words, state)
    counts[BEFORE_TIME] += start
    k = 0
    for i in range(len(words)):
        word = np.int64(words[i])
        code = word >> 12
        if code == 8:  # TIME_HIGH
            high = _next_high(high, word & 0xFFF)
        elif code == 6:  # TIME_LOW
            low = word & 0xFFF
        if i < start:
            continue
        if code == 0:  # ADDR_Y
            row = word & 0x7FF
        elif code == 2:  # ADDR_X
            column = word & 0x7FF
            if column < width and row < height:
                x[k], y[k], t[k], p[k] = column, row, high | low, (word >> 11) & 1
                k += 1
            else:
                counts[OUT_OF_BOUNDS] += 1
        elif code == 3:  # VECT_BASE_X
            base_x, polarity = word & 0x7FF, (word >> 11) & 1
        elif code == 4 or code == 5:  # VECT_12, VECT_8
            n_bits = 12 if code == 4 else 8
            for b in range(n_bits):
                if (word >> b) & 1:
                    if base_x + b < width and row < height:
                        x[k], y[k], t[k], p[k] = base_x + b, row, high | low, polarity
                        k += 1
                    else:
                        counts[OUT_OF_BOUNDS] += 1
            base_x += n_bits
        elif (UNDEFINED_CODES >> code) & 1:
            counts[UNDEFINED] += 1
    state[HIGH], state[LOW], state[ROW], state[BASE_X], state[POLARITY] = high, low, row, base_x, polarity
    return k


@numba.njit(cache=True, nogil=True, inline="always")
def _next_high(high: int, t12: int) -> int:  # pragma: no cover - compiled
    """The time-high state after a TIME_HIGH word of value ``t12`` (a fall by more than 10: a rollover)."""
    last = (high >> 12) & 0xFFF
    rolled = high + (1 << 24) if t12 + 10 < last else high
    return (rolled & ~np.int64((1 << 24) - 1)) | (t12 << 12)


@numba.njit(cache=True, nogil=True)
def first_timed_word(words: np.ndarray, state: np.ndarray) -> int:  # pragma: no cover - compiled
    """Index of the first word decoded with a known time (the word after the first TIME_LOW that follows a
    TIME_HIGH); updates the time-valid flags of ``state``."""
    if state[TIME_VALID]:
        return 0
    for i in range(len(words)):
        code = words[i] >> 12
        if code == 8:
            state[SEEN_HIGH] = 1
        elif code == 6 and state[SEEN_HIGH]:
            state[TIME_VALID] = 1
            return i + 1
    return len(words)
