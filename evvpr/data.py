"""Shards → training samples: ShardDataset over evprep's shard reader, the (N, 5) collate, triplet tuples.

evvpr reads shards only through ``evprep.shards.ShardSet`` (never evprep's sources). The ShardSet opens its
HDF5 files lazily and re-opens them in forked DataLoader workers, so a dataset can be handed to workers."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch.utils.data import Dataset

from evprep.errors import ShardError
from evprep.shards import ShardSet
from evvpr.batch import EventBatch


def open_shards(directory: Path, *, verify: bool = True) -> ShardSet:
    """The ShardSet of a shard directory (``verify``: check every shard's sha256 first)."""
    if not Path(directory).is_dir():
        raise ShardError("no such shard directory", path=directory)
    return ShardSet(directory, verify=verify)


class Sample(NamedTuple):
    """One bin: ``events`` (n, 4) float32 ``[x, y, t ∈ [0, 1], p ∈ {−1, +1}]``; ``frame`` (H, W) float32 or None."""

    index: int
    events: np.ndarray
    frame: np.ndarray | None


def bin_to_events(x: np.ndarray, y: np.ndarray, t: np.ndarray, p: np.ndarray, duration_us: int,
                  sensor_size: tuple[int, int]) -> np.ndarray:
    """Shard arrays → (n, 4) float32. t is divided by the bin's duration (t_end − t_start) so that the same
    time inside a bin means the same thing in every bin; a zero duration falls back to the last event's
    time. Events outside the sensor (which a valid shard does not have) are dropped, not wrapped."""
    width, height = sensor_size
    keep = (x < width) & (y < height)
    if not keep.all():
        x, y, t, p = x[keep], y[keep], t[keep], p[keep]
    out = np.empty((len(x), 4), dtype=np.float32)
    out[:, 0] = x
    out[:, 1] = y
    scale = float(duration_us) if duration_us > 0 else float(max(int(t.max()) if len(t) else 1, 1))
    out[:, 2] = np.clip(t.astype(np.float64) / scale, 0.0, 1.0)
    out[:, 3] = np.where(p > 0, 1.0, -1.0)
    return out


class ShardDataset(Dataset[Sample]):
    """Bins of a ShardSet addressed by positional row (``ShardSet.bins`` row numbers)."""

    def __init__(self, shards: ShardSet, *, frames: bool = False):
        self.shards = shards
        self.frames = frames
        self.sensor_size = shards.sensor_size
        self._durations = (shards.bins["t_end"] - shards.bins["t_start"]).to_numpy(dtype=np.int64)

    def __len__(self) -> int:
        return len(self.shards)

    def __getitem__(self, index: int) -> Sample:
        data = self.shards.read_bin(int(index))
        events = bin_to_events(data.x, data.y, data.t, data.p, int(self._durations[index]), self.sensor_size)
        frame = None
        if self.frames:
            if data.frame is None:
                raise ValueError(f"bin {data.id} has no frame")
            frame = data.frame.astype(np.float32) / 255.0
        return Sample(int(index), events, frame)


def collate_samples(samples: Sequence[Sample]) -> EventBatch:
    """Concatenate the samples' events with their position in the batch as the b column (see EventBatch)."""
    sizes = [len(s.events) for s in samples]
    events = np.empty((sum(sizes), 5), dtype=np.float32)
    start = 0
    for b, (sample, n) in enumerate(zip(samples, sizes, strict=True)):
        events[start:start + n, :4] = sample.events
        events[start:start + n, 4] = b
        start += n
    frames = None
    if samples and samples[0].frame is not None:
        frames = torch.from_numpy(np.stack([s.frame for s in samples]))
    return EventBatch(torch.from_numpy(events), len(samples), frames)


class IndexSubset(Dataset[Sample]):
    """Given positional rows of a ShardDataset (a split/role), in order; for descriptor computation."""

    def __init__(self, dataset: ShardDataset, rows: Sequence[int] | np.ndarray):
        self.dataset = dataset
        self.rows = np.asarray(rows, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> Sample:
        return self.dataset[int(self.rows[i])]


class TrainingTuple(NamedTuple):
    """A training tuple: query, best positive, hard negatives (positional rows of the ShardSet)."""

    query: int
    positive: int
    negatives: tuple[int, ...]


@dataclass(frozen=True)
class Augment:
    """Training-time jitter of one bin: a random translation of up to ``shift_px`` sensor pixels in x and y
    (events pushed off the sensor are lost, a frame is shifted with zero fill), then each event dropped with
    probability ``drop``. Every bin of a tuple gets its own draw, so the network sees the same place from
    slightly different viewpoints and event densities (a few hundred training places are easy to memorise)."""

    shift_px: int = 0
    drop: float = 0.0

    @property
    def active(self) -> bool:
        return self.shift_px > 0 or self.drop > 0

    def __call__(self, sample: Sample, sensor_size: tuple[int, int], rng: np.random.Generator) -> Sample:
        events, frame = sample.events, sample.frame
        dx, dy = (int(v) for v in rng.integers(-self.shift_px, self.shift_px + 1, 2)) if self.shift_px else (0, 0)
        width, height = sensor_size
        keep = np.ones(len(events), dtype=bool)
        if dx or dy:
            events = events.copy()
            events[:, 0] += dx
            events[:, 1] += dy
            keep &= (events[:, 0] >= 0) & (events[:, 0] < width) & (events[:, 1] >= 0) & (events[:, 1] < height)
            if frame is not None:
                frame = _shift_image(frame, dx, dy)
        if self.drop > 0:
            keep &= rng.random(len(events)) >= self.drop
        return Sample(sample.index, events[keep], frame)


def _shift_image(image: np.ndarray, dx: int, dy: int) -> np.ndarray:
    out = np.zeros_like(image)
    h, w = image.shape
    out[max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)] = image[max(-dy, 0):h - max(dy, 0),
                                                                      max(-dx, 0):w - max(dx, 0)]
    return out


class TupleDataset(Dataset[list[Sample]]):
    """The bins of training tuples; with an active ``augment``, tuple ``i`` is jittered by a generator seeded
    with ``seed + [first + i]`` (``first``: the position of ``tuples[0]`` in its chunk), so a resumed run draws
    exactly what the interrupted one would have."""

    def __init__(self, dataset: ShardDataset, tuples: Sequence[TrainingTuple], augment: Augment | None = None,
                 seed: Sequence[int] = (), first: int = 0):
        self.dataset = dataset
        self.tuples = list(tuples)
        self.augment = augment if augment is not None and augment.active else None
        self.seed = list(seed)
        self.first = first

    def __len__(self) -> int:
        return len(self.tuples)

    def __getitem__(self, i: int) -> list[Sample]:
        tup = self.tuples[i]
        samples = [self.dataset[r] for r in (tup.query, tup.positive, *tup.negatives)]
        if self.augment is None:
            return samples
        rng = np.random.default_rng([*self.seed, self.first + i])
        return [self.augment(s, self.dataset.sensor_size, rng) for s in samples]


class TupleBatch(NamedTuple):
    """All bins of a batch of tuples in one EventBatch (query, positive, negatives of tuple 0, then tuple 1...)
    and the number of negatives of each tuple, to split the descriptors afterwards [paper appendix]."""

    batch: EventBatch
    negatives: tuple[int, ...]


def collate_tuples(items: Sequence[list[Sample]]) -> TupleBatch:
    flat = [s for item in items for s in item]
    return TupleBatch(collate_samples(flat), tuple(len(item) - 2 for item in items))
