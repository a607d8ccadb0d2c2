"""NetVLAD aggregation (Arandjelović et al.; the paper's §III-C) and its k-means initialisation.

Local descriptors are L2-normalised, softly assigned to K clusters by a 1×1 convolution + softmax, their
residuals to learnable centres summed per cluster, intra-normalised (per cluster) and finally L2-normalised;
the output has K·D entries."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


class NetVLAD(nn.Module):
    def __init__(self, clusters: int = 64, dim: int = 512, alpha: float = 100.0):
        super().__init__()
        self.clusters = clusters
        self.dim = dim
        self.alpha = alpha
        self.assign = nn.Conv2d(dim, clusters, kernel_size=1, bias=False)  # NetVLAD v1: no bias
        self.centroids = nn.Parameter(torch.rand(clusters, dim))

    @property
    def out_dim(self) -> int:
        return self.clusters * self.dim

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(B, D, h, w) → (B, K·D) with unit norm."""
        batch = features.shape[0]
        x = F.normalize(features, p=2, dim=1)
        soft = F.softmax(self.assign(x).flatten(2), dim=1)  # (B, K, M)
        flat = x.flatten(2)  # (B, D, M)
        # Σ_i a_ik (x_i − c_k) = (A Xᵀ)_k − c_k Σ_i a_ik, without the (B, K, D, M) residual tensor
        vlad = torch.bmm(soft, flat.transpose(1, 2)) - soft.sum(dim=2, keepdim=True) * self.centroids.unsqueeze(0)
        vlad = F.normalize(vlad, p=2, dim=2)  # intra-normalisation
        return F.normalize(vlad.reshape(batch, -1), p=2, dim=1)

    @torch.no_grad()
    def init_from_descriptors(self, descriptors: np.ndarray, *, seed: int = 0, niter: int = 100,
                              nredo: int = 1) -> float:
        """k-means (faiss) on L2-normalised local descriptors (n, D), then the NetVLAD v1 initialisation:
        centres = the k-means centroids, assignment weights = α · normalised centroids with
        α = −log(0.01) / mean(top-1 − top-2 similarity) [ref]. Returns α."""
        import faiss

        data = np.ascontiguousarray(descriptors, dtype=np.float32)
        data /= np.maximum(np.linalg.norm(data, axis=1, keepdims=True), 1e-12)
        if data.shape[0] < self.clusters:
            raise ValueError(f"k-means needs at least {self.clusters} local descriptors, got {data.shape[0]}")
        kmeans = faiss.Kmeans(self.dim, self.clusters, niter=niter, nredo=nredo, seed=seed, verbose=False)
        kmeans.train(data)
        centroids = kmeans.centroids.astype(np.float32)
        unit = centroids / np.maximum(np.linalg.norm(centroids, axis=1, keepdims=True), 1e-12)
        dots = np.sort(unit @ data.T, axis=0)[::-1]  # (K, n): per descriptor, similarities high to low
        gap = float(np.mean(dots[0] - dots[1]))
        self.alpha = -math.log(0.01) / max(gap, 1e-6)
        self.centroids.copy_(torch.from_numpy(centroids))
        self.assign.weight.copy_(torch.from_numpy(self.alpha * unit)[:, :, None, None])
        return self.alpha
