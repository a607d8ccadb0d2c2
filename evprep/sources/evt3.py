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

The vectorised decode: every state value at every word is "the value of the latest setter word at or
before it", i.e. the running maximum (``np.maximum.accumulate``) of ``position << 12 | payload`` keys of
that kind of setter word; rollovers are a running count of falling TIME_HIGH words; the vector base is
the last VECT_BASE_X plus the running sum of 12s and 8s since it; and events of vector words are expanded
by a 4096-entry table of set-bit positions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ADDR_Y, ADDR_X, VECT_BASE_X, VECT_12, VECT_8, TIME_LOW, CONTINUED_4 = 0, 2, 3, 4, 5, 6, 7
TIME_HIGH, PADDING, EXT_TRIGGER, OTHERS, CONTINUED_12 = 8, 9, 10, 14, 15
UNDEFINED_CODES = (1, 11, 12, 13)
HIGH_ROLLOVER_MIN_FALL = 10  # the codecs' rule: a TIME_HIGH that falls by ≤ 10 is jitter, not a rollover
ROLLOVER_US = 1 << 24
CACHE_WORDS = 1 << 15  # words decoded per numpy pass (see Evt3Decoder.decode)
_POSITION_KEYS = np.arange(CACHE_WORDS + 3, dtype=np.int32) << 12  # fits: (2^15 + 3) << 12 < 2^31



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

    def decode(self, words: np.ndarray) -> Evt3Events:
        """Decode ``words`` (uint16, little-endian values) continuing the state of the previous call.

        Long arrays are decoded in pieces of :data:`CACHE_WORDS`: the temporaries then stay in the CPU
        cache, which measured 1.7× faster than one pass over a 1 M-word batch (bench_rosbag.py).
        """
        words = np.asarray(words, np.uint16)
        if len(words) <= CACHE_WORDS:
            return self._decode_piece(words)
        parts = [self._decode_piece(words[lo : lo + CACHE_WORDS]) for lo in range(0, len(words), CACHE_WORDS)]
        return Evt3Events(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("x", "y", "t", "p")))

    def _decode_piece(self, words: np.ndarray) -> Evt3Events:
        code = words >> 12
        start = self._first_timed_word(code)
        if start:
            self.counts["evt3_words_before_time"] += start
            self._word_states(words[:start], code[:start], rows=False)  # only the clock runs on
            words, code = words[start:], code[start:]
        if len(words) == 0:
            return _empty()
        per_code = np.bincount(code, minlength=16)  # one pass answers "damaged?" and "any vectors?"
        if (undefined := int(per_code[list(UNDEFINED_CODES)].sum())):
            self.counts["evt3_words_undefined"] += undefined
        if per_code[VECT_BASE_X : VECT_8 + 1].any():
            x, p, owner = self._expand_vectors(words, code)
        else:
            owner = np.flatnonzero(code == ADDR_X)
            event_words = words.take(owner)
            x = event_words & np.uint16(0x7FF)
            p = (event_words >> 11).astype(np.uint8) & np.uint8(1)
        t_word, y_word = self._word_states(words, code)
        t, y = t_word.take(owner), y_word.take(owner)
        inside = (x < self.width) & (y < self.height)
        if not inside.all():
            self.counts["events_out_of_bounds"] += int(len(inside) - np.count_nonzero(inside))
            x, y, t, p = x[inside], y[inside], t[inside], p[inside]
        return Evt3Events(x.astype(np.uint16, copy=False), y, t, p)

    # -- state propagation ------------------------------------------------------------------------
    def _word_states(self, words: np.ndarray, code: np.ndarray, *, rows: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The µs time and the row at every word, by running maxima of (position, value) keys.

        Each setter word gets the key ``position << 12 | payload``; the running maximum of the keys of
        one kind is then the latest such setter at every word, its low bits the value — scans and
        elementwise operations only, which run several times faster than gathers here. The carried
        state enters as three setter words put in front. A TIME_HIGH more than 10 below the one before it
        is a rollover (a running count). ``rows=False`` leaves the row state alone (words before the
        first time, which the row must not take from).
        """
        n = len(words)
        lead = np.array([(TIME_HIGH << 12) | ((self.high >> 12) & 0xFFF), (TIME_LOW << 12) | self.low,
                         (ADDR_Y << 12) | self.y], np.uint16)
        w = np.concatenate([lead, words])
        c = np.concatenate([lead >> 12, code])
        keyed = _POSITION_KEYS[: n + 3] | (w & 0xFFF)
        is_high = c == TIME_HIGH
        # keyed * mask, not np.where: the same keys, measured 20x cheaper here
        high12 = np.maximum.accumulate(keyed * is_high) & 0xFFF
        low12 = np.maximum.accumulate(keyed * (c == TIME_LOW)) & 0xFFF
        t = ((high12[3:] << 12) | low12[3:]).astype(np.int64)
        fall = is_high[1:] & (high12[1:] + HIGH_ROLLOVER_MIN_FALL < high12[:-1])
        epochs = self.high >> 24
        if fall.any():
            count = np.cumsum(fall, dtype=np.int32)
            t += (count[2:].astype(np.int64) + epochs) << 24
            epochs += int(count[-1])
        elif epochs:
            t += np.int64(epochs) << 24
        self.high = (epochs << 24) | (int(high12[-1]) << 12)
        self.low = int(low12[-1])
        if not rows:
            return t, np.empty(0, np.uint16)
        y = (np.maximum.accumulate(keyed * (c == ADDR_Y)) & 0x7FF).astype(np.uint16)
        self.y = int(y[-1])
        return t, y[3:]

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
