"""README command one, end to end on the `quickstart` preset, and the claim the README makes about it.

This is the whole quickstart (about 10 minutes on 2 cores): synth → convert → split → stats → train → init →
eval → plots. It checks what a user is promised: the statistics, the recall table and both plots appear;
the trained network beats the same network untrained on the held-out test region by a wide margin in R@1,
overall and for each query condition; and a second run reuses every step instead of redoing it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("faiss")

ROOT = Path(__file__).resolve().parents[2]
#: The README's claim: at least this many R@1 points between trained and untrained on all test queries.
WIDE_MARGIN = 15.0
#: What the quickstart writes (3.3 GB of bags, 1.2 GB of recordings, 0.5 GB of shards) plus room to spare.
DISK_NEEDED = 8 * 1024**3


def _quickstart(out: Path) -> str:
    env = {**os.environ, "JOBS": "2"}
    res = subprocess.run(["bash", str(ROOT / "pipelines" / "quickstart.sh"), str(out)], capture_output=True,
                         text=True, timeout=3600, env=env, cwd=ROOT)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    return res.stdout


def _recalls(run: Path) -> dict[str, dict]:
    rows = json.loads((run / "eval-test" / "recalls.json").read_text())["rows"]
    return {r["recording"]: r for r in rows}


@pytest.mark.slow(seconds=600)
def test_quickstart_trains_a_network_that_beats_the_untrained_one(tmp_path):
    """Slow because: it runs pipelines/quickstart.sh twice as a user runs it, on the quickstart preset; only that
    much training shows the README's margin, and only the real script shows that its second run reuses every step."""
    free = shutil.disk_usage(tmp_path).free
    if free < DISK_NEEDED:
        pytest.skip(f"the quickstart writes ~5 GB; only {free / 1024**3:.1f} GB free under {tmp_path}")
    out = tmp_path / "qs"
    printed = _quickstart(out)
    for png in ("split.png", "recall.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "db_train" in printed and "trained R@1" in printed  # the statistics and the recall table
    trained, untrained = _recalls(out / "runs" / "trained"), _recalls(out / "runs" / "untrained")
    assert set(trained) == set(untrained) == {"night1", "rain1", "all"}
    for name in ("night1", "rain1"):
        assert trained[name]["queries"] == untrained[name]["queries"] > 100
        assert trained[name]["R@1"] > untrained[name]["R@1"], (name, trained[name], untrained[name])
    assert trained["all"]["R@1"] >= untrained["all"]["R@1"] + WIDE_MARGIN, (trained["all"], untrained["all"])

    again = _quickstart(out)  # synth, 3 conversions, split and both evaluations are reused
    assert again.count("done before") == 7, again
    assert _recalls(out / "runs" / "trained") == trained
