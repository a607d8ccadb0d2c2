"""Every damaged input of the table keeps the error contract (tests/adversarial/contract.py)."""

from __future__ import annotations

import pytest

from tests.adversarial.cases import all_cases
from tests.adversarial.contract import run_case

CASES = all_cases()


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_the_contract_holds(case, samples, tmp_path):
    outcome = run_case(case, samples, tmp_path)
    assert outcome.passed, f"{case.id}: " + "; ".join(outcome.problems) + f" (stderr: {outcome.stderr.strip()!r})"
