"""Every damaged input of the table keeps the error contract (tests/adversarial/contract.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.adversarial.cases import all_cases
from tests.adversarial.contract import run_case

CASES = all_cases()
ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_the_contract_holds(case, samples, tmp_path):
    outcome = run_case(case, samples, tmp_path)
    assert outcome.passed, f"{case.id}: " + "; ".join(outcome.problems) + f" (stderr: {outcome.stderr.strip()!r})"


#: A seeded sample of the table run as real processes: what C libraries print straight to the stderr file
#: descriptor (libpng, HDF5) is invisible to CliRunner but not to a user.
PROCESS_SAMPLE = [CASES[k] for k in np.random.default_rng(15).choice(len(CASES), 5, replace=False).tolist()] + [
    next(c for c in CASES if c.id.startswith("robotcar:stereo/centre/*.png payload"))]


@pytest.mark.slow(seconds=2)
@pytest.mark.parametrize("case", PROCESS_SAMPLE, ids=[c.id for c in PROCESS_SAMPLE])
def test_the_contract_holds_in_a_real_process(case, samples, tmp_path):
    """Slow because: each case runs `python -m evprep` as a real process, so what C libraries (libpng, HDF5) print
    straight to the stderr file descriptor is seen; the CliRunner test above cannot see it."""
    argv, outputs = case.make(samples, tmp_path)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "evprep", *argv], capture_output=True, text=True, env=env,
                          timeout=300)
    assert done.returncode in (0, 1), done.stderr
    assert "Traceback" not in done.stderr
    if done.returncode == 1:
        lines = done.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith("Error: "), done.stderr
        assert not any(o.exists() for o in outputs)
    else:
        assert not [line for line in done.stderr.splitlines() if not line.startswith("Warning: ")], done.stderr
