"""The event array contract shared by every source, the recording file and the shards.

An :class:`EventChunk` holds four parallel arrays (structure of arrays, the DSEC layout):

* ``x``, ``y`` — ``uint16`` pixel column and row, (0, 0) top-left;
* ``t`` — ``int64`` absolute microseconds (Unix epoch where the source has one);
* ``p`` — ``uint8`` polarity, 1 = ON (brighter), 0 = OFF.

Sources yield chunks in non-decreasing time order and of bounded size, so memory stays bounded whatever
the recording size. :class:`MonotonicGuard` enforces the order for sources whose raw data can go back in
time and counts what it repaired.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

X_DTYPE = np.dtype("<u2")
Y_DTYPE = np.dtype("<u2")
T_DTYPE = np.dtype("<i8")
P_DTYPE = np.dtype("u1")

#: A structured dtype with the same fields, for users who prefer tonic-style record arrays.
EVENT_DTYPE = np.dtype([("x", X_DTYPE), ("y", Y_DTYPE), ("t", T_DTYPE), ("p", P_DTYPE)])


@dataclass(frozen=True)
class EventChunk:
    """A time-ordered block of events; arrays are never modified in place by evprep."""

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    p: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.t)
        if not (len(self.x) == len(self.y) == len(self.p) == n):
            raise ValueError(
                f"event arrays differ in length: x {len(self.x)}, y {len(self.y)}, t {n}, p {len(self.p)}"
            )

    @classmethod
    def from_arrays(cls, x: np.ndarray, y: np.ndarray, t: np.ndarray, p: np.ndarray) -> EventChunk:
        """Build a chunk, casting each array to the contract dtype (no copy when it already matches)."""
        return cls(
            np.asarray(x, dtype=X_DTYPE),
            np.asarray(y, dtype=Y_DTYPE),
            np.asarray(t, dtype=T_DTYPE),
            np.asarray(p, dtype=P_DTYPE),
        )

    @classmethod
    def empty(cls) -> EventChunk:
        return cls(
            np.empty(0, X_DTYPE), np.empty(0, Y_DTYPE), np.empty(0, T_DTYPE), np.empty(0, P_DTYPE)
        )

    @classmethod
    def concatenate(cls, chunks: Iterable[EventChunk]) -> EventChunk:
        parts = [c for c in chunks if len(c)]
        if not parts:
            return cls.empty()
        if len(parts) == 1:
            return parts[0]
        return cls(
            np.concatenate([c.x for c in parts]),
            np.concatenate([c.y for c in parts]),
            np.concatenate([c.t for c in parts]),
            np.concatenate([c.p for c in parts]),
        )

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, index: slice | np.ndarray) -> EventChunk:
        return EventChunk(self.x[index], self.y[index], self.t[index], self.p[index])

    def time_slice(self, t_start: int, t_end: int) -> EventChunk:
        """Events with ``t_start <= t < t_end`` (the chunk must be time-ordered)."""
        lo, hi = np.searchsorted(self.t, [t_start, t_end], side="left")
        return self[lo:hi]

    def to_structured(self) -> np.ndarray:
        out = np.empty(len(self), dtype=EVENT_DTYPE)
        out["x"], out["y"], out["t"], out["p"] = self.x, self.y, self.t, self.p
        return out

    def is_time_ordered(self) -> bool:
        return bool(len(self.t) < 2 or np.all(self.t[1:] >= self.t[:-1]))


def rechunk(chunks: Iterable[EventChunk], size: int) -> Iterator[EventChunk]:
    """Regroup a stream of chunks into chunks of exactly ``size`` events (the last may be shorter)."""
    if size <= 0:
        raise ValueError("chunk size must be positive")
    pending: list[EventChunk] = []
    pending_n = 0
    for chunk in chunks:
        while len(chunk):
            take = min(size - pending_n, len(chunk))
            pending.append(chunk[:take])
            pending_n += take
            chunk = chunk[take:]
            if pending_n == size:
                yield EventChunk.concatenate(pending)
                pending, pending_n = [], 0
    if pending_n:
        yield EventChunk.concatenate(pending)


@dataclass
class MonotonicGuard:
    """Makes a stream of chunks non-decreasing in time, counting every repair.

    The rule: events inside one chunk (one message or packet) that are out of order are sorted
    (stable, so simultaneous events keep their order) and the chunk is counted in
    ``chunks_reordered``; events older than the newest event already passed on cannot be placed
    without rewriting output, so they are dropped and counted in ``events_dropped_backwards``.
    A chunk that jumps back entirely (a clock reset) therefore loses only the events that overlap
    time already written.
    """

    last_t: int | None = None
    chunks_reordered: int = 0
    events_dropped_backwards: int = 0
    chunks_seen: int = field(default=0)

    def apply(self, chunk: EventChunk) -> EventChunk:
        self.chunks_seen += 1
        if not len(chunk):
            return chunk
        if not chunk.is_time_ordered():
            order = np.argsort(chunk.t, kind="stable")
            chunk = chunk[order]
            self.chunks_reordered += 1
        if self.last_t is not None and chunk.t[0] < self.last_t:
            keep_from = int(np.searchsorted(chunk.t, self.last_t, side="left"))
            self.events_dropped_backwards += keep_from
            chunk = chunk[keep_from:]
        if len(chunk):
            self.last_t = int(chunk.t[-1])
        return chunk

    def counts(self) -> dict[str, int]:
        return {
            "chunks_reordered": self.chunks_reordered,
            "events_dropped_backwards": self.events_dropped_backwards,
        }


def ms_to_idx(t_rel: np.ndarray) -> np.ndarray:
    """DSEC's millisecond index for a whole array of relative times (µs, sorted).

    Entry ``ms`` is the first event index with ``t >= 1000·ms``; there is one entry per millisecond
    up to and including the one after the last event, whose value is ``len(t_rel)`` (so the events of
    millisecond ``ms`` are always ``ms_to_idx[ms]:ms_to_idx[ms + 1]``).
    """
    if len(t_rel) == 0:
        return np.zeros(1, dtype=np.uint64)
    n_ms = int(t_rel[-1]) // 1000 + 2
    return np.searchsorted(t_rel, np.arange(n_ms, dtype=np.int64) * 1000, side="left").astype(np.uint64)


class MsIndexBuilder:
    """Builds :func:`ms_to_idx` incrementally over a chunked stream of relative times."""

    def __init__(self) -> None:
        self._parts: list[np.ndarray] = []
        self._next_ms = 0
        self._count = 0
        self._last_t: int | None = None

    def add(self, t_rel: np.ndarray) -> None:
        if len(t_rel) == 0:
            return
        last = int(t_rel[-1])
        # Millisecond boundaries up to the last time seen are decided by this chunk: the first event
        # at or after such a boundary is here, or at the very end of what came before.
        upto = last // 1000
        if upto >= self._next_ms:
            bounds = np.arange(self._next_ms, upto + 1, dtype=np.int64) * 1000
            idx = np.searchsorted(t_rel, bounds, side="left").astype(np.uint64) + np.uint64(self._count)
            self._parts.append(idx)
            self._next_ms = upto + 1
        self._count += len(t_rel)
        self._last_t = last

    def finish(self) -> np.ndarray:
        # The closing entry: one past the last event's millisecond points at the end.
        tail = np.array([self._count], dtype=np.uint64)
        return np.concatenate([*self._parts, tail]) if self._parts else tail
