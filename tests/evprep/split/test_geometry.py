"""The geographic split as pure functions: hand-made cases with known answers, and non-overlap on random tracks.

The non-overlap check is brute force (every test bin against every training bin with numpy), independent
of the k-d tree the split itself uses.
"""

from __future__ import annotations

import numpy as np
import pytest

from evprep.errors import SplitError
from evprep.manifest import Role, Split
from evprep.split.geometry import (
    SplitLabel,
    apply_buffer,
    cell_keys,
    choose_test_cells,
    positives,
    roles_by_recording,
    roles_random,
    split_bins,
)

TRAIN, TEST, REMOVED = SplitLabel.TRAIN, SplitLabel.TEST, SplitLabel.REMOVED
DATABASE, QUERY = Role.DATABASE, Role.QUERY


def test_enums_keep_the_values_written_to_files() -> None:
    assert [int(r) for r in Role] == [0, 1] and [str(s) for s in Split] == ["train", "test"]
    assert f"{Split.TEST}/shard-00000.h5" == "test/shard-00000.h5"
    assert SplitLabel.TRAIN.split is Split.TRAIN and SplitLabel.TEST.split is Split.TEST
    with pytest.raises(ValueError, match="no split"):
        _ = SplitLabel.REMOVED.split
    # Arrays of codes compare with the enums as with the bare numbers they replace.
    assert (np.array([0, 1, 1], np.int8) == Role.QUERY).tolist() == [False, True, True]


def brute_min_distance(a: np.ndarray, b: np.ndarray) -> float:
    best = np.inf
    for lo in range(0, len(a), 512):
        d = np.sqrt(((a[lo : lo + 512, None, :] - b[None, :, :]) ** 2).sum(-1))
        best = min(best, float(d.min()))
    return best


def _split(xy: np.ndarray, rec: np.ndarray | None = None, **kw: object):
    rec = np.zeros(len(xy), np.int64) if rec is None else rec
    args = {"cell_m": 100.0, "test_fraction": 0.2, "buffer_m": 25.0, "queries": ("random", 0.25, ""),
            "lambda_m": 10.0, "phi_m": 20.0, "seed": 0, **kw}
    return split_bins(xy[:, 0], xy[:, 1], rec, [f"r{k}" for k in range(int(rec.max()) + 1)], **args)


# -- hand-made cases ----------------------------------------------------------------------------------


def test_cell_keys_floor_on_the_shared_plane() -> None:
    keys = cell_keys(np.array([0.0, 99.9, 100.0, -0.1]), np.array([0.0, 250.0, -100.0, 5.0]), 100.0)
    assert keys.tolist() == [[0, 0], [0, 2], [1, -1], [-1, 0]]


def test_one_cell_cannot_be_split() -> None:
    with pytest.raises(SplitError, match=r"all 3 bins fall into 1 cell\(s\): no train/test split is possible"):
        choose_test_cells(np.zeros((3, 2), np.int64), 0.2, 0)


def test_test_cells_reach_the_bin_fraction_nearest_whole_cells_allow() -> None:
    # 10 cells of 10 bins each: a fraction of 0.3 is exactly 3 cells, whatever the seed.
    cells = np.repeat(np.column_stack([np.arange(10), np.zeros(10)]), 10, axis=0).astype(np.int64)
    for seed in range(5):
        unique, is_test = choose_test_cells(cells, 0.3, seed)
        assert len(unique) == 10 and is_test.sum() == 3
    # At least one cell stays on each side.
    assert choose_test_cells(cells[:20], 0.99, 0)[1].sum() == 1
    assert choose_test_cells(cells[:20], 0.01, 0)[1].sum() == 1


def test_buffer_removes_training_bins_closer_than_the_buffer() -> None:
    # Bins every 5 m along a line; test from x = 100 on. Training bins at 80 (20 m) and 95 (5 m) go,
    # the one at 75 (exactly 25 m) stays: the guarantee is distance >= buffer.
    x = np.arange(0, 200, 5.0)
    xy = np.column_stack([x, np.zeros_like(x)])
    labels = apply_buffer(xy, x >= 100, 25.0)
    assert x[labels == REMOVED].tolist() == [80.0, 85.0, 90.0, 95.0]
    assert (labels[x >= 100] == TEST).all() and (labels[x <= 75] == TRAIN).all()


def test_roles_random_takes_an_exact_fraction_of_each_split() -> None:
    labels = np.array([TRAIN] * 40 + [TEST] * 12 + [REMOVED] * 5)
    roles = roles_random(labels, 0.25, seed=3)
    assert (roles[labels == TRAIN] == QUERY).sum() == 10
    assert (roles[labels == TEST] == QUERY).sum() == 3
    assert np.array_equal(roles, roles_random(labels, 0.25, seed=3))
    assert not np.array_equal(roles, roles_random(labels, 0.25, seed=4))


def test_roles_by_recording_glob() -> None:
    rec = np.array([0, 0, 1, 2, 2])
    roles = roles_by_recording(rec, ["day1", "night1", "night2"], "night*")
    assert roles.tolist() == [DATABASE, DATABASE, QUERY, QUERY, QUERY]


def test_positives_within_lambda_for_train_and_phi_for_test() -> None:
    # Train: a query 9.9 m and one 10.1 m from the only database bin; test: a query 19 m away.
    xy = np.array([[0.0, 0], [9.9, 0], [-10.1, 0], [1000, 0], [1019, 0], [1100, 0]])
    labels = np.array([TRAIN, TRAIN, TRAIN, TEST, TEST, TEST])
    roles = np.array([DATABASE, QUERY, QUERY, DATABASE, QUERY, QUERY])
    assert positives(xy, labels, roles, 10.0, 20.0).tolist() == [True, True, False, True, True, False]


def test_a_query_never_counts_a_database_bin_of_the_other_split() -> None:
    xy = np.array([[0.0, 0], [1.0, 0]])
    has = positives(xy, np.array([TRAIN, TEST]), np.array([DATABASE, QUERY]), 10.0, 20.0)
    assert has.tolist() == [True, False]


def test_buffer_that_removes_every_training_bin_is_refused() -> None:
    xy = np.column_stack([np.array([0.0, 10.0, 150.0]), np.zeros(3)])
    with pytest.raises(SplitError, match="buffer around the test cells removes every training bin"):
        _split(xy, test_fraction=0.66, buffer_m=500.0)


# -- random tracks ------------------------------------------------------------------------------------


def random_walk(rng: np.random.Generator, n: int) -> np.ndarray:
    heading = np.cumsum(rng.normal(0, 0.08, n))
    return np.cumsum(np.column_stack([np.cos(heading), np.sin(heading)]), axis=0) * 1.5


def loop_twice(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    a = np.linspace(0, 2 * np.pi, n // 2, endpoint=False)
    base = np.column_stack([300 * np.cos(a), 200 * np.sin(a)])
    one = base + rng.normal(0, 1.5, base.shape)
    two = np.roll(base, rng.integers(0, len(base)), axis=0) + rng.normal(0, 1.5, base.shape)
    return np.vstack([one, two]), np.repeat([0, 1], len(base))


def street_grid(rng: np.random.Generator, n: int) -> np.ndarray:
    # A Manhattan drive: random turns on a 80 m grid, revisiting streets.
    pts, pos, d = [], np.zeros(2), np.array([1.0, 0.0])
    while len(pts) < n:
        for _ in range(80):
            pos = pos + d * 2.0
            pts.append(pos.copy())
        d = [np.array(v) for v in ([1.0, 0], [-1.0, 0], [0, 1.0], [0, -1.0])][rng.integers(0, 4)]
    return np.array(pts[:n]) + rng.normal(0, 0.5, (n, 2))


def figure_eight(rng: np.random.Generator, n: int) -> np.ndarray:
    a = np.linspace(0, 4 * np.pi, n)
    return np.column_stack([400 * np.sin(a), 200 * np.sin(2 * a)]) + rng.normal(0, 1.0, (n, 2))


SHAPES = ("random_walk", "loop_twice", "street_grid", "figure_eight")


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("shape", SHAPES)
def test_no_test_bin_within_the_buffer_of_a_training_bin(shape: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    rec = None
    if shape == "loop_twice":
        xy, rec = loop_twice(rng, 3000)
    else:
        xy = {"random_walk": random_walk, "street_grid": street_grid, "figure_eight": figure_eight}[shape](rng, 3000)
    cell, buffer = [(50.0, 25.0), (100.0, 30.0), (75.0, 40.0)][seed]
    result = _split(xy, rec, cell_m=cell, buffer_m=buffer, test_fraction=0.25, seed=seed)
    train, test = xy[result.labels == TRAIN], xy[result.labels == TEST]
    assert len(train) and len(test)
    brute = brute_min_distance(test, train)
    assert brute >= buffer
    assert result.min_distance_m == pytest.approx(brute)
    # Cells are whole: a test cell holds only test bins, a training cell none.
    cells = cell_keys(xy[:, 0], xy[:, 1], cell)
    test_cells = {tuple(c) for c in result.cells[result.cell_is_test]}
    in_test_cell = np.array([tuple(c) in test_cells for c in cells])
    assert np.array_equal(in_test_cell, result.labels == TEST)


def test_two_traversals_put_the_same_place_in_the_same_split() -> None:
    xy, rec = loop_twice(np.random.default_rng(5), 4000)
    result = _split(xy, rec, cell_m=60.0)
    one, two = xy[rec == 0], xy[rec == 1]
    lab_one, lab_two = result.labels[rec == 0], result.labels[rec == 1]
    # Every test bin of traversal 1 has no training bin of traversal 2 within the buffer, and vice versa.
    assert brute_min_distance(one[lab_one == TEST], two[lab_two == TRAIN]) >= 25.0
    assert brute_min_distance(two[lab_two == TEST], one[lab_one == TRAIN]) >= 25.0
    # Both traversals contribute to both splits.
    for lab in (lab_one, lab_two):
        assert (lab == TEST).any() and (lab == TRAIN).any()


def test_split_is_deterministic_and_depends_on_the_seed() -> None:
    xy = random_walk(np.random.default_rng(9), 2000)
    a, b = _split(xy, seed=4), _split(xy, seed=4)
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.roles, b.roles)
    c = _split(xy, seed=5)
    assert not np.array_equal(a.labels, c.labels)


def test_test_fraction_is_close_to_the_request() -> None:
    xy = street_grid(np.random.default_rng(1), 5000)
    result = _split(xy, cell_m=50.0, test_fraction=0.2)
    assert abs((result.labels == TEST).mean() - 0.2) < 0.02
