"""``evprep convert mvsec | ddd17 | brisbane | h5 | events``: one command per raw source.

Registered in :mod:`evprep.cli`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from evprep.cli.common import (
    FiniteFloat,
    TimeOffset,
    TimeOffsetValue,
    compression_option,
    error_line,
    existing_file,
    frames_option,
    output_option,
    overwrite_option,
    quiet_option,
    warn_bare_time_offset,
)
from evprep.config_tools import parse_size
from evprep.errors import ConfigError, SourceError

F = TypeVar("F", bound=Callable[..., Any])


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

    if data.is_dir() and (data / "metadata.yaml").exists():
        raise SourceError("is a ROS2 bag folder, not an MVSEC bag: convert it with 'evprep convert rosbag'",
                          path=data)
    existing_file(data, ".bag or .hdf5 file")
    if gt is not None:
        existing_file(gt, ".bag or .hdf5 file")
    with open_mvsec(data, gt, camera=camera, events_topic=events_topic, image_topic=image_topic,
                    gps_topic=gps_topic, pose_topic=pose_topic) as source:
        summary = run_convert(source, output, frames=frames, codec=compression, overwrite=overwrite,
                              progress=not quiet, source_files=[data] + ([gt] if gt else []))
    _echo_summary(summary)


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
    with Ddd17Source(recording, progress=not quiet, rotate180=rotate180) as source:
        summary = run_convert(source, output, frames=frames, codec=compression, overwrite=overwrite,
                              progress=not quiet, source_files=[recording])
        clock = source.epochs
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
    with BrisbaneSource(events, nmea, gps_offset_s=gps_offset, traverse=traverse) as source:
        summary = run_convert(source, output, frames=frames, codec=compression, overwrite=overwrite,
                              progress=not quiet, source_files=[events, nmea])
        info = source.describe()
        for warning in source.warnings:
            click.echo(f"Warning: {error_line(warning)}", err=True)
    _echo_summary(summary)
    click.echo(f"  GPS offset {info['gps_offset_us'] / 1e6:+.3f} s ({info['gps_offset_source']})")


def gps_options(f: F) -> F:
    """``--gps FILE``, ``--gps-topic`` and ``--gps-offset`` (shared by ``convert events`` and ``convert h5``)."""
    f = click.option("--gps-offset", type=float, default=None,
                     help="Seconds added to the GPS times to put them on the event clock (needed unless both "
                          "clocks are absolute).")(f)
    f = click.option("--gps-topic", help="NavSatFix topic of a --gps bag (default: its only NavSatFix topic).")(f)
    return click.option("--gps", type=click.Path(path_type=Path),
                        help="GPS file: NMEA, GPX, ROS1/ROS2 bag with sensor_msgs/NavSatFix, or CSV time,lat,lon[,alt] "
                             "(detected from the bytes).")(f)


@click.command("h5")
@click.argument("file", type=click.Path(path_type=Path))
@output_option("Recording file to write (.h5).")
@click.option("--poses", type=click.Path(path_type=Path),
              help="CSV with timestamp_us,latitude,longitude or timestamp_us,easting,northing (events' clock).")
@gps_options
@click.option("--sensor-size", help="WIDTHxHEIGHT (default: DSEC 640x480, v2e 346x260 or its frames' size).")
@click.option("--time-offset", type=TimeOffset(bare_unit="us"), default=None,
              help="Added to the event times, with a unit: 2.5s, 40ms, 1700000000000000us (a bare number is µs, "
                   "as before units; default: DSEC's /t_offset, 0 for v2e).")
@frames_option
@compression_option
@overwrite_option
@quiet_option
def convert_h5(file: Path, output: Path, poses: Path | None, gps: Path | None, gps_topic: str | None,
               gps_offset: float | None, sensor_size: str | None, time_offset: TimeOffsetValue | None,
               frames: bool, compression: str, overwrite: bool, quiet: bool) -> None:
    """Convert an event HDF5 file: DSEC layout or v2e --dvs_h5 output (detected)."""
    from evprep.convert import convert as run_convert
    from evprep.sources.gps_files import aligned_gps_track
    from evprep.sources.h5events import H5EventsSource

    size = None if sensor_size is None else parse_size(sensor_size, where="--sensor-size")
    if poses is not None and gps is not None:
        raise ConfigError("give --poses or --gps, not both")
    if gps is None and (gps_topic is not None or gps_offset is not None):
        raise ConfigError("--gps-topic and --gps-offset need --gps")
    existing_file(file, "event .h5 file")
    warn_bare_time_offset(time_offset)
    if poses is not None:  # a --gps file or ROS2 bag folder is checked by its reader
        existing_file(poses, "pose .csv file")
    with H5EventsSource(file, poses, sensor_size=size,
                        time_offset_us=None if time_offset is None else int(time_offset)) as source:
        if gps is not None:
            absolute = source.absolute_time or time_offset is not None
            clock = "absolute times" if absolute else f"{source.layout} times are relative"
            source.pose_loader = lambda: aligned_gps_track(gps, events_absolute=absolute, events_clock=clock,
                                                      offset_s=gps_offset, topic=gps_topic)
        files = [file] + [p for p in (poses, gps) if p is not None]
        summary = run_convert(source, output, frames=frames, codec=compression, overwrite=overwrite,
                              progress=not quiet, source_files=files, report_overlap=gps is not None)
    _echo_summary(summary)
    click.echo(f"  layout {source.layout}, sensor {source.sensor_size[0]}x{source.sensor_size[1]}")


def sensor_size_option(width: int | None, height: int | None, otherwise: str) -> tuple[int, int] | None:
    """``--width``/``--height`` as a size: both or neither, positive and within uint16 coordinates."""
    if width is None and height is None:
        return None
    if width is None or height is None:
        raise ConfigError(f"give both --width and --height, or neither (then {otherwise})")
    if not (0 < width <= 65536 and 0 < height <= 65536):
        raise ConfigError(f"--width and --height must be between 1 and 65536, got {width}x{height}")
    return width, height


@click.command("events")
@click.argument("file", type=click.Path(path_type=Path))
@output_option("Recording file to write (.h5).")
@gps_options
@click.option("--time-offset", type=TimeOffset(bare_unit="s"), default=None,
              help="Added to the event times (e.g. the Unix time of a RAW file's start): seconds, or with a unit "
                   "(2.5s, 40ms, 1700000000000000us).")
@click.option("--width", type=int, default=None, help="Sensor width in pixels, when the header has none.")
@click.option("--height", type=int, default=None, help="Sensor height in pixels, when the header has none.")
@compression_option
@overwrite_option
@quiet_option
def convert_events(file: Path, output: Path, gps: Path | None, gps_topic: str | None, gps_offset: float | None,
                   time_offset: TimeOffsetValue | None, width: int | None, height: int | None, compression: str,
                   overwrite: bool, quiet: bool) -> None:
    """Convert an event-camera file (AEDAT4, Prophesee RAW EVT2/EVT3 or DAT, Event Stream .es, CSV) with a GPS log."""
    from evprep.convert import convert as run_convert
    from evprep.sources.camera_files import KIND_NAMES, open_camera_file

    size = sensor_size_option(width, height, "the file's header gives the size")
    existing_file(file, "event file")
    with open_camera_file(file, gps=gps, gps_topic=gps_topic, gps_offset_s=gps_offset,
                          time_offset_s=None if time_offset is None else int(time_offset) / 1e6,
                          sensor_size=size) as source:
        files = [file] + ([gps] if gps else [])
        summary = run_convert(source, output, frames=False, codec=compression, overwrite=overwrite,
                              progress=not quiet, source_files=files, report_overlap=True)
    _echo_summary(summary)
    w, h = source.sensor_size
    click.echo(f"  {KIND_NAMES[source.kind]}, sensor {w}x{h} (from the {source.sensor_size_source}), "
               f"{'absolute' if source.absolute_time else 'relative'} times"
               + (f" shifted by {int(time_offset) / 1e6:+g} s" if time_offset is not None else ""))
    info = source.gps_info
    click.echo(f"  GPS {info['kind'].upper()}{' ' + info['topic'] if info['topic'] else ''}: {info['alignment']}")


@click.command("rosbag")
@click.argument("bag", type=click.Path(path_type=Path))
@output_option("Recording file to write (.h5).")
@click.option("--events-topic",
              help="Default: the bag's one dvs_msgs/EventArray or event_camera_msgs/EventPacket topic.")
@click.option("--gps-topic", help="Default: the GPS bag's one sensor_msgs/NavSatFix topic.")
@click.option("--gps-bag", type=click.Path(path_type=Path), help="Bag with the NavSatFix GPS (default: BAG).")
@click.option("--gps-offset", type=float, default=0.0, show_default=True, metavar="SECONDS",
              help="Seconds added to the GPS times (to put them on the events' clock).")
@click.option("--width", type=int, help="Sensor width (default: the messages' width field).")
@click.option("--height", type=int, help="Sensor height (default: the messages' height field).")
@compression_option
@overwrite_option
@quiet_option
def convert_rosbag(bag: Path, output: Path, events_topic: str | None, gps_topic: str | None, gps_bag: Path | None,
                   gps_offset: float, width: int | None, height: int | None, compression: str, overwrite: bool,
                   quiet: bool) -> None:
    """Convert a ROS1/ROS2 event bag (dvs_msgs, event_camera_msgs evt3/libcaer/mono) with NavSatFix GPS."""
    from evprep.convert import convert as run_convert
    from evprep.sources.eventbag import RosbagSource

    size = sensor_size_option(width, height, "the messages give the size")
    with RosbagSource(bag, events_topic=events_topic, gps_bag=gps_bag, gps_topic=gps_topic,
                      gps_offset_us=round(gps_offset * 1e6), sensor_size=size, progress=not quiet) as source:
        files = [bag] + ([gps_bag] if gps_bag else [])
        summary = run_convert(source, output, frames=False, codec=compression, overwrite=overwrite,
                              progress=not quiet, source_files=files)
        info = source.describe()
    _echo_summary(summary)
    click.echo(f"  {info['events_topic']} ({info['events_type']}, {info['encoding']}), sensor "
               f"{info['sensor_size'][0]}x{info['sensor_size'][1]}, {info['event_messages']:,} messages")
    click.echo(f"  GPS {info['gps_topic']} of {info['gps_bag']}, offset {gps_offset:+.3f} s; clock: {info['clock']}")


__all__ = ["convert_brisbane", "convert_ddd17", "convert_events", "convert_h5", "convert_rosbag", "gps_options"]
