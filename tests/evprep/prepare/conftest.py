"""The synthetic sample in every raw layout, written once per test session, and the sequential reference.

``evprep synth --preset tiny`` renders one short traversal (day1); copies of its raw files stand in for more
recordings (a dataset of several recordings is what ``prepare`` is for). The reference of each layout is
what the sequential commands make of the same files: ``evprep convert <kind>`` per recording, then
``evprep split`` with :data:`SPLIT_TOML`.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest
from click.testing import CliRunner

from evprep.cli import main

#: A split that works on 2.5 s (~20 m) of driving: 100 ms bins, 4 m cells, radii of a few metres.
SPLIT_TOML = """\
[split]
window = "time:100ms"
min_events = 10
min_speed_mps = 0.0
cell_m = 4.0
test_fraction = 0.4
lambda_m = 2.0
delta_m = 3.0
phi_m = 2.0
random_negatives = 5
hard_negatives = 2
shard_bins = 16
"""
COPIES = {"mvsec": ("day1", "day2"), "ddd17": ("day1", "day2"), "brisbane": ("day1", "day2"),
          "robotcar": ("day1", "day2", "day3")}


@dataclass(frozen=True)
class Sample:
    raw: Path  # raw/<format>/…
    config: Path
    work: Path

    def root(self, fmt: str) -> Path:
        return self.raw / fmt


def _copy(raw: Path, fmt: str, name: str) -> None:
    d = raw / fmt
    if fmt == "mvsec":
        for part in ("data", "gt"):
            shutil.copy(d / f"day1_{part}.bag", d / f"{name}_{part}.bag")
    elif fmt == "ddd17":
        shutil.copy(d / "day1.hdf5", d / f"{name}.hdf5")
    elif fmt == "brisbane":
        for ext in ("parquet", "nmea"):
            shutil.copy(d / f"day1.{ext}", d / f"{name}.{ext}")
    else:
        shutil.copytree(d / "day1", d / name)


@pytest.fixture(scope="session")
def sample(tmp_path_factory: pytest.TempPathFactory) -> Sample:
    from evprep.synth.sample import write_sample

    work = tmp_path_factory.mktemp("prepare-sample")
    # Rendered afresh every session (not kept in pytest's cache): a change to the synthetic world must reach
    # these tests, and a run without the cache plugin must work.
    raw = work / "raw"
    write_sample(raw, preset="tiny", formats=("mvsec", "ddd17", "robotcar", "brisbane"))
    for fmt, names in COPIES.items():
        for name in names[1:]:
            if not any((raw / fmt).glob(f"{name}*")):
                _copy(raw, fmt, name)
    # RobotCar's conditions file: the recordings are named <condition>-<traversal>.
    (raw / "robotcar" / "conditions.csv").write_text("".join(f"{n},day\n" for n in COPIES["robotcar"]))
    config = work / "split.toml"
    config.write_text(SPLIT_TOML)
    return Sample(raw, config, work)


def invoke(args: list[str], stderr: bool = False) -> tuple[int, str]:
    """Exit code and stdout + the ``Error:`` line (``stderr``: all of stderr too, warnings included)."""
    result = CliRunner().invoke(main, [str(a) for a in args])
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    if stderr:
        return result.exit_code, result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("Error:")]
    return result.exit_code, "".join(f"{line}\n" for line in [*result.stdout.splitlines(), *errors])


def sequential_convert(sample: Sample, fmt: str, out: Path) -> list[Path]:
    """``evprep convert <fmt>`` for every recording of the layout, as the old recipes did."""
    out.mkdir(parents=True, exist_ok=True)
    d = sample.root(fmt)
    recs = []
    for name in COPIES[fmt]:
        rec_name = f"day-{name}" if fmt == "robotcar" else name
        rec = out / f"{rec_name}.h5"
        args = {
            "mvsec": ["convert", "mvsec", d / f"{name}_data.bag", "--gt", d / f"{name}_gt.bag"],
            "ddd17": ["convert", "ddd17", d / f"{name}.hdf5"],
            "brisbane": ["convert", "brisbane", "--events", d / f"{name}.parquet", "--nmea", d / f"{name}.nmea"],
            "robotcar": ["convert", "robotcar", d / name],
        }[fmt]
        code, output = invoke([*args, "-o", rec, "-q"])
        assert code == 0, output
        recs.append(rec)
    return recs


@pytest.fixture(scope="session")
def reference(sample: Sample):
    """Shard checksums of the sequential commands, per layout (computed when a test first asks)."""
    cache: dict[str, dict[str, str]] = {}

    def get(fmt: str) -> dict[str, str]:
        if fmt not in cache:
            out = sample.work / "sequential" / fmt
            recs = sequential_convert(sample, fmt, out / "recordings")
            code, output = invoke(["split", *recs, "-o", out / "shards", "--config", sample.config, "-q"])
            assert code == 0, output
            cache[fmt] = shard_checksums(out / "shards")
        return cache[fmt]

    return get


def shard_checksums(shards: Path) -> dict[str, str]:
    """Shard file → sha256, from the manifest (what `evprep verify` checks)."""
    manifest = json.loads((shards / "manifest.json").read_text())
    return {s["path"]: s["sha256"] for s in manifest["shards"]}
