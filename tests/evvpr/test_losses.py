import pytest

torch = pytest.importorskip("torch", reason="the trainer's tests need the `train` extra (torch, torchvision, faiss)")

import math  # noqa: E402

from evvpr.losses import batch_loss, descriptor_distance, triplet_ranking_loss  # noqa: E402


def test_triplet_loss_by_hand():
    q = torch.tensor([0.0, 0.0])
    p = torch.tensor([3.0, 4.0])  # d = 5
    n = torch.tensor([[6.0, 8.0], [0.0, 5.05], [0.0, 4.0]])  # d = 10, 5.05, 4
    # [5 − 10 + 0.1]+ + [5 − 5.05 + 0.1]+ + [5 − 4 + 0.1]+ = 0 + 0.05 + 1.1
    assert float(triplet_ranking_loss(q, p, n, 0.1, "l2")) == pytest.approx(1.15, abs=1e-5)
    # squared: [25 − 100 + 0.1]+ + [25 − 25.5025 + 0.1]+ + [25 − 16 + 0.1]+ = 9.1
    assert float(triplet_ranking_loss(q, p, n, 0.1, "squared")) == pytest.approx(9.1, abs=1e-4)


def test_distance_kinds_and_finite_gradient_at_zero():
    a = torch.tensor([[1.0, 1.0]], requires_grad=True)
    assert float(descriptor_distance(a, torch.tensor([[1.0, 1.0]]), "l2").detach()) == pytest.approx(0.0, abs=1e-5)
    descriptor_distance(a, torch.tensor([[1.0, 1.0]]), "l2").sum().backward()
    assert torch.isfinite(a.grad).all()
    assert float(descriptor_distance(torch.zeros(2), torch.ones(2), "squared")) == 2.0
    assert float(descriptor_distance(torch.zeros(2), torch.ones(2), "l2")) == pytest.approx(math.sqrt(2))


def test_batch_loss_splits_by_tuple_and_averages():
    d = torch.tensor([
        [0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [2.0, 0.0],  # tuple 0: d_p = 1, negatives 1 and 2 → 0.1 + 0
        [0.0, 0.0], [0.0, 1.0], [0.0, 0.5],  # tuple 1: d_p = 1, negative 0.5 → 0.6
    ])
    assert float(batch_loss(d, (2, 1), 0.1, "l2")) == pytest.approx((0.1 + 0.6) / 2, abs=1e-5)
    assert float(batch_loss(d[:2], (0,), 0.1, "l2")) == 0.0  # no negatives: no loss, still a graph
