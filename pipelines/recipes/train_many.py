"""Train and evaluate several variants of one configuration in one process (the ablation recipes).

    python pipelines/recipes/train_many.py SHARDS RUNS_DIR --config FILE [--set k=v ...] [--device cpu]
        --variant NAME=section.key=value [--variant ...]

Each variant is ``evvpr train SHARDS --out RUNS_DIR/NAME --config FILE --set ... --set section.key=value``
followed by ``evvpr eval`` on the test split, skipped when already done (``RUNS_DIR/NAME/.done`` and
``eval-test/recalls.json``). One process for all variants: torch is imported once, not twice per variant.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import click

from evvpr.cli import main as evvpr_main


def run(args: list[str]) -> None:
    try:
        evvpr_main.main(args, prog_name="evvpr", standalone_mode=False)
    except click.ClickException as err:
        err.show()
        sys.exit(1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("shards")
    parser.add_argument("runs_dir", type=Path)
    parser.add_argument("--config", required=True)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--variant", action="append", required=True, metavar="NAME=section.key=value")
    opts = parser.parse_args()
    common = [f"--set={o}" for o in opts.overrides]
    for variant in opts.variant:
        name, sep, setting = variant.partition("=")
        if not sep or "=" not in setting:
            parser.error(f"--variant expects NAME=section.key=value, got {variant!r}")
        run_dir = opts.runs_dir / name
        if not (run_dir / ".done").is_file():  # without the marker a run was interrupted: start again
            shutil.rmtree(run_dir, ignore_errors=True)
            run(["train", opts.shards, "--out", str(run_dir), "--config", opts.config, *common, f"--set={setting}",
                 "--device", opts.device, "-q"])
            (run_dir / ".done").touch()
        if not (run_dir / "eval-test" / "recalls.json").is_file():
            run(["eval", str(run_dir), opts.shards, "--device", opts.device, "-q"])


if __name__ == "__main__":
    main()
