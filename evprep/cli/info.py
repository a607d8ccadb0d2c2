"""``evprep info``: summarise a recording file or a shard directory."""

from __future__ import annotations

from pathlib import Path

import click

from evprep.cli.common import existing_file


@click.command("info")
@click.argument("file", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def info_cmd(file: Path, as_json: bool) -> None:
    """Summarise a recording file: duration, events, poses, frames, CRS, distance, skipped items."""
    import json

    from evprep.info import format_summary, recording_summary

    if file.is_dir():  # a shard directory written by evprep split
        from evprep.cli.split import echo_shard_dir_info

        return echo_shard_dir_info(file, as_json)
    summary = recording_summary(existing_file(file, "recording file"))
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        for line in format_summary(summary):
            click.echo(line)
