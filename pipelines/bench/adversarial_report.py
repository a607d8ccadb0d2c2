"""The figures of the error contract: how many damaged inputs the adversarial suite tries, and how many keep it.

Run: ``PYTHONPATH=$PWD .venv/bin/python pipelines/bench/adversarial_report.py [--out /tmp/evprep-adversarial]``

Builds the valid samples of tests/adversarial/samples.py, runs every case of tests/adversarial/cases.py
through the CLI (in-process, as the tests do) and prints, per kind of damage and in all: inputs tried,
inputs whose contract held (exit 0 with a readable output and, for recoverable damage, the exact counts;
or exit 1 with one ``Error:`` line, no traceback and nothing published), and how many of them ended in
each outcome. A failing case is printed with its problems. The kill -9 / SIGINT runs are in
tests/adversarial/test_interrupts.py (slow: two process starts per point).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tests.adversarial.cases import all_cases  # noqa: E402
from tests.adversarial.contract import run_case  # noqa: E402
from tests.adversarial.samples import build_samples  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("/tmp/evprep-adversarial"))
    args = parser.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    started = time.perf_counter()
    samples = build_samples(args.out / "samples")
    tried: Counter[str] = Counter()
    held: Counter[str] = Counter()
    outcomes: Counter[str] = Counter()
    failures = []
    for k, case in enumerate(all_cases()):
        outcome = run_case(case, samples, args.out / f"case{k:04d}")
        tried[case.kind] += 1
        outcomes["exit 0 (recovered or harmless)" if outcome.exit_code == 0 else
                 "one-line error" if outcome.exit_code == 1 else f"exit {outcome.exit_code}"] += 1
        if outcome.passed:
            held[case.kind] += 1
        else:
            failures.append(outcome)
        shutil.rmtree(args.out / f"case{k:04d}", ignore_errors=True)
    print(f"{'kind of damage':<14} {'tried':>6} {'contract held':>14}")
    for kind in sorted(tried):
        print(f"{kind:<14} {tried[kind]:>6} {held[kind]:>14}")
    print(f"{'all':<14} {sum(tried.values()):>6} {sum(held.values()):>14}")
    print("outcomes: " + ", ".join(f"{name} {n}" for name, n in outcomes.most_common()))
    for outcome in failures:
        print(f"FAILED {outcome.case}: {'; '.join(outcome.problems)}")
    print(f"({time.perf_counter() - started:.0f} s)")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
