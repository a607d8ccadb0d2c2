"""``evprep convert mvsec | ddd17 | brisbane | h5``: one command per raw source (registered in :mod:`evprep.cli`)."""

from __future__ import annotations

from pathlib import Path

import click

from evprep.cli.common import (
    BoundedInt,
    FiniteFloat,
    compression_option,
    existing_file,
    frames_option,
    output_option,
    overwrite_option,
    quiet_option,
)
from evprep.errors import ConfigError


def _echo_summary(summary: object) -> None:
    for line in summary.lines():  # type: ignore[attr-defined]
        click.echo(line)


@click.command("mvsec")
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


@click.command("ddd17")
@click.argument("recording", type=click.Path(path_type=Path))
@output_option("Recording file to write (.h5).")
@frames_option
@click.option("--rotate180", is_flag=True, help="Turn events and frames of an upside-down camera (DDD20 Ford Focus).")
@compression_option
@overwrite_option
@quiet_option
def convert_ddd17(recording: Path, output: Path, frames: bool, rotate180: bool, compression: str, overwrite: bool,
                  quiet: bool) -> None:
    """Convert a DDD17/DDD20 rec<time>.hdf5 drive (events, APS frames, GPS)."""
    from evprep.convert import convert as run_convert
    from evprep.sources.ddd17 import Ddd17Source

    existing_file(recording, "DDD17/DDD20 rec<time>.hdf5 file")
    source = Ddd17Source(recording, progress=not quiet, rotate180=rotate180)
    try:
        summary = run_convert(source, output, frames=frames, codec=compression, overwrite=overwrite,
                              progress=not quiet, source_files=[recording])
        clock = source.epochs
    finally:
        source.close()
    _echo_summary(summary)
    for epoch in clock:
        click.echo(f"  device clock → host: offset {epoch.offset_us / 1e6:.6f} s (spread {epoch.spread_us:.0f} µs "
                   f"over {epoch.packets} packets, from row {epoch.first_row})")


@click.command("brisbane")
@click.option("--events", "events", required=True, type=click.Path(path_type=Path),
              help="Events: the denoised .parquet (t, x, y, p) or the original .bag (/dvs/events).")
@click.option("--nmea", required=True, type=click.Path(path_type=Path), help="The traverse's .nmea GPS file.")
@output_option("Recording file to write (.h5).")
@click.option("--gps-offset", type=FiniteFloat(-1e9, 1e9), default=None,
              help="Seconds added to the NMEA times. Default: from the traverse's published video_beginning.")
@click.option("--traverse", type=click.Choice(["sunset1", "sunset2", "daytime", "night", "morning", "sunrise"]),
              default=None, help="Which traverse (default: recognised from the file names).")
@frames_option
@compression_option
@overwrite_option
@quiet_option
def convert_brisbane(events: Path, nmea: Path, output: Path, gps_offset: float | None, traverse: str | None,
                     frames: bool, compression: str, overwrite: bool, quiet: bool) -> None:
    """Convert a Brisbane-Event-VPR traverse (parquet or bag events + NMEA GPS)."""
    from evprep.convert import convert as run_convert
    from evprep.sources.brisbane import BrisbaneSource

    existing_file(events, ".parquet or .bag file")
    existing_file(nmea, ".nmea file")
    source = BrisbaneSource(events, nmea, gps_offset_s=gps_offset, traverse=traverse)
    try:
        summary = run_convert(source, output, frames=frames, codec=compression, overwrite=overwrite,
                              progress=not quiet, source_files=[events, nmea])
        info = source.describe()
        for warning in source.warnings:
            click.echo(f"Warning: {warning}", err=True)
    finally:
        source.close()
    _echo_summary(summary)
    click.echo(f"  GPS offset {info['gps_offset_us'] / 1e6:+.3f} s ({info['gps_offset_source']})")


def _parse_size(value: str | None) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        width, height = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--sensor-size must be WIDTHxHEIGHT such as 640x480, got {value!r}") from None
    if width <= 0 or height <= 0:
        raise ConfigError(f"--sensor-size must be positive, got {value!r}")
    return width, height


@click.command("h5")
@click.argument("file", type=click.Path(path_type=Path))
@output_option("Recording file to write (.h5).")
@click.option("--poses", type=click.Path(path_type=Path),
              help="CSV with timestamp_us,latitude,longitude or timestamp_us,easting,northing (events' clock).")
@click.option("--sensor-size", help="WIDTHxHEIGHT (default: DSEC 640x480, v2e 346x260 or its frames' size).")
@click.option("--time-offset", type=BoundedInt(-(2**62), 2**62), default=None,
              help="µs added to the event times (default: DSEC's /t_offset; 0 for v2e).")
@frames_option
@compression_option
@overwrite_option
@quiet_option
def convert_h5(file: Path, output: Path, poses: Path | None, sensor_size: str | None, time_offset: int | None,
               frames: bool, compression: str, overwrite: bool, quiet: bool) -> None:
    """Convert an event HDF5 file: DSEC layout or v2e --dvs_h5 output (detected)."""
    from evprep.convert import convert as run_convert
    from evprep.sources.h5events import H5EventsSource

    size = _parse_size(sensor_size)
    existing_file(file, "event .h5 file")
    if poses is not None:
        existing_file(poses, "pose .csv file")
    source = H5EventsSource(file, poses, sensor_size=size, time_offset_us=time_offset)
    try:
        files = [file] + ([poses] if poses else [])
        summary = run_convert(source, output, frames=frames, codec=compression, overwrite=overwrite,
                              progress=not quiet, source_files=files)
    finally:
        source.close()
    _echo_summary(summary)
    click.echo(f"  layout {source.layout}, sensor {source.sensor_size[0]}x{source.sensor_size[1]}")


__all__ = ["convert_brisbane", "convert_ddd17", "convert_h5"]
