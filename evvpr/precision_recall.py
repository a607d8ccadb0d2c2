"""Top-1 precision–recall of a place-recognition result (no torch: `evvpr compare` uses it too)."""

from __future__ import annotations

import numpy as np


def precision_recall(distance: np.ndarray, correct: np.ndarray) -> dict[str, object]:
    """Precision–recall of top-1 matches (VPR-Bench style): each query's best match is accepted when its
    descriptor distance is ≤ a threshold τ; precision(τ) = correct accepted / accepted, recall(τ) = correct
    accepted / all the queries given. One point per distinct finite distance (tied queries are accepted
    together). ``auc``: trapezoidal area under precision over recall from recall 0 (the first point's
    precision held back to recall 0) to the last point; ``recall_at_100p``: the largest recall of a point with
    precision 1 (0 when the most confident match is wrong). Empty input → NaN."""
    distance = np.asarray(distance, dtype=np.float64)
    correct = np.asarray(correct, dtype=bool)
    n = len(distance)
    finite = np.isfinite(distance)
    if n == 0:
        return {"recall": [], "precision": [], "auc": float("nan"), "recall_at_100p": float("nan")}
    if not finite.any():
        return {"recall": [], "precision": [], "auc": 0.0, "recall_at_100p": 0.0}
    order = np.argsort(distance[finite], kind="stable")
    d, c = distance[finite][order], correct[finite][order]
    tp, accepted = np.cumsum(c), np.arange(1, len(d) + 1)
    last = np.r_[d[1:] != d[:-1], True]  # the last query of each run of tied distances
    recall, precision = tp[last] / n, tp[last] / accepted[last]
    xs, ys = np.r_[0.0, recall], np.r_[precision[0], precision]
    auc = float(np.sum((xs[1:] - xs[:-1]) * (ys[1:] + ys[:-1]) / 2))
    perfect = recall[precision == 1.0]
    return {"recall": recall.tolist(), "precision": precision.tolist(), "auc": auc,
            "recall_at_100p": float(perfect.max()) if len(perfect) else 0.0}


__all__ = ["precision_recall"]
