"""Positive and hard-negative mining over a descriptor cache (docs/trainer.md), as pure functions plus a
small stateful Miner that remembers each query's previous hard negatives.

Indices here are positions in the training database arrays (``db_xy``, ``db_desc``); the trainer maps them
to shard rows."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree


def neighbours_within(query_xy: np.ndarray, db_xy: np.ndarray, radius: float) -> list[np.ndarray]:
    """For each query (Q, 2) the sorted database positions (D, 2) within ``radius`` metres (inclusive)."""
    if len(db_xy) == 0:
        return [np.empty(0, dtype=np.int64) for _ in range(len(query_xy))]
    tree = cKDTree(np.asarray(db_xy, dtype=np.float64))
    found = tree.query_ball_point(np.asarray(query_xy, dtype=np.float64), r=radius)
    return [np.array(sorted(f), dtype=np.int64) for f in found]


def pairwise_distance(query: np.ndarray, others: np.ndarray, kind: str) -> np.ndarray:
    """Distances from one descriptor (dim,) to rows of ``others`` (n, dim): ``l2`` or ``squared`` L2."""
    diff = others.astype(np.float32, copy=False) - query.astype(np.float32, copy=False)[None, :]
    squared = np.einsum("ij,ij->i", diff, diff)
    return squared if kind == "squared" else np.sqrt(squared)


def best_positive(query_desc: np.ndarray, positive_desc: np.ndarray) -> int:
    """Position (in ``positive_desc``) of the potential positive nearest in descriptor space [paper eq. 9];
    ties go to the first."""
    if len(positive_desc) == 0:
        raise ValueError("a query without potential positives has no best positive")
    return int(np.argmin(pairwise_distance(query_desc, positive_desc, "squared")))


def select_hard_negatives(positive_distance: float, negative_distance: np.ndarray, candidates: np.ndarray,
                          margin: float, count: int) -> np.ndarray:
    """Candidates that violate the margin, d(q, n) ≤ d(q, p) + m [paper eq. 11], nearest first (stable for
    ties), at most ``count`` [paper: n_neg]. Distances are whatever kind the caller chose."""
    negative_distance = np.asarray(negative_distance)
    violating = np.flatnonzero(negative_distance <= positive_distance + margin)
    order = violating[np.argsort(negative_distance[violating], kind="stable")]
    return np.asarray(candidates)[order[:count]]


def sample_negatives(rng: np.random.Generator, n_db: int, not_negative: np.ndarray, count: int,
                     previous: np.ndarray | None = None) -> np.ndarray:
    """``count`` random database positions beyond δ (outside ``not_negative``), plus the query's previous
    hard negatives [ref]; unique, in ascending order."""
    allowed = np.ones(n_db, dtype=bool)
    allowed[not_negative] = False
    pool = np.flatnonzero(allowed)
    chosen = rng.choice(pool, size=min(count, len(pool)), replace=False) if len(pool) else pool
    if previous is not None and len(previous):
        chosen = np.concatenate([chosen, previous[allowed[previous]]])
    return np.unique(chosen).astype(np.int64)


@dataclass(frozen=True)
class Mined:
    """A mined tuple in database positions; ``negatives`` empty means the query contributes no loss."""

    query: int
    positive: int
    negatives: np.ndarray
    positive_distance: float


@dataclass
class Miner:
    """Mines tuples for training queries against cached database descriptors.

    ``positives[q]``: database positions within λ of query q; ``not_negatives[q]``: within δ. The margin test
    uses ``violation`` distances (``squared`` per the paper's eq. 11, or ``l2``)."""

    positives: Sequence[np.ndarray]
    not_negatives: Sequence[np.ndarray]
    n_db: int
    random_negatives: int
    hard_negatives: int
    margin: float
    violation: str = "squared"
    previous: dict[int, np.ndarray] = field(default_factory=dict)

    def mine(self, query: int, query_desc: np.ndarray, db_desc: np.ndarray, rng: np.random.Generator) -> Mined:
        pos = self.positives[query]
        pos_dist = pairwise_distance(query_desc, db_desc[pos], self.violation)
        best = int(np.argmin(pos_dist))
        candidates = sample_negatives(rng, self.n_db, self.not_negatives[query], self.random_negatives,
                                      self.previous.get(query))
        neg_dist = pairwise_distance(query_desc, db_desc[candidates], self.violation)
        hard = select_hard_negatives(float(pos_dist[best]), neg_dist, candidates, self.margin, self.hard_negatives)
        self.previous[query] = hard
        return Mined(query, int(pos[best]), hard, float(pos_dist[best]))


def plan_chunks(queries: np.ndarray, cache_refresh: int) -> list[np.ndarray]:
    """The epoch's queries in consecutive chunks of ``cache_refresh``: the cache is refreshed before each."""
    return [queries[i:i + cache_refresh] for i in range(0, len(queries), cache_refresh)]
