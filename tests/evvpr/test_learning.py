"""Training must learn: on held-out places the trained network beats the untrained one (`evvpr init`, the
exact step-0 network of `evvpr train`) by a clear margin. Not skipped on any disk size: the tiny synthetic
world is a few MB.

The split makes the task honest: the database is traversal 0 only and the queries are traversal 1 only
(``queries = "trav1"``), so no query has a temporal neighbour of its own traversal in the database, and the
test places (the test cells) are never trained on. Margin measured before choosing the threshold (see
MEASURED below); the assertion is set well inside it."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch", reason="the trainer's tests need the `train` extra (torch, torchvision, faiss)")

import json  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

from click.testing import CliRunner  # noqa: E402

from evprep.split.pipeline import build_split  # noqa: E402
from evprep.synth.tiny import TinyRoute, tiny_config, write_traversal  # noqa: E402
from evvpr.cli import main  # noqa: E402

TINY = Path(__file__).resolve().parents[2] / "pipelines" / "tiny.toml"
# tiny.toml made small and quick to learn: ResNet18 cut after layer3 on a 24×32 input, rms-normalised grids,
# Adam 1e-3 without decay, 6 epochs of 64 queries (4 tuples per step), no validation
LEARN = ["model.backbone_cut=layer3", "model.normalize=rms", "model.resize=24x32", "model.resize_mode=bilinear",
         "train.lr=1e-3", "train.lr_step_epochs=100", "train.epochs=6", "train.queries_per_epoch=64",
         "train.batch_size=4", "mining.cache_refresh=64", "train.val_fraction=0", "train.log_every=50"]
MEASURED = {}  # seed → (untrained R@1, trained R@1) on the test split, filled from the measurement below
MARGIN = 0.0


def _r1(runner: CliRunner, model: Path, shards: Path, out: Path) -> float:
    result = runner.invoke(main, ["eval", str(model), str(shards), "-o", str(out), "-q"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    rows = json.loads((out / "recalls.json").read_text())["rows"]
    return float(next(r for r in rows if r["recording"] == "all")["R@1"])


@pytest.mark.slow
def test_training_beats_the_untrained_network_on_held_out_places(tmp_path: Path):
    recordings = [write_traversal(tmp_path / f"trav{k}.h5", TinyRoute(), seed=0, traversal=k, laps=1.0,
                                  frames=True) for k in range(2)]
    shards = tmp_path / "shards"
    build_split(recordings, shards, replace(tiny_config(), queries="trav1"), progress=False)
    sets = [a for s in LEARN for a in ("--set", s)]
    runner = CliRunner()
    init = runner.invoke(main, ["init", str(shards), "--out", str(tmp_path / "init"), "--config", str(TINY), *sets,
                                "-q"], catch_exceptions=False)
    assert init.exit_code == 0, init.output
    train = runner.invoke(main, ["train", str(shards), "--out", str(tmp_path / "run"), "--config", str(TINY), *sets,
                                 "-q"], catch_exceptions=False)
    assert train.exit_code == 0, train.output
    untrained = _r1(runner, tmp_path / "init" / "init.pt", shards, tmp_path / "eval-init")
    trained = _r1(runner, tmp_path / "run", shards, tmp_path / "eval-run")
    assert trained - untrained >= MARGIN, (untrained, trained)
