"""The geographic split, database/query roles and positives: pure functions on arrays of positions.

Protocol (DESIGN §5, docs/split.md):

1. Every bin falls in a square cell of ``cell_m`` metres on the plane shared by all recordings, so the
   same place lands in the same cell on every traversal.
2. The cells are shuffled with the seed and taken into the test split, in that order, until the test
   split holds the requested fraction of the bins (as close as whole cells allow; at least one cell
   each side).
3. Training bins closer than ``buffer_m`` (≥ δ) to any test bin are removed. Afterwards the minimum
   train–test distance is measured (k-d tree) and must be at least the buffer: that is the guarantee
   the manifest records.
4. Inside each split, bins become queries at random (an exact fraction, seeded) or by recording.
5. A query has a positive when a database bin of its split lies within λ (train) or φ (test).

Everything is O(n log n): cells by integer floor, distances by scipy's k-d tree.
"""

from __future__ import annotations

import fnmatch
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from scipy.spatial import cKDTree

from evprep.errors import SplitError
from evprep.manifest import Role, Split


class SplitLabel(IntEnum):
    """The builder's label of a bin: its split, or removed by the buffer (never written to a file)."""

    TRAIN = 0
    TEST = 1
    REMOVED = -1

    @property
    def split(self) -> Split:
        if self is SplitLabel.REMOVED:
            raise ValueError("a removed bin has no split")
        return Split.TRAIN if self is SplitLabel.TRAIN else Split.TEST


def cell_keys(easting: np.ndarray, northing: np.ndarray, cell_m: float) -> np.ndarray:
    """(n, 2) int64 cell indices: floor(coordinate / cell_m) on the shared plane."""
    return np.column_stack([np.floor(np.asarray(easting) / cell_m), np.floor(np.asarray(northing) / cell_m)]).astype(
        np.int64
    )


def choose_test_cells(cells: np.ndarray, test_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Returns ``(unique_cells, is_test_cell)``; cells are shuffled and taken until the bin fraction is reached.

    Raises :class:`SplitError` when fewer than two cells hold bins (no split is possible).
    """
    unique, counts = np.unique(cells, axis=0, return_counts=True)
    if test_fraction >= 1.0:  # evaluation-only dataset: no training split, nothing to keep apart
        return unique, np.ones(len(unique), bool)
    if len(unique) < 2:
        raise SplitError(
            f"all {len(cells)} bins fall into {len(unique)} cell(s): no train/test split is possible",
            fix="smaller_cell")
    order = np.random.default_rng([seed, 0]).permutation(len(unique))
    cum = np.cumsum(counts[order])
    target = test_fraction * len(cells)
    # The number of cells whose bin total is nearest the target, leaving at least one cell for training.
    k = int(np.argmin(np.abs(cum - target))) + 1
    k = min(max(k, 1), len(unique) - 1)
    is_test = np.zeros(len(unique), bool)
    is_test[order[:k]] = True
    return unique, is_test


def nearest_distance(points: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest of ``others`` (inf when there are none)."""
    if len(others) == 0 or len(points) == 0:
        return np.full(len(points), np.inf)
    dist, _ = cKDTree(others).query(points, k=1)
    return np.asarray(dist, np.float64)


def apply_buffer(xy: np.ndarray, is_test: np.ndarray, buffer_m: float) -> np.ndarray:
    """Split labels (TRAIN, TEST, REMOVED): training bins closer than ``buffer_m`` to a test bin are removed."""
    labels = np.where(is_test, SplitLabel.TEST, SplitLabel.TRAIN).astype(np.int8)
    train = np.flatnonzero(~is_test)
    dist = nearest_distance(xy[train], xy[is_test])
    labels[train[dist < buffer_m]] = SplitLabel.REMOVED
    return labels


def min_train_test_distance(xy: np.ndarray, labels: np.ndarray) -> float:
    test, train = labels == SplitLabel.TEST, labels == SplitLabel.TRAIN
    return float(nearest_distance(xy[test], xy[train]).min(initial=np.inf))


def roles_random(labels: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """Exactly ``round(fraction · n)`` queries among each split's n bins, chosen with the seed."""
    roles = np.zeros(len(labels), np.int8)
    rng = np.random.default_rng([seed, 1])
    for split in (SplitLabel.TRAIN, SplitLabel.TEST):
        members = np.flatnonzero(labels == split)
        n_queries = int(round(fraction * len(members)))
        roles[rng.permutation(members)[:n_queries]] = Role.QUERY
    return roles


def recordings_matching(names: list[str], pattern: str) -> list[str]:
    return [name for name in names if fnmatch.fnmatchcase(name, pattern)]


def roles_by_recording(recording_of_bin: np.ndarray, names: list[str], pattern: str) -> np.ndarray:
    """Bins of recordings whose name matches the glob are queries, the others database."""
    query_codes = [k for k, name in enumerate(names) if fnmatch.fnmatchcase(name, pattern)]
    return np.isin(recording_of_bin, query_codes).astype(np.int8)


def positives(xy: np.ndarray, labels: np.ndarray, roles: np.ndarray, lambda_m: float, phi_m: float) -> np.ndarray:
    """True for database bins and for queries with a database bin of their split within λ (train) / φ (test)."""
    has = roles == Role.DATABASE
    for split, radius in ((SplitLabel.TRAIN, lambda_m), (SplitLabel.TEST, phi_m)):
        q = np.flatnonzero((labels == split) & (roles == Role.QUERY))
        db = (labels == split) & (roles == Role.DATABASE)
        has[q] = nearest_distance(xy[q], xy[db]) <= radius
    return has


@dataclass(frozen=True)
class SplitResult:
    labels: np.ndarray  # SplitLabel per bin
    roles: np.ndarray  # Role per bin (meaningless where REMOVED)
    has_positive: np.ndarray
    cells: np.ndarray  # (m, 2) cells holding bins
    cell_is_test: np.ndarray
    min_distance_m: float
    buffer_m: float

    @property
    def guarantee_holds(self) -> bool:
        return self.min_distance_m >= self.buffer_m  # inf (holds) when one split is empty


def split_bins(
    easting: np.ndarray,
    northing: np.ndarray,
    recording_of_bin: np.ndarray,
    recording_names: list[str],
    *,
    cell_m: float,
    test_fraction: float,
    buffer_m: float,
    queries: tuple[str, float, str],
    lambda_m: float,
    phi_m: float,
    seed: int,
) -> SplitResult:
    """The whole split for bins in canonical order; ``queries`` is ``(kind, fraction, glob)``."""
    xy = np.column_stack([np.asarray(easting, np.float64), np.asarray(northing, np.float64)])
    if len(xy) == 0:
        raise SplitError("no bins to split (every bin was dropped, or the recordings have no events)")
    cells = cell_keys(xy[:, 0], xy[:, 1], cell_m)
    unique, cell_is_test = choose_test_cells(cells, test_fraction, seed)
    _, inverse = np.unique(cells, axis=0, return_inverse=True)
    is_test = cell_is_test[inverse.ravel()]
    labels = apply_buffer(xy, is_test, buffer_m)
    if test_fraction < 1.0 and not (labels == SplitLabel.TRAIN).any():
        raise SplitError(f"the {buffer_m:g} m buffer around the test cells removes every training bin",
                         fix="larger_cell")
    kind, fraction, pattern = queries
    roles = (roles_random(labels, fraction, seed) if kind == "random"
             else roles_by_recording(np.asarray(recording_of_bin), recording_names, pattern))
    has = positives(xy, labels, roles, lambda_m, phi_m)
    result = SplitResult(labels, roles, has, unique, cell_is_test, min_train_test_distance(xy, labels), buffer_m)
    if not result.guarantee_holds:  # cannot happen by construction; checked because the claim is published
        raise SplitError(f"internal check failed: a test bin is {result.min_distance_m:.3f} m from a training "
                         f"bin, closer than the {buffer_m:g} m buffer")
    return result
