"""Mining rules on hand-made positions and descriptors (training.md §5)."""

import numpy as np
import pytest

from evvpr.mining import (
    Miner,
    best_positive,
    neighbours_within,
    plan_chunks,
    sample_negatives,
    select_hard_negatives,
)

# database on a line: x = 0, 5, 10, 30, 50, 80 m; one query at x = 2
DB_XY = np.array([[0, 0], [5, 0], [10, 0], [30, 0], [50, 0], [80, 0]], dtype=float)
Q_XY = np.array([[2, 0]], dtype=float)


def test_positives_within_lambda_and_not_negatives_within_delta():
    assert neighbours_within(Q_XY, DB_XY, 10.0)[0].tolist() == [0, 1, 2]  # 10 m bin at 8 m: included
    assert neighbours_within(Q_XY, DB_XY, 25.0)[0].tolist() == [0, 1, 2]
    assert neighbours_within(Q_XY, DB_XY, 28.0)[0].tolist() == [0, 1, 2, 3]  # exactly 28 m: inclusive
    assert neighbours_within(Q_XY, DB_XY[:0], 10.0)[0].tolist() == []


def test_best_positive_is_nearest_in_descriptor_space_not_in_metres():
    q = np.array([1.0, 0.0])
    positives = np.array([[0.0, 1.0], [0.9, 0.1], [0.6, 0.8]])  # the geographically nearest is listed first
    assert best_positive(q, positives) == 1
    assert best_positive(q, np.array([[0.5, 0.5], [0.5, 0.5]])) == 0  # tie → first
    with pytest.raises(ValueError):
        best_positive(q, positives[:0])


def test_hard_negatives_are_the_violating_ones_nearest_first():
    # d(q,p) = 1.0, m = 0.5: violating means d(q,n) ≤ 1.5
    dist = np.array([2.0, 1.4, 0.3, 1.5, 1.51, 0.9])
    cand = np.array([10, 11, 12, 13, 14, 15])
    assert select_hard_negatives(1.0, dist, cand, 0.5, 10).tolist() == [12, 15, 11, 13]
    assert select_hard_negatives(1.0, dist, cand, 0.5, 2).tolist() == [12, 15]  # n_neg nearest
    assert select_hard_negatives(1.0, dist, cand, 0.0, 10).tolist() == [12, 15]
    assert select_hard_negatives(0.1, dist, cand, 0.1, 10).tolist() == []  # nothing violates: no loss


def test_random_negatives_avoid_delta_and_keep_previous_hard_ones():
    rng = np.random.default_rng(0)
    not_neg = np.array([0, 1, 2])
    for _ in range(20):
        s = sample_negatives(rng, 6, not_neg, 2)
        assert len(s) == 2 and set(s) <= {3, 4, 5}
    s = sample_negatives(rng, 6, not_neg, 1, previous=np.array([5, 1]))  # 1 is within δ now: dropped
    assert 5 in s and 1 not in s and len(s) in (1, 2)
    assert sorted(sample_negatives(rng, 6, not_neg, 100)) == [3, 4, 5]  # fewer available than asked


def test_miner_picks_best_positive_and_violating_negatives():
    positives = neighbours_within(Q_XY, DB_XY, 10.0)
    not_neg = neighbours_within(Q_XY, DB_XY, 25.0)
    db_desc = np.array([[0, 1], [1, 0.2], [0.7, 0.7], [1, 0.1], [-1, 0], [0.95, 0.3]], dtype=np.float32)
    q = np.array([1.0, 0.0], dtype=np.float32)
    miner = Miner(positives, not_neg, len(DB_XY), random_negatives=10, hard_negatives=2, margin=0.1,
                  violation="squared")
    mined = miner.mine(0, q, db_desc, np.random.default_rng(0))
    assert mined.positive == 1  # [1, 0.2]: d² = 0.04
    assert mined.positive_distance == pytest.approx(0.04)
    # negatives 3, 4, 5 have d² 0.01, 4, 0.0925: violating (≤ 0.14) are 3 and 5, nearest first
    assert mined.negatives.tolist() == [3, 5]
    assert miner.previous[0].tolist() == [3, 5]


def test_miner_reuses_previous_hard_negatives_even_when_not_resampled():
    positives = neighbours_within(Q_XY, DB_XY, 10.0)
    not_neg = neighbours_within(Q_XY, DB_XY, 25.0)
    db_desc = np.array([[0, 1], [1, 0.2], [0.7, 0.7], [-1, 0], [-1, 0], [0.95, 0.3]], dtype=np.float32)
    miner = Miner(positives, not_neg, 6, random_negatives=0, hard_negatives=2, margin=0.1,
                  previous={0: np.array([5])})
    mined = miner.mine(0, np.array([1.0, 0.0], dtype=np.float32), db_desc, np.random.default_rng(0))
    assert mined.negatives.tolist() == [5]  # no random sample at all, the remembered one still violates


def test_cache_refresh_chunks():
    chunks = plan_chunks(np.arange(10), 4)
    assert [c.tolist() for c in chunks] == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
    assert plan_chunks(np.arange(0), 4) == []
