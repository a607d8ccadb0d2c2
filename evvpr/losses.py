"""Triplet ranking loss [paper eq. 12]: Σ_j [d(q, p) − d(q, n_j) + m]_+ per tuple."""

from __future__ import annotations

import torch


def descriptor_distance(a: torch.Tensor, b: torch.Tensor, kind: str) -> torch.Tensor:
    """Row-wise distance: ``l2`` (the paper) or ``squared`` (the original NetVLAD)."""
    squared = ((a - b) ** 2).sum(dim=-1)
    if kind == "squared":
        return squared
    # the epsilon keeps the gradient finite when a = b (sqrt'(0) = ∞)
    return torch.sqrt(squared + 1e-12)


def triplet_ranking_loss(query: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, margin: float,
                         distance: str = "l2") -> torch.Tensor:
    """One tuple: query (dim,), positive (dim,), negatives (n, dim) → Σ_j [d(q,p) − d(q,n_j) + m]_+."""
    d_pos = descriptor_distance(query, positive, distance)
    d_neg = descriptor_distance(query.unsqueeze(0), negatives, distance)
    return torch.clamp(d_pos - d_neg + margin, min=0.0).sum()


def batch_loss(descriptors: torch.Tensor, negatives: tuple[int, ...], margin: float,
               distance: str = "l2") -> torch.Tensor:
    """Descriptors of a tuple batch laid out as (q, p, n_1..n_k) per tuple → mean over tuples of the per-tuple
    sums. Tuples without negatives contribute nothing (and are not counted in the mean)."""
    losses = []
    start = 0
    for count in negatives:
        q, p, n = descriptors[start], descriptors[start + 1], descriptors[start + 2:start + 2 + count]
        if count:
            losses.append(triplet_ranking_loss(q, p, n, margin, distance))
        start += 2 + count
    if not losses:
        return descriptors.sum() * 0.0  # keeps the graph (DDP needs every parameter used)
    return torch.stack(losses).mean()
