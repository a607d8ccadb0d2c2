"""The learnable EST voxel grid (Gehrig et al. 2019; the paper's event representation).

Each event (x, y, t, p), t ∈ [0, 1] inside its bin, adds t · k(t − c/(C−1)) to time channel c of its
polarity plane (``measure = "reference"``, the EST code [ref]), or p · k(t − c/(C−1)) with p = ±1 to time
channel c of a single C-channel grid (``measure = "paper"``, the paper's eq. 5 with its kernel learned), where
k is an MLP 1 → 30 → 30 → 1 with LeakyReLU(0.1), initialised to the trilinear
kernel: exactly (default, :func:`set_trilinear`) or by regression as the reference does
(:func:`fit_trilinear`). Output (B, 2C, H, W), the first C channels OFF, the last C ON [ref]; or (B, C, H, W)
for the paper's measure.

Two formulations of the same function:

- ``direct`` runs the MLP once per event and channel (N·C evaluations), as the reference does;
- ``table`` (default) runs the MLP on a dense grid of s over [−1, 1] with spacing h = 1/((C−1)·R) and
  interpolates linearly. Because every channel offset c/(C−1) is a multiple of h, an event's fractional
  table position is the same in every channel: one floor per event, then C gathers. Gradients reach the
  MLP through the table entries. The MLP is piecewise linear (LeakyReLU), so the interpolation is exact
  except in the table cells that contain one of its kinks; tests bound the difference.
"""

from __future__ import annotations

import torch
from torch import nn

from evvpr.batch import EventBatch
from evvpr.representations.grid import new_grid, split_events, trilinear_kernel


class KernelMLP(nn.Module):
    """k: R → R, 1 → 30 → 30 → 1, LeakyReLU(0.1) [paper: 2 hidden layers of 30; ref: activation]."""

    def __init__(self, hidden: int = 30, slope: float = 0.1):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(1, hidden), nn.LeakyReLU(slope), nn.Linear(hidden, hidden), nn.LeakyReLU(slope),
            nn.Linear(hidden, 1),
        )

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.net(s.unsqueeze(-1)).squeeze(-1)


@torch.no_grad()
def set_trilinear(mlp: KernelMLP, channels: int) -> None:
    """Set the MLP to exactly the trilinear kernel, instantly.

    With h = 1/(C−1) and LeakyReLU slope a: k(s) = [φ(s+h) − 2φ(s) + φ(s−h)] / ((1−a)·h), because the linear
    parts a·(s+h) − 2a·s + a·(s−h) cancel and what is left is (1−a)·(ReLU(s+h) − 2 ReLU(s) + ReLU(s−h)).
    Three first-layer units compute φ(s ± h), φ(s); one second-layer unit takes the combination plus 1 (so
    it is ≥ 1, inside the identity part of its LeakyReLU, never on the kink where its gradient would be
    arbitrary) and the output subtracts the 1 again. Every other unit keeps its random incoming weights and
    gets zero outgoing weights: it changes nothing now and can still learn."""
    first, second, last = mlp.net[0], mlp.net[2], mlp.net[4]
    slope = mlp.net[1].negative_slope
    h = 1.0 / (channels - 1)
    first.weight[:3, 0] = 1.0
    first.bias[:3] = torch.tensor([h, 0.0, -h])
    second.weight.zero_()
    second.bias.zero_()
    second.weight[0, :3] = torch.tensor([1.0, -2.0, 1.0]) / ((1.0 - slope) * h)
    second.bias[0] = 1.0
    last.weight.zero_()
    last.weight[0, 0] = 1.0
    last.bias.fill_(-1.0)


def fit_trilinear(mlp: KernelMLP, channels: int, *, steps: int = 1000, points: int = 2000, seed: int = 0) -> float:
    """Regress the MLP onto the trilinear kernel over [−1, 1] (Adam, 1e-2) [ref]; returns the final MSE.

    The sample points come from a private generator so that the fit does not consume the global RNG
    beyond the MLP's own initialisation."""
    generator = torch.Generator().manual_seed(seed)
    device = next(mlp.parameters()).device
    optimiser = torch.optim.Adam(mlp.parameters(), lr=1e-2)
    loss = torch.tensor(0.0)
    with torch.enable_grad():
        for _ in range(steps):
            s = (torch.rand(points, generator=generator) * 2 - 1).to(device)
            loss = torch.mean((mlp(s) - trilinear_kernel(s, channels)) ** 2)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
    return float(loss.detach())


class EST(nn.Module):
    def __init__(self, sensor_size: tuple[int, int], channels: int = 9, *, kernel: str = "table",
                 table_resolution: int = 256, learnable: bool = True, init: str = "exact", init_steps: int = 1000,
                 measure: str = "reference"):
        super().__init__()
        if kernel not in ("table", "direct"):
            raise ValueError(f"kernel must be 'table' or 'direct', got {kernel!r}")
        if measure not in ("reference", "paper"):
            raise ValueError(f"measure must be 'reference' or 'paper', got {measure!r}")
        self.width, self.height = sensor_size
        self.channels = channels
        self.kernel = kernel
        self.measure = measure
        self.resolution = table_resolution
        self.out_channels = 2 * channels if measure == "reference" else channels
        self.mlp = KernelMLP()
        if init == "exact":
            set_trilinear(self.mlp, channels)
        elif init == "regression":
            fit_trilinear(self.mlp, channels, steps=init_steps)
        elif init != "random":
            raise ValueError(f"init must be 'exact', 'regression' or 'random', got {init!r}")
        self.mlp.requires_grad_(learnable)
        steps = 2 * (channels - 1) * table_resolution
        self.register_buffer("table_s", torch.linspace(-1.0, 1.0, steps + 1), persistent=False)

    def forward(self, batch: EventBatch) -> torch.Tensor:
        x, y, t, p, b = split_events(batch.events)
        c_count, h, w = self.channels, self.height, self.width
        planes = self.out_channels
        grid = new_grid(batch.batch_size, planes, h, w, batch.events)
        t = t.float()
        if self.measure == "reference":
            # flat index of channel 0; channel c adds c·H·W (layout (B, 2, C, H, W), OFF plane first)
            base = x + w * y + (w * h * c_count) * p + (w * h * planes) * b
            weight = t  # the EST code's measure: the normalised timestamp
        else:
            base = x + w * y + (w * h * planes) * b
            weight = (2 * p - 1).float()  # eq. 5: the polarity ±1, one signed grid
        if self.kernel == "direct":
            for c in range(c_count):
                values = weight * self.mlp(t - c / (c_count - 1))
                grid.index_add_(0, base + w * h * c, values)
        else:
            table = self.mlp(self.table_s)
            step = (c_count - 1) * self.resolution  # table cells per unit of s
            u = (t + 1.0) * step  # table position of s = t (channel 0)
            lo = torch.clamp(u.floor(), max=table.numel() - 2)
            frac = u - lo
            lo = lo.long()
            for c in range(c_count):
                i = lo - c * self.resolution
                # index_select, not table[i]: the gradient of advanced indexing accumulates with atomic adds on
                # CPU threads (a different sum each run); index_select's backward sums in a fixed order
                values = weight * torch.lerp(table.index_select(0, i), table.index_select(0, i + 1), frac)
                grid.index_add_(0, base + w * h * c, values)
        return grid.view(batch.batch_size, planes, h, w)
