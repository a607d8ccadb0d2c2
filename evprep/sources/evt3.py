"""Prophesee EVT3 word streams decoded with whole-array numpy operations.

EVT3 is a stream of 16-bit little-endian words, the type in the top 4 bits (facts from
ros-event-camera/event_camera_codecs ``evt3_types.h`` and the Metavision format description):

==== ============ ====================================================================
code name         payload
==== ============ ====================================================================
0    ADDR_Y       y (bits 0–10), system type (bit 11); sets the current row
2    ADDR_X       x (bits 0–10), polarity (bit 11); one event at (x, current y, current t)
3    VECT_BASE_X  x (bits 0–10), polarity (bit 11); sets the base of the vector words
4    VECT_12      valid mask (bits 0–11): events at base + i; then base += 12
5    VECT_8       valid mask (bits 0–7): events at base + i; then base += 8
6    TIME_LOW     low 12 bits of the µs time
8    TIME_HIGH    next 12 bits of the µs time (a fall by more than 10 counts is a 2²⁴ µs rollover)
7, 15 CONTINUED   payload of a preceding OTHERS / trigger word (ignored)
9    PADDING      (ignored)
10   EXT_TRIGGER  external trigger edge (ignored: not a CD event)
14   OTHERS       monitoring (ignored)
==== ============ ====================================================================

Codes 1, 11, 12 and 13 are undefined: a damaged payload; those words are skipped and counted. The
stream is stateful (current row, time high/low, vector base) and the state runs on across messages,
so the reader feeds whole batches of message payloads back to back. No word before the first TIME_LOW
that follows a TIME_HIGH is used (no time is known yet), as in the codecs' decoder.

Two decoders give the same events, counts and carried state (tests/evprep/sources/test_evt3.py): with
numba installed (the optional ``fast`` extra), one compiled loop per batch (:mod:`evprep.sources.evt3_numba`;
a branchless one for batches without vector words, as the real bags are); otherwise numpy. The numpy
decode: every state value at every word is "the latest setter word of that kind at or before it", i.e.
the running maximum (``np.maximum.accumulate``) of ``(position + 1) << 16 | word`` keys of those setter
words (uint32); rollovers are a running count of falling TIME_HIGH words; the vector base is the last
VECT_BASE_X plus the running sum of 12s and 8s since it; and events of vector words are expanded by a
4096-entry table of set-bit positions.
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass, field
from types import ModuleType

import numpy as np

ADDR_Y, ADDR_X, VECT_BASE_X, VECT_12, VECT_8, TIME_LOW, CONTINUED_4 = 0, 2, 3, 4, 5, 6, 7
TIME_HIGH, PADDING, EXT_TRIGGER, OTHERS, CONTINUED_12 = 8, 9, 10, 14, 15
UNDEFINED_CODES = (1, 11, 12, 13)
HIGH_ROLLOVER_MIN_FALL = 10  # the codecs' rule: a TIME_HIGH that falls by ≤ 10 is jitter, not a rollover
ROLLOVER_US = 1 << 24
CACHE_WORDS = 1 << 15  # words decoded per numpy pass (see Evt3Decoder.decode); at most 2^16 - 1
_POSITION_KEYS = np.arange(1, CACHE_WORDS + 1, dtype=np.uint32) << 16  # (position + 1) << 16 fits uint32
_LOW_HALF = 0 if sys.byteorder == "little" else 1  # which uint16 of a uint32 holds its low 16 bits
_VECTOR_BITS = (1 << VECT_BASE_X) | (1 << VECT_12) | (1 << VECT_8)
_UNDEFINED_BITS = sum(1 << c for c in UNDEFINED_CODES)
_NO_WORDS = np.empty(0, np.intp)



def _bit_table() -> tuple[np.ndarray, np.ndarray]:
    """For every 12-bit mask: its number of set bits and the positions of those bits (ascending)."""
    masks = np.arange(4096)
    bits = (masks[:, None] >> np.arange(12)) & 1
    popcount = bits.sum(axis=1).astype(np.int64)
    order = np.argsort(1 - bits, axis=1, kind="stable").astype(np.uint16)  # set bits first, ascending
    return popcount, order


POPCOUNT, SET_BIT_POSITIONS = _bit_table()


@dataclass
class Evt3Events:
    """Decoded events on the sensor clock (µs since the sensor's time origin, rollovers unfolded)."""

    x: np.ndarray  # uint16
    y: np.ndarray  # uint16
    t: np.ndarray  # int64 µs, sensor clock
    p: np.ndarray  # uint8


@dataclass
class Evt3Decoder:
    """The EVT3 state machine over successive word arrays (one per message or batch of messages)."""

    width: int
    height: int
    time_valid: bool = False
    seen_high: bool = False
    high: int = 0  # TIME_HIGH << 12, plus rollovers << 24
    low: int = 0
    y: int = 0
    base_x: int = 0
    vector_polarity: int = 0
    counts: dict[str, int] = field(default_factory=lambda: {"evt3_words_undefined": 0,
                                                            "events_out_of_bounds": 0,
                                                            "evt3_words_before_time": 0})
    use_numba: bool = True  # the compiled loop when numba is installed; False: always the numpy path
    _scratch: np.ndarray = field(default_factory=lambda: np.empty(0, np.uint32), repr=False)
    _scratch_keys: np.ndarray = field(default_factory=lambda: np.empty(0, np.uint32), repr=False)

    def decode(self, words: np.ndarray) -> Evt3Events:
        """Decode ``words`` (uint16, little-endian values) continuing the state of the previous call.

        With numba installed (and ``use_numba``) one compiled loop decodes them; otherwise numpy does, in
        pieces of :data:`CACHE_WORDS`: the temporaries then stay in the CPU cache, which measured 1.7×
        faster than one pass over a 1 M-word batch (bench_rosbag.py). Both give the same events.
        """
        words = np.asarray(words, np.uint16)
        if self.use_numba and (kernel := compiled_kernel()) is not None:
            return self._decode_compiled(kernel, np.ascontiguousarray(words))  # one compiled array layout
        if len(words) <= CACHE_WORDS:
            return self._decode_piece(words)
        parts = [self._decode_piece(words[lo : lo + CACHE_WORDS]) for lo in range(0, len(words), CACHE_WORDS)]
        return Evt3Events(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("x", "y", "t", "p")))

    def _decode_compiled(self, kernel: ModuleType, words: np.ndarray) -> Evt3Events:
        """The compiled loops: the plain one (time known, no vector words: it says where it met one) or the
        one for any words."""
        state = np.array([self.time_valid, self.seen_high, self.high, self.low, self.y, self.base_x,
                          self.vector_polarity], np.int64)
        counts = np.zeros(3, np.int64)
        if not self.time_valid:  # the words up to the first time (any loop), the rest plain if it can
            start = kernel.first_timed_word(words, state.copy())
            if 0 < start < len(words):
                self._decode_compiled(kernel, words[:start])
                return self._decode_compiled(kernel, words[start:])
        n = -1
        if self.time_valid:  # ≤ one event per word, + 1: every word writes a slot (untouched pages cost nothing)
            x, y, t, p = _event_arrays(len(words) + 1)
            n = kernel.decode_plain(words, self.width, self.height, state, counts, x, y, t, p)
        if n < 0:
            x, y, t, p = _event_arrays(kernel.event_capacity(words))
            n = kernel.decode_words(words, self.width, self.height, state, counts, x, y, t, p)
        self.time_valid, self.seen_high = bool(state[0]), bool(state[1])
        self.high, self.low, self.y, self.base_x, self.vector_polarity = (int(v) for v in state[2:])
        for key, value in zip(("evt3_words_undefined", "events_out_of_bounds", "evt3_words_before_time"), counts,
                              strict=True):
            self.counts[key] += int(value)
        return Evt3Events(x[:n], y[:n], t[:n], p[:n])

    def _decode_piece(self, words: np.ndarray) -> Evt3Events:
        code = words >> 12
        start = self._first_timed_word(code)
        if start:
            self.counts["evt3_words_before_time"] += start
            self._states_at(words[:start], code[:start], _NO_WORDS, rows=False)  # only the clock runs on
            words, code = words[start:], code[start:]
        if len(words) == 0:
            return _empty()
        present = int(np.bitwise_or.reduce(np.left_shift(np.uint16(1), code)))  # bit k: code k occurs
        if present & _UNDEFINED_BITS:
            self.counts["evt3_words_undefined"] += int(np.isin(code, UNDEFINED_CODES).sum())
        if present & _VECTOR_BITS:
            x, p, owner = self._expand_vectors(words, code)
        else:  # the common case (the real bags have no vector words): one event per ADDR_X word
            owner = np.flatnonzero(code == ADDR_X)
            event_words = words.take(owner)
            x = event_words & np.uint16(0x7FF)
            p = (event_words >> 11).astype(np.uint8) & np.uint8(1)
        t, y = self._states_at(words, code, owner)
        inside = (x < self.width) & (y < self.height)
        if not inside.all():
            self.counts["events_out_of_bounds"] += int(len(inside) - np.count_nonzero(inside))
            x, y, t, p = x[inside], y[inside], t[inside], p[inside]
        return Evt3Events(x.astype(np.uint16, copy=False), y, t, p)

    # -- state propagation ------------------------------------------------------------------------
    def _states_at(self, words: np.ndarray, code: np.ndarray, owner: np.ndarray, *,
                   rows: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The µs time and the row at the words ``owner`` (indices into ``words``), and the state carried on.

        Each state is the latest setter word of its kind: the running maximum of the keys
        ``(position + 1) << 16 | word`` of those words (0 elsewhere; the carried state is the key at
        position 0) has that word in its low 16 bits at every word. A TIME_HIGH more than 10 below the
        one before it is a rollover (a running count). ``rows=False`` leaves the row alone (words before
        the first time, which the row must not take from).
        """
        n = len(words)
        keys, latest = self._buffers(n)
        np.bitwise_or(_POSITION_KEYS[:n], words, out=keys)
        _latest_words(keys, code == TIME_HIGH, (TIME_HIGH << 12) | ((self.high >> 12) & 0xFFF), latest)
        high12 = latest[1:].take(owner) & np.uint32(0xFFF)  # contiguous takes: cheaper than strided ones
        high_now = latest.view(np.uint16)[_LOW_HALF::2].view(np.int16)  # all TIME_HIGH words: fits int16
        fall = (high_now[:-1] - high_now[1:]) > HIGH_ROLLOVER_MIN_FALL  # fall[i]: word i is a rollover
        epochs = self.high >> 24
        self.high = (int(latest[-1]) & 0xFFF) << 12
        _latest_words(keys, code == TIME_LOW, (TIME_LOW << 12) | self.low, latest)
        t = ((high12 << 12) | (latest[1:].take(owner) & np.uint32(0xFFF))).astype(np.int64)
        self.low = int(latest[-1]) & 0xFFF
        if fall.any():
            count = np.cumsum(fall, dtype=np.int32)
            t += (count.take(owner).astype(np.int64) + epochs) << 24
            epochs += int(count[-1])
        elif epochs:
            t += np.int64(epochs) << 24
        self.high |= epochs << 24
        if not rows:
            return t, np.empty(0, np.uint16)
        _latest_words(keys, code == ADDR_Y, self.y, latest)
        y = (latest[1:].take(owner) & np.uint32(0x7FF)).astype(np.uint16)
        self.y = int(latest[-1]) & 0x7FF
        return t, y

    def _buffers(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Scratch arrays for a piece of ``n`` words, kept across calls (no page faults per piece)."""
        if len(self._scratch) < n + 1:
            self._scratch = np.empty(max(n, CACHE_WORDS) + 1, np.uint32)
            self._scratch_keys = np.empty(max(n, CACHE_WORDS), np.uint32)
        return self._scratch_keys[:n], self._scratch[: n + 1]

    def _first_timed_word(self, code: np.ndarray) -> int:
        """Index of the first word decoded with a known time (0 once the time is known)."""
        if self.time_valid:
            return 0
        if self.seen_high:
            search_from = 0
        else:
            highs = np.flatnonzero(code == TIME_HIGH)
            if len(highs) == 0:
                return len(code)
            self.seen_high = True
            search_from = int(highs[0]) + 1
        lows = np.flatnonzero(code[search_from:] == TIME_LOW)
        if len(lows) == 0:
            return len(code)
        self.time_valid = True
        return search_from + int(lows[0]) + 1

    def _expand_vectors(self, words: np.ndarray, code: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, polarity and owning word of every event of ADDR_X and vector words, in stream order."""
        is_base = code == VECT_BASE_X
        step = np.where(code == VECT_12, 12, np.where(code == VECT_8, 8, 0)).astype(np.int64)
        before = np.cumsum(step) - step  # x advance of the vector words before each word
        base_rank = np.cumsum(is_base)
        bases = np.concatenate([[self.base_x], (words[is_base] & 0x7FF).astype(np.int64)])
        pols = np.concatenate([[self.vector_polarity], ((words[is_base] >> 11) & 1).astype(np.int64)])
        at_base = np.concatenate([[0], before[is_base]])
        owner = np.flatnonzero((code == ADDR_X) | (step > 0))
        w, c = words[owner].astype(np.int64), code[owner]
        rank = base_rank[owner]
        vec_base = bases[rank] + before[owner] - at_base[rank]
        is_x = c == ADDR_X
        mask = np.where(is_x, 1, np.where(c == VECT_12, w & 0xFFF, w & 0xFF))
        start = np.where(is_x, w & 0x7FF, vec_base)
        pol = np.where(is_x, (w >> 11) & 1, pols[rank])
        self.base_x = int(bases[-1] + before[-1] + step[-1] - at_base[-1])
        self.vector_polarity = int(pols[-1])
        n = POPCOUNT[mask]
        event_owner = np.repeat(np.arange(len(owner)), n)
        kth = np.arange(len(event_owner)) - np.repeat(np.cumsum(n) - n, n)
        x = start[event_owner] + SET_BIT_POSITIONS[mask[event_owner], kth]
        return x, pol[event_owner].astype(np.uint8), owner[event_owner]


def _latest_words(keys: np.ndarray, is_setter: np.ndarray, carried: int, out: np.ndarray) -> None:
    """Fill ``out`` (uint32) with the key of the latest setter at every word (entry i + 1; entry 0 the
    carried word): the low 16 bits of each entry are that setter word.

    ``keys * mask`` rather than ``np.where``: the same keys, cheaper (bench_rosbag.py --parts times it).
    """
    out[0] = carried
    np.multiply(keys, is_setter, out=out[1:])
    np.maximum.accumulate(out, out=out)


@functools.cache
def compiled_kernel() -> ModuleType | None:
    """:mod:`evprep.sources.evt3_numba` when numba is installed, else None (imported on first use: numba
    takes seconds to import)."""
    try:
        from evprep.sources import evt3_numba
    except ImportError:
        return None
    return evt3_numba


def _event_arrays(room: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return np.empty(room, np.uint16), np.empty(room, np.uint16), np.empty(room, np.int64), np.empty(room, np.uint8)


def _empty() -> Evt3Events:
    return Evt3Events(np.empty(0, np.uint16), np.empty(0, np.uint16), np.empty(0, np.int64), np.empty(0, np.uint8))


def decode_mono(payload: np.ndarray, big_endian: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                        np.ndarray]:
    """The deprecated ``mono`` encoding: one 64-bit word per event (event_camera_msgs README).

    Bit 63 polarity, bits 48–62 y, bits 32–47 x, bits 0–31 dt in ns to add to the header stamp (the
    best ROS time estimate) → (x, y, dt_ns, p).
    """
    w = payload.view(">u8" if big_endian else "<u8")
    x = ((w >> np.uint64(32)) & np.uint64(0xFFFF)).astype(np.uint16)
    y = ((w >> np.uint64(48)) & np.uint64(0x7FFF)).astype(np.uint16)
    p = (w >> np.uint64(63)).astype(np.uint8)
    dt = (w & np.uint64(0xFFFFFFFF)).astype(np.int64)
    return x, y, dt, p


def decode_per_word(words: np.ndarray, width: int, height: int) -> np.ndarray:
    """A straightforward word-by-word EVT3 decoder: the reference of the tests and the benchmark baseline.

    Returns an (N, 4) int64 array ``[t, x, y, p]`` on the sensor clock, for one stream from its start.
    """
    out: list[tuple[int, int, int, int]] = []
    time_valid = seen_high = False
    high = low = y = base_x = polarity = 0
    for word in np.asarray(words, np.uint16).tolist():
        code = word >> 12
        if code == TIME_HIGH:
            t12, last = word & 0xFFF, (high >> 12) & 0xFFF
            if t12 < last and last - t12 > HIGH_ROLLOVER_MIN_FALL:
                high += ROLLOVER_US
            high = (high & ~(ROLLOVER_US - 1)) | (t12 << 12)
            seen_high = True
        elif code == TIME_LOW:
            low = word & 0xFFF
            if not time_valid and seen_high:
                time_valid = True
                continue
        if not time_valid:
            continue
        if code == ADDR_Y:
            y = word & 0x7FF
        elif code == ADDR_X:
            if (word & 0x7FF) < width and y < height:
                out.append((high | low, word & 0x7FF, y, (word >> 11) & 1))
        elif code == VECT_BASE_X:
            base_x, polarity = word & 0x7FF, (word >> 11) & 1
        elif code in (VECT_12, VECT_8):
            n_bits = 12 if code == VECT_12 else 8
            for i in range(n_bits):
                if word >> i & 1 and base_x + i < width and y < height:
                    out.append((high | low, base_x + i, y, polarity))
            base_x += n_bits
    return np.array(out, np.int64).reshape(-1, 4)
