"""Pieces shared by the evprep (and evvpr) command lines: error handling and repeated options."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from evprep.codecs import CODECS, DEFAULT_CODEC
from evprep.errors import EvprepError, InputError

F = TypeVar("F", bound=Callable[..., Any])

#: What to do about an error, by its ``fix`` key: the library names no flags, the command line adds them here.
ADVICE = {
    "overwrite": " (use --overwrite to replace it)",
    "overwrite_shards": " (use --overwrite to replace a shard directory)",
    "overwrite_foreign": "; --overwrite only replaces shard directories",
    "smaller_cell": " (use a smaller --cell)",
    "larger_cell": " (use a larger --cell or a smaller --test-fraction)",
    "test_roles": "; use more data, a larger --test-fraction or another --queries rule",
    "export_frames": " (split with --frames); choose --representation ef",
    "seqslam_frames": " (split with --frames); use --input events",
    "gt": "; give the matching _gt.hdf5 with --gt",
    "gps": "; give --gps",
    "poses": "; give --poses CSV with timestamp_us,latitude,longitude or timestamp_us,easting,northing",
    "gps_offset": "; check --gps-offset",
    "gps_offset_or_traverse": "; pass --gps-offset SECONDS or --traverse NAME",
    "frame_rate": " (--frame-rate)",
    "frame_times": ": give --timestamps FILE or --frame-rate F",
    "frame_times_or_rate": " (--timestamps or --frame-rate)",
    "video_frame_rate": "; for a video give --frame-rate F",
    "set": "; set it with --set",
    "resume_or_out": "; pass --resume to continue it or choose another --out",
    "overwrite_descriptors": "; pass --overwrite to replace it",
    "allow_mismatch": "; pass --allow-mismatch to compare anyway",
}


def error_line(err: EvprepError) -> str:
    """The library's message with the command line's advice for it.

    evvpr's DeviceError (``fix="device"``) is the one error that the flag words itself:
    ``--device cuda, but torch sees no CUDA device``."""
    if err.fix == "device":
        return f"--device {getattr(err, 'device', '')}, but {err.reason}"
    return str(err) + ADVICE.get(err.fix or "", "")


class ErrorReportingGroup(click.Group):
    """A click group that prints library errors as one ``Error: ...`` line and exits with status 1."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except EvprepError as err:
            raise click.ClickException(error_line(err)) from None
        except KeyboardInterrupt:
            click.echo("Interrupted; partial output was removed.", err=True)
            ctx.exit(130)


def output_option(help_text: str = "Output file.") -> Callable[[F], F]:
    return click.option(
        "-o", "--output", "output", required=True, type=click.Path(dir_okay=False, path_type=Path), help=help_text
    )


def overwrite_option(f: F) -> F:
    return click.option("--overwrite", is_flag=True, help="Replace the output if it exists.")(f)


def compression_option(f: F) -> F:
    return click.option(
        "--compression", type=click.Choice(sorted(CODECS)), default=DEFAULT_CODEC, show_default=True,
        help="HDF5 codec of the event and frame datasets (blosc-* need hdf5plugin to read, which evprep installs).",
    )(f)


def frames_option(f: F) -> F:
    return click.option("--frames/--no-frames", default=True, show_default=True,
                        help="Store the intensity frames (for the frame baselines).")(f)


def quiet_option(f: F) -> F:
    return click.option("-q", "--quiet", is_flag=True, help="No progress bars.")(f)


def existing_file(path: Path, what: str = "file") -> Path:
    if not path.exists():
        raise InputError("no such file", path=path)
    if path.is_dir():
        raise InputError(f"is a folder, expected a {what}", path=path)
    return path
