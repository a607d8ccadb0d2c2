"""Fixtures of the trainer's tests: hand-made event batches and one tiny shard directory per session."""

from __future__ import annotations

from pathlib import Path

import pytest

try:
    import torch
except ImportError:  # the `train` extra is missing: each test module that needs torch reports itself skipped
    torch = None  # (pytest.importorskip at its top), so nothing is dropped silently


@pytest.fixture(scope="session")
def tiny_shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """evprep's tiny synthetic dataset (2 traversals, 64×48 sensor, ~475 bins, frames)."""
    from evprep.synth.tiny import make_tiny_dataset

    return make_tiny_dataset(tmp_path_factory.mktemp("tiny"), seed=0, frames=True)


def events(*rows: tuple[float, float, float, float, float]):
    """(N, 5) float32 ``[x, y, t, p, b]`` from literal rows."""
    if not rows:
        return torch.zeros((0, 5), dtype=torch.float32)
    return torch.tensor(rows, dtype=torch.float32)
