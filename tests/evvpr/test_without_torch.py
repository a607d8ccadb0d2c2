"""Without the `train` extra the trainer's tests are reported as skipped, with the reason — not dropped."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BLOCK_TORCH = "import sys; sys.modules['torch'] = None; import pytest; sys.exit(pytest.main(sys.argv[1:]))"


def test_trainer_tests_are_skipped_with_a_reason_without_torch():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    result = subprocess.run([sys.executable, "-c", BLOCK_TORCH, str(ROOT / "tests" / "evvpr" / "test_losses.py"),
                             str(ROOT / "tests" / "evvpr" / "test_mining.py"), "-q", "-rs", "-p", "no:cacheprovider"],
                            capture_output=True, text=True, cwd=ROOT, env=env)
    assert result.returncode == 0, result.stdout[-2000:]
    assert "test_losses.py:3: the trainer's tests need the `train` extra (torch, torchvision, faiss)" in result.stdout
    summary = result.stdout.strip().splitlines()[-1]
    assert " passed, 1 skipped" in summary  # test_mining needs no torch and still runs
