"""``evprep synth``: write the synthetic sample in the raw layouts."""

from __future__ import annotations

from pathlib import Path

import click

from evprep.cli.common import SEED


@click.command("synth")
@click.option("-o", "--output", "output", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder to write the sample into (one subfolder per format).")
@click.option("--preset", type=click.Choice(["tiny", "small", "quickstart", "full"]), default="quickstart",
              show_default=True, help="Size of the town and which traversals (docs/quickstart.md).")
@click.option("--seed", type=SEED, default=7, show_default=True, help="Seed of the town (the places).")
@click.option("--formats", default="mvsec", show_default=True, metavar="LIST",
              help="Comma-separated raw layouts to write: mvsec, ddd17, robotcar, brisbane.")
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Traversals rendered in parallel (one process each).")
def synth_cmd(output: Path, preset: str, seed: int, formats: str, jobs: int) -> None:
    """Generate the synthetic sample: traversals of one town in several conditions, in raw layouts."""
    from evprep.synth.sample import parse_formats, write_sample

    write_sample(output, preset=preset, seed=seed, formats=parse_formats(formats), jobs=jobs, log=click.echo)
