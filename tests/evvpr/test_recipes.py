"""The experiment recipes (pipelines/recipes/): the two ablations run end to end at the tiny CI size; every
recipe is valid bash and refuses a missing dataset folder with one line."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pandas as pd
import pytest

RECIPES = Path(__file__).resolve().parents[2] / "pipelines" / "recipes"
ALL = ["mvsec.sh", "robotcar.sh", "transfer_ddd17.sh", "ablation_representation.sh", "ablation_backbone.sh"]


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    venv_bin = str(Path(__file__).resolve().parents[2] / ".venv" / "bin")
    env["PATH"] = venv_bin + os.pathsep + env.get("PATH", "")
    env.update(extra)
    return env


@pytest.mark.parametrize("name", ALL)
def test_recipe_is_valid_bash_and_checks_its_root(name: str, tmp_path: Path):
    subprocess.run(["bash", "-n", str(RECIPES / name)], check=True)
    missing = tmp_path / "no-such-root"
    result = subprocess.run(["bash", str(RECIPES / name), str(missing), str(tmp_path / "out")], env=_env(),
                            capture_output=True, text=True)
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1] == f"Error: {missing}: no such dataset folder"


@pytest.mark.slow
def test_ablations_at_tiny_size(tmp_path: Path):
    """Both ablation recipes with --tiny on one small tiny dataset: every representation / backbone is
    trained and evaluated, and the tables and charts are written."""
    from evprep.synth.tiny import make_tiny_dataset

    shards = make_tiny_dataset(tmp_path / "tiny", laps=0.5)
    env = _env(PREPARED_SHARDS=str(shards))
    for recipe, prefix, methods in (
        ("ablation_representation.sh", "ablation-representation", ["EF", "EVG", "4CH", "EST"]),
        ("ablation_backbone.sh", "ablation-backbone", ["vgg16", "alexnet", "resnet18", "resnet34", "resnet50"]),
    ):
        out = tmp_path / prefix
        result = subprocess.run(["bash", str(RECIPES / recipe), "--tiny", str(out)], env=env, capture_output=True,
                                text=True)
        assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
        table = pd.read_csv(out / f"{prefix}.csv", index_col=0)
        assert list(table.index) == methods
        assert list(table.columns) == ["trav0", "trav1", "all"]
        assert ((table >= 0) & (table <= 100)).all().all()
        assert (out / f"{prefix}.md").read_text().startswith("**Recall@1 (%), φ = 20 m**")
        assert (out / f"{prefix}.png").stat().st_size > 5000
        assert result.stdout.splitlines()[-1].startswith(f"wrote {out}/{prefix}.csv")
