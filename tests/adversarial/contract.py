"""The error contract every evprep command keeps on damaged input, and a runner that checks it.

For every input a command either succeeds (exit 0, its outputs exist and read back) or fails with exit
status 1, exactly one line on stderr starting ``Error: ``, no traceback, and nothing published under a
final name (no partial leftovers either). Recoverable damage (``Expect.counts``) must succeed with the
exact number of events kept and the exact counts of what was skipped.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from click.testing import CliRunner

OK, ERROR, EITHER = "ok", "error", "either"


@dataclass(frozen=True)
class Expect:
    outcome: str = EITHER  # ok, error or either (random byte damage may hit bytes nobody reads)
    events: int | None = None  # exact events in the written recording (ok only)
    counts: dict[str, int] = field(default_factory=dict)  # exact skipped/repaired counts (ok only)
    message: str | None = None  # a substring the one error line must contain


@dataclass(frozen=True)
class Case:
    """One damaged input: ``make(samples, tmp)`` writes it and returns (argv, outputs the command writes)."""

    id: str
    kind: str  # truncation, flip, value, dtype, missing, topic, option, encoding, path
    make: Callable[[Any, Path], tuple[list[str], list[Path]]]
    expect: Expect = Expect()


@dataclass
class Outcome:
    case: str
    kind: str
    exit_code: int
    stderr: str
    problems: list[str]

    @property
    def passed(self) -> bool:
        return not self.problems


def _leftovers(outputs: list[Path]) -> list[Path]:
    found: list[Path] = []
    for out in outputs:
        found += [p for p in out.parent.glob(f"{out.name}.partial*")]
        found += [p for p in out.parent.glob(f".{out.name}.partial-*")]
        found += [p for p in out.parent.glob(f".{out.name}.old-*")]
    return found


def _check_output(out: Path, expect: Expect, problems: list[str]) -> None:
    if out.suffix != ".h5" or out.is_dir():
        return
    from evprep.recording import Recording

    try:
        with Recording(out) as rec:
            n, counts = rec.n_events, rec.counts
            t = rec.ms_to_idx
            if len(t) and int(t[-1]) != n:
                problems.append(f"ms_to_idx ends at {int(t[-1])}, not at the {n} events")
    except Exception as err:  # any failure to read back breaks the contract
        problems.append(f"the published {out.name} does not read back: {err}")
        return
    if expect.events is not None and n != expect.events:
        problems.append(f"kept {n} events, expected exactly {expect.events}")
    for key, value in expect.counts.items():
        if counts.get(key, 0) != value:
            problems.append(f"count {key} is {counts.get(key, 0)}, expected {value}")


def run_case(case: Case, samples: Any, tmp: Path) -> Outcome:
    from evprep.cli import main

    tmp.mkdir(parents=True, exist_ok=True)
    argv, outputs = case.make(samples, tmp)
    result = CliRunner().invoke(main, argv)
    stderr = result.stderr
    problems: list[str] = []
    code = result.exit_code
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        problems.append(f"raised {type(result.exception).__name__}: {result.exception}")
    if "Traceback" in stderr or "Traceback" in result.output:
        problems.append("printed a traceback")
    if code not in (0, 1):
        problems.append(f"exit status {code}")
    expect = case.expect
    if code == 1:
        lines = stderr.splitlines()
        if len(lines) != 1 or not lines[0].startswith("Error: "):
            problems.append(f"stderr is not one 'Error: ' line: {stderr!r}")
        if expect.message is not None and expect.message not in stderr:
            problems.append(f"the error does not say {expect.message!r}: {stderr.strip()!r}")
        published = [o for o in outputs if o.exists()]
        if published:
            problems.append(f"published {', '.join(p.name for p in published)} although it failed")
        if expect.outcome == OK:
            problems.append(f"failed on recoverable damage: {stderr.strip()}")
    elif code == 0:
        if expect.outcome == ERROR:
            problems.append("exit 0 on input that must be refused")
        for out in outputs:
            if not out.exists():
                problems.append(f"exit 0 but {out.name} was not written")
            else:
                _check_output(out, expect, problems)
    leftovers = _leftovers(outputs)
    if leftovers:
        problems.append(f"left {', '.join(p.name for p in leftovers)} behind")
    return Outcome(case.id, case.kind, code, stderr, problems)
