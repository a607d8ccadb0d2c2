"""NetVLAD aggregation (Arandjelović et al.; the paper's §III-C) and its k-means initialisation.

Local descriptors are L2-normalised, softly assigned to K clusters by a 1×1 convolution + softmax, their
residuals to learnable centres summed per cluster, intra-normalised (per cluster) and finally L2-normalised;
the output has K·D entries.

Two forms of the soft assignment (``model.netvlad_init``):

- ``paper``: the paper's eq. 7, a 1×1 convolution **with** bias: a_k(x) = softmax_k(w_kᵀx + b_k), started at
  w_k = 2α c_k, b_k = −α‖c_k‖², which is exactly softmax_k(−α‖x − c_k‖²) (the ‖x‖² term cancels);
- ``v1``: the NetVLAD reference code's "v1" form [ref]: no bias, w_k = α c_k/‖c_k‖ (a_k = softmax of α times
  the cosine similarity to the centre).

Both pick α the same way, so that on average the nearest centre gets 100× the weight of the second nearest
[ref]: v1 on cosine similarities, paper on squared distances (for unit centres the two give the same w)."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

NETVLAD_FORMS = ("paper", "v1")


def assignment_parameters(centroids: np.ndarray, data: np.ndarray, form: str) -> tuple[float, np.ndarray,
                                                                                       np.ndarray | None]:
    """(α, weight (K, D), bias (K,) or None) of the soft assignment started from k-means ``centroids`` (K, D)
    on the L2-normalised local descriptors ``data`` (n, D).

    α = −log(0.01) / mean gap between the best and second-best centre of each descriptor: the gap in cosine
    similarity for ``v1`` [ref], in squared distance ‖x − c‖² for ``paper`` (eq. 7's exponent)."""
    if form not in NETVLAD_FORMS:
        raise ValueError(f"form must be one of {', '.join(NETVLAD_FORMS)}, got {form!r}")
    centroids = np.asarray(centroids, dtype=np.float64)
    data = np.asarray(data, dtype=np.float64)
    if form == "v1":
        unit = centroids / np.maximum(np.linalg.norm(centroids, axis=1, keepdims=True), 1e-12)
        similarity = np.sort(unit @ data.T, axis=0)[::-1]  # (K, n): per descriptor, high to low
        gap = float(np.mean(similarity[0] - similarity[1]))
        alpha = -math.log(0.01) / max(gap, 1e-6)
        return alpha, (alpha * unit).astype(np.float32), None
    # ‖x − c‖² = ‖x‖² − 2 xᵀc + ‖c‖², without the (n, K, D) difference tensor
    squared = (data ** 2).sum(axis=1)[:, None] - 2.0 * data @ centroids.T + (centroids ** 2).sum(axis=1)[None, :]
    nearest = np.sort(squared, axis=1)
    gap = float(np.mean(nearest[:, 1] - nearest[:, 0]))
    alpha = -math.log(0.01) / max(gap, 1e-6)
    weight = 2.0 * alpha * centroids
    bias = -alpha * (centroids ** 2).sum(axis=1)
    return alpha, weight.astype(np.float32), bias.astype(np.float32)


class NetVLAD(nn.Module):
    def __init__(self, clusters: int = 64, dim: int = 512, alpha: float = 100.0, form: str = "v1"):
        super().__init__()
        if form not in NETVLAD_FORMS:
            raise ValueError(f"form must be one of {', '.join(NETVLAD_FORMS)}, got {form!r}")
        self.clusters = clusters
        self.dim = dim
        self.alpha = alpha
        self.form = form
        # eq. 7 has a trainable bias b_k; the v1 reference form has none
        self.assign = nn.Conv2d(dim, clusters, kernel_size=1, bias=form == "paper")
        self.centroids = nn.Parameter(torch.rand(clusters, dim))

    @property
    def out_dim(self) -> int:
        return self.clusters * self.dim

    def soft_assignment(self, x: torch.Tensor) -> torch.Tensor:
        """(B, D, h, w) L2-normalised local descriptors → (B, K, M) soft assignment ā_k(x_i) (eq. 7)."""
        return F.softmax(self.assign(x).flatten(2), dim=1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(B, D, h, w) → (B, K·D) with unit norm."""
        batch = features.shape[0]
        x = F.normalize(features, p=2, dim=1)
        soft = self.soft_assignment(x)  # (B, K, M)
        flat = x.flatten(2)  # (B, D, M)
        # Σ_i a_ik (x_i − c_k) = (A Xᵀ)_k − c_k Σ_i a_ik, without the (B, K, D, M) residual tensor
        vlad = torch.bmm(soft, flat.transpose(1, 2)) - soft.sum(dim=2, keepdim=True) * self.centroids.unsqueeze(0)
        vlad = F.normalize(vlad, p=2, dim=2)  # intra-normalisation
        return F.normalize(vlad.reshape(batch, -1), p=2, dim=1)

    @torch.no_grad()
    def init_from_descriptors(self, descriptors: np.ndarray, *, seed: int = 0, niter: int = 100,
                              nredo: int = 1) -> float:
        """k-means (faiss) on L2-normalised local descriptors (n, D): the centres are the k-means centroids,
        the assignment starts from them in this module's form (:func:`assignment_parameters`). Returns α."""
        import faiss

        data = np.ascontiguousarray(descriptors, dtype=np.float32)
        data /= np.maximum(np.linalg.norm(data, axis=1, keepdims=True), 1e-12)
        if data.shape[0] < self.clusters:
            raise ValueError(f"k-means needs at least {self.clusters} local descriptors, got {data.shape[0]}")
        kmeans = faiss.Kmeans(self.dim, self.clusters, niter=niter, nredo=nredo, seed=seed, verbose=False)
        kmeans.train(data)
        centroids = kmeans.centroids.astype(np.float32)
        self.alpha, weight, bias = assignment_parameters(centroids, data, self.form)
        self.centroids.copy_(torch.from_numpy(centroids))
        self.assign.weight.copy_(torch.from_numpy(weight)[:, :, None, None])
        if bias is not None:
            self.assign.bias.copy_(torch.from_numpy(bias))
        return self.alpha
