"""The ``evprep`` command line: thin commands over the library (DESIGN §2)."""

from __future__ import annotations

from pathlib import Path

import click

from evprep import __version__
from evprep.cli_common import (
    ErrorReportingGroup,
    compression_option,
    existing_file,
    frames_option,
    output_option,
    overwrite_option,
    quiet_option,
)
from evprep.cli_emulate import convert_robotcar, emulate_cmd
from evprep.cli_export import export_cmd
from evprep.cli_sources import convert_brisbane, convert_ddd17, convert_h5
from evprep.cli_split import plot_cmd, split_cmd, stats_cmd, verify_cmd


@click.group(cls=ErrorReportingGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="evprep")
def main() -> None:
    """Event-camera driving recordings → place-recognition datasets."""


@main.group(cls=ErrorReportingGroup)
def convert() -> None:
    """Convert a raw recording into an evprep recording file (.h5)."""


@convert.command("mvsec")
@click.argument("data", type=click.Path(path_type=Path))
@click.option("--gt", type=click.Path(path_type=Path), help="The matching <seq>_gt.bag / _gt.hdf5.")
@output_option("Recording file to write (.h5).")
@click.option("--camera", type=click.Choice(["left", "right"]), default="left", show_default=True)
@frames_option
@click.option("--events-topic", help="Default /davis/<camera>/events.")
@click.option("--image-topic", help="Default /davis/<camera>/image_raw.")
@click.option("--gps-topic", help="Default /gps/fix.")
@click.option("--pose-topic", help="Default /davis/left/pose (used when there is no GPS).")
@compression_option
@overwrite_option
@quiet_option
def convert_mvsec(
    data: Path, gt: Path | None, output: Path, camera: str, frames: bool, events_topic: str | None,
    image_topic: str | None, gps_topic: str | None, pose_topic: str | None, compression: str,
    overwrite: bool, quiet: bool,
) -> None:
    """Convert an MVSEC <seq>_data.bag (or .hdf5) with its _gt file."""
    from evprep.convert import convert as run_convert
    from evprep.sources.mvsec import open_mvsec

    existing_file(data, ".bag or .hdf5 file")
    if gt is not None:
        existing_file(gt, ".bag or .hdf5 file")
    source = open_mvsec(data, gt, camera=camera, events_topic=events_topic, image_topic=image_topic,
                        gps_topic=gps_topic, pose_topic=pose_topic)
    try:
        files = [data] + ([gt] if gt else [])
        summary = run_convert(source, output, frames=frames, codec=compression, overwrite=overwrite,
                              progress=not quiet, source_files=files)
    finally:
        source.close()
    for line in summary.lines():
        click.echo(line)


@main.command()
@click.argument("file", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def info(file: Path, as_json: bool) -> None:
    """Summarise a recording file: duration, events, poses, frames, CRS, distance, skipped items."""
    import json

    from evprep.info import format_summary, recording_summary

    if file.is_dir():  # a shard directory written by evprep split
        from evprep.cli_split import echo_shard_dir_info

        return echo_shard_dir_info(file, as_json)
    summary = recording_summary(existing_file(file, "recording file"))
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        for line in format_summary(summary):
            click.echo(line)


@main.command()
@click.option("-o", "--output", "output", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder to write the sample into (one subfolder per format).")
@click.option("--preset", type=click.Choice(["tiny", "small", "quickstart", "full"]), default="quickstart",
              show_default=True, help="Size of the town and which traversals (docs/quickstart.md).")
@click.option("--seed", type=int, default=7, show_default=True, help="Seed of the town (the places).")
@click.option("--formats", default="mvsec", show_default=True, metavar="LIST",
              help="Comma-separated raw layouts to write: mvsec, ddd17, robotcar, brisbane.")
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Traversals rendered in parallel (one process each).")
def synth(output: Path, preset: str, seed: int, formats: str, jobs: int) -> None:
    """Generate the synthetic sample: traversals of one town in several conditions, in raw layouts."""
    from evprep.synth.sample import parse_formats, write_sample

    write_sample(output, preset=preset, seed=seed, formats=parse_formats(formats), jobs=jobs, log=click.echo)


# -- commands that live in their own modules (one module per area) --------------------------------
for _command in (split_cmd, stats_cmd, verify_cmd, plot_cmd, emulate_cmd, export_cmd):
    main.add_command(_command)
for _command in (convert_ddd17, convert_brisbane, convert_h5, convert_robotcar):
    convert.add_command(_command)


if __name__ == "__main__":
    main()
