"""Recall@N on cases whose answer is known, including ties and queries without a true positive."""

import pytest

torch = pytest.importorskip("torch", reason="the trainer's tests need the `train` extra (torch, torchvision, faiss)")

import numpy as np  # noqa: E402

from evvpr.evaluate import rank_database, recall_at_n, recall_table  # noqa: E402


def test_recall_at_n_by_hand():
    ranked = np.array([[0, 1, 2], [2, 1, 0], [1, 2, 0], [0, 2, 1]])
    positives = [np.array([0]), np.array([0]), np.array([2]), np.array([], dtype=np.int64)]
    recalls, without = recall_at_n(ranked, positives, (1, 2, 3), "keep")
    assert without == 1
    # query 0 hit at rank 1, query 1 at rank 3, query 2 at rank 2, query 3 never (kept in the denominator)
    assert recalls == {1: pytest.approx(1 / 4), 2: pytest.approx(2 / 4), 3: pytest.approx(3 / 4)}
    dropped, _ = recall_at_n(ranked, positives, (1, 2, 3), "drop")
    assert dropped == {1: pytest.approx(1 / 3), 2: pytest.approx(2 / 3), 3: pytest.approx(1.0)}


def test_no_query_with_a_positive_when_dropping_gives_nan():
    recalls, without = recall_at_n(np.array([[0]]), [np.array([], dtype=np.int64)], (1,), "drop")
    assert without == 1 and np.isnan(recalls[1])


def test_ties_in_descriptor_distance_go_to_the_lower_database_position():
    db = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0]], dtype=np.float32)  # 1, 2, 3 identical
    q = np.array([[0.0, 1.0], [1.0, 0.0]], dtype=np.float32)
    ranked = rank_database(q, db, 3)
    assert ranked.tolist() == [[1, 2, 3], [0, 1, 2]]
    # a true positive tied with others at the boundary: position 3 is tied with 1 and 2 but ranked third
    recalls, _ = recall_at_n(ranked, [np.array([3]), np.array([0])], (1, 3), "keep")
    assert recalls == {1: pytest.approx(0.5), 3: pytest.approx(1.0)}


def test_recall_table_per_recording_with_positions():
    db_xy = np.array([[0, 0], [100, 0], [200, 0]], dtype=float)
    db_desc = np.eye(3, dtype=np.float32)
    q_xy = np.array([[5, 0], [100, 15], [500, 0]], dtype=float)  # the last has no database bin within 20 m
    q_desc = np.array([[1, 0, 0], [1, 0.1, 0], [0, 0, 1]], dtype=np.float32)  # query 1 retrieves bin 0 first
    table = recall_table(q_desc, db_desc, q_xy, db_xy, ["a", "a", "b"], 20.0, (1, 2), "keep").table
    rows = table.set_index("recording")
    assert rows.loc["a", "R@1"] == pytest.approx(50.0) and rows.loc["a", "R@2"] == pytest.approx(100.0)
    assert rows.loc["b", "without_positive"] == 1 and rows.loc["b", "R@2"] == 0.0
    assert rows.loc["all", "queries"] == 3 and rows.loc["all", "R@2"] == pytest.approx(200 / 3)
