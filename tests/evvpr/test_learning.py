"""The trainer learns: on held-out places the trained network beats the same network untrained by a wide
margin. Not skipped for any disk size (the shards are ~11 MB); about 2 minutes on 2 cores.

The world (:func:`evprep.synth.tiny.make_learning_dataset`) is built so that this is a fair test of learning
rather than of memory: the test places are never within δ of a training place; every training positive
pairs a day bin with a night bin (the night is contrast-inverted and noisier), so what the network must
learn is what stays the same across conditions; a place is a pattern that bins within λ share. Measured on
this machine (world seed 0, R@1 / R@5 of the 188 night test queries, untrained → trained): train.seed 0
57.4 → 88.8 / 75.0 → 98.4, seed 1 56.4 → 87.8 / 73.9 → 96.3, seed 2 56.4 → 89.4 / 69.1 → 97.3
(docs/trainer.md, "Does it learn?"); seed 0 with the repeatable EST backward (2026-12-17): 57.4 → 91.5 /
75.0 → 98.9. A trainer whose steps do nothing (train.lr=1e-9) scores R@1 43.6 / R@5
84.0: the BatchNorm statistics alone lower R@1 and raise R@5 by 9 points, so both margins are required.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("torch", reason="the trainer's tests need the `train` extra (torch, torchvision, faiss)")
pytest.importorskip("faiss", reason="the trainer's tests need the `train` extra (torch, torchvision, faiss)")

from click.testing import CliRunner

from evprep.synth.tiny import make_learning_dataset
from evvpr.cli import main

CONFIG = str(Path(__file__).resolve().parents[2] / "pipelines" / "learning.toml")
#: R@1 points the trained network must gain on the untrained one (the smallest gain measured was 31.4).
R1_MARGIN = 15.0
#: R@5 points (the smallest gain measured was 22.4).
R5_MARGIN = 10.0


def _run(*args: str) -> None:
    result = CliRunner().invoke(main, [*args, "-q"], catch_exceptions=False)
    assert result.exit_code == 0, result.output


def _test_recalls(out: Path) -> dict:
    rows = json.loads((out / "recalls.json").read_text())["rows"]
    return next(r for r in rows if r["recording"] == "all")


@pytest.mark.slow(seconds=52)
def test_training_beats_the_untrained_network_on_held_out_places(tmp_path):
    """Slow because: learning shows only after real training, about 500 optimiser steps (pipelines/learning.toml: 4
    epochs of 256 queries, 2 a step), and two evaluations; the few-step tests show that the weights change, not that
    held-out recall rises."""
    shards = str(make_learning_dataset(tmp_path / "world", seed=0))
    _run("init", shards, "--out", str(tmp_path / "untrained"), "--config", CONFIG)
    _run("train", shards, "--out", str(tmp_path / "trained"), "--config", CONFIG)
    _run("eval", str(tmp_path / "untrained" / "init.pt"), shards, "-o", str(tmp_path / "eval-untrained"))
    _run("eval", str(tmp_path / "trained"), shards, "-o", str(tmp_path / "eval-trained"))
    untrained, trained = _test_recalls(tmp_path / "eval-untrained"), _test_recalls(tmp_path / "eval-trained")
    assert trained["queries"] == untrained["queries"] > 150  # the night queries of the test region
    assert trained["R@1"] >= untrained["R@1"] + R1_MARGIN, (trained, untrained)
    assert trained["R@5"] >= untrained["R@5"] + R5_MARGIN, (trained, untrained)
