"""evvpr compare (Table 3 layout, exact condition groups, refusals) and NetVLAD on frames end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from evvpr.cli import main


def _recalls(folder: Path, rows: list[dict], phi: float = 20.0, no_positive: str = "keep") -> Path:
    folder.mkdir(parents=True)
    (folder / "recalls.json").write_text(json.dumps({"phi_m": phi, "no_positive": no_positive, "rows": rows}))
    return folder


def _row(name: str, queries: int, without: int, *r: float) -> dict:
    return {"recording": name, "queries": queries, "without_positive": without,
            **{f"R@{n}": v for n, v in zip((1, 5), r, strict=True)}}


def test_table3_layout_and_exact_groups(tmp_path: Path):
    _recalls(tmp_path / "event" / "eval-test", [_row("cloud-1", 10, 0, 50.0, 90.0), _row("cloud-2", 30, 0,
                 100.0, 100.0), _row("night-1", 20, 0, 25.0, 50.0), _row("all", 60, 0, 2500 / 30, 280 / 3)])
    b = _recalls(tmp_path / "ss", [_row("cloud-1", 10, 0, 10.0, 20.0), _row("cloud-2", 30, 0, 20.0, 30.0),
                 _row("night-1", 20, 0, 5.0, 10.0), _row("all", 60, 0, 13.0, 23.0 + 1 / 3)])
    (b / "seqslam.json").write_text(json.dumps({"input": "frames"}))
    prefix = tmp_path / "out" / "table3"
    result = CliRunner().invoke(main, ["compare", str(tmp_path / "event"), "--seqslam", str(b), "-o", str(prefix),
                                       "--group", "cloud=cloud-*", "--group", "night=night-*",
                                       "--chart", str(tmp_path / "out" / "chart.png")])
    assert result.exit_code == 0, result.output
    wide = pd.read_csv(prefix.with_suffix(".csv"), index_col=0)
    assert list(wide.index) == ["event", "SeqSLAM"] and list(wide.columns) == ["cloud", "night", "all"]
    # cloud = (5 + 30) hits of 40 queries, not the mean of 50 % and 100 %
    assert wide.loc["event"].tolist() == [87.5, 25.0, 83.33]
    assert wide.loc["SeqSLAM"].tolist() == [17.5, 5.0, 13.0]
    long = pd.read_csv(tmp_path / "out" / "table3-long.csv")
    assert long[long["recording"] == "cloud"]["R@5"].tolist() == [97.5, 27.5]
    md = prefix.with_suffix(".md").read_text()
    assert md.startswith("**Recall@1 (%), φ = 20 m**\n\n| method | cloud | night | all |\n|---|---|---|---|\n"
                         "| event | 87.50 | 25.00 | 83.33 |\n| SeqSLAM | 17.50 | 5.00 | 13.00 |")
    assert "**Recall@5 (%), φ = 20 m**" in md
    assert (tmp_path / "out" / "chart.png").stat().st_size > 1000
    assert result.output.splitlines()[-1].startswith(f"wrote {prefix}.csv, {prefix}-long.csv, {prefix}.md, ")


def test_drop_groups_use_queries_with_positive(tmp_path: Path):
    from evvpr.compare import group_recordings, load_result

    folder = _recalls(tmp_path / "r", [_row("a", 10, 2, 50.0, 75.0), _row("b", 10, 0, 10.0, 10.0),
                                        _row("all", 20, 2, 5 / 18 * 100, 7 / 18 * 100)], no_positive="drop")
    grouped = group_recordings(load_result(str(folder)), [("ab", "*")])
    assert grouped.iloc[0]["R@1"] == pytest.approx(500 / 18)  # (4 + 1) hits of 18 queries with a positive


def test_refusals(tmp_path: Path):
    a = _recalls(tmp_path / "a", [_row("x", 10, 0, 50.0, 90.0), _row("all", 10, 0, 50.0, 90.0)])
    b = _recalls(tmp_path / "b", [_row("x", 10, 0, 50.0, 90.0), _row("all", 10, 0, 50.0, 90.0)], phi=60.0)
    c = _recalls(tmp_path / "c", [_row("x", 12, 0, 50.0, 90.0), _row("all", 12, 0, 50.0, 90.0)])
    runner = CliRunner()
    out = ["-o", str(tmp_path / "t")]
    r = runner.invoke(main, ["compare", str(a), str(b), *out])
    assert r.output == ("Error: the inputs were evaluated with different φ (a 20 m, b 60 m); pass --allow-mismatch "
                        "to compare anyway\n")
    r = runner.invoke(main, ["compare", str(a), str(c), *out])
    assert r.output == ("Error: c and a were evaluated on different queries (per-recording counts differ); pass "
                        "--allow-mismatch to compare anyway\n")
    assert runner.invoke(main, ["compare", str(a), str(c), "--allow-mismatch", *out]).exit_code == 0
    r = runner.invoke(main, ["compare", str(a), str(a), *out])
    assert r.output == "Error: two inputs have the same label (a, a); name them LABEL=PATH\n"
    assert runner.invoke(main, ["compare", f"first={a}", f"second={a}", *out]).exit_code == 0
    r = runner.invoke(main, ["compare", str(tmp_path), *out])
    assert r.output == (f"Error: {tmp_path}: no recalls.json here nor in eval-test/ (run `evvpr eval` or "
                        "`evvpr baseline seqslam` first)\n")
    r = runner.invoke(main, ["compare", str(a), "--group", "oops", *out])
    assert r.output == "Error: --group: expected LABEL=GLOB, got 'oops'\n"


@pytest.mark.slow(seconds=7)
def test_netvlad_on_frames_against_events_and_seqslam(tiny_shards: Path, tmp_path: Path):
    """The Table 3 comparison on the tiny dataset: Event-VPR (EST), NetVLAD on the shards' intensity frames
    (the same network with the frames representation), SeqSLAM; same queries, same φ.
    Slow because: it trains and evaluates two real networks and runs SeqSLAM; the table tests above read hand-written
    recalls.json files and cannot show that three real methods' outputs line up."""
    pytest.importorskip("torch", reason="training needs the `train` extra (torch, torchvision, faiss)")
    runner = CliRunner()
    tiny_toml = str(Path(__file__).parents[2] / "pipelines" / "tiny.toml")
    short = ["--config", tiny_toml, "--set", "train.max_steps=2", "--set", "train.epochs=1", "--set",
             "train.val_fraction=0", "--set", "train.kmeans_samples=500", "-q"]
    for name, extra in (("event-vpr", []), ("netvlad-frames", ["--set", "model.representation=frames"])):
        run = tmp_path / name
        r = runner.invoke(main, ["train", str(tiny_shards), "--out", str(run), *short, *extra])
        assert r.exit_code == 0, r.output
        r = runner.invoke(main, ["eval", str(run), str(tiny_shards), "-q"])
        assert r.exit_code == 0, r.output
    config = (tmp_path / "netvlad-frames" / "config.toml").read_text()
    assert 'representation = "frames"' in config
    r = runner.invoke(main, ["baseline", "seqslam", str(tiny_shards), "-o", str(tmp_path / "seqslam"), "-q"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(main, ["compare", str(tmp_path / "event-vpr"), str(tmp_path / "netvlad-frames"),
                             "--seqslam", str(tmp_path / "seqslam"), "-o", str(tmp_path / "table3")])
    assert r.exit_code == 0, r.output
    wide = pd.read_csv(tmp_path / "table3.csv", index_col=0)
    assert list(wide.index) == ["event-vpr", "netvlad-frames", "SeqSLAM"]
    assert list(wide.columns) == ["trav0", "trav1", "all"]
    assert ((wide >= 0) & (wide <= 100)).all().all()
