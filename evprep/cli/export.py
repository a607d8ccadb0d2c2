"""``evprep export``: shard directories → layouts other VPR tools read (evprep/export.py)."""

from __future__ import annotations

from pathlib import Path

import click

from evprep.cli.common import ErrorReportingGroup, overwrite_option, quiet_option
from evprep.manifest import SPLITS


@click.group("export", cls=ErrorReportingGroup)
def export_cmd() -> None:
    """Export a shard directory for other VPR codebases."""


@export_cmd.command("vg")
@click.argument("shards", type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder to write (OUT/images/{train,test}/{database,queries}/@E@N@...@.png).")
@click.option("--representation", type=click.Choice(["ef", "count", "frames"]), default="ef", show_default=True,
              help="ef: event frame as RGB (red ON, blue OFF); count: event counts as grey; frames: the intensity "
                   "frames.")
@click.option("--split", "splits", type=click.Choice(SPLITS), multiple=True,
              help="Split(s) to export (repeatable; default both).")
@overwrite_option
@quiet_option
def export_vg_cmd(shards: Path, output: Path, representation: str, splits: tuple[str, ...], overwrite: bool,
                  quiet: bool) -> None:
    """Write SHARDS as images in the gmberton VPR-benchmark layout (UTM position in the file names)."""
    from evprep.errors import ShardError
    from evprep.export import export_vg

    if not shards.is_dir():
        raise ShardError("no such shard directory", path=shards)
    summary = export_vg(shards, output, representation=representation, splits=splits or SPLITS,
                        overwrite=overwrite, progress=not quiet)
    for line in summary.lines():
        click.echo(line)
