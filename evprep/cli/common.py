"""Pieces shared by the evprep (and evvpr) command lines: error handling and repeated options."""

from __future__ import annotations

from collections.abc import Callable
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from pathlib import Path
from typing import Any, TypeVar

import click

from evprep.codecs import CODECS, DEFAULT_CODEC
from evprep.errors import EvprepError

F = TypeVar("F", bound=Callable[..., Any])


class ErrorReportingGroup(click.Group):
    """A click group that prints library errors as one ``Error: ...`` line and exits with status 1."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except EvprepError as err:
            raise click.ClickException(str(err)) from None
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
        raise EvprepError("no such file", path=path)
    if path.is_dir():
        raise EvprepError(f"is a folder, expected a {what}", path=path)
    return path


TIME_UNITS_US = {"s": 1_000_000, "ms": 1_000, "us": 1, "µs": 1}


class TimeOffset(click.ParamType):
    """``[+-]NUMBER[s|ms|us]`` → µs (an int). ``bare_unit`` is the unit of a number without one.

    Both ``convert events`` and ``convert h5`` take this syntax, so ``--time-offset 2.5s`` means the same
    to both; only a bare number differs (seconds for ``convert events``, µs for ``convert h5``, kept for
    old scripts and flagged by :func:`warn_bare_time_offset`).
    """

    name = "offset"

    def __init__(self, bare_unit: str) -> None:
        self.bare_unit = bare_unit

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if isinstance(value, TimeOffsetValue):
            return value
        text = str(value).strip()
        unit = next((u for u in ("ms", "us", "µs", "s") if text.endswith(u)), None)
        number = text[: -len(unit)].strip() if unit else text
        try:  # Decimal, not float: 1700000000.123456s is exact to the µs
            amount = Decimal(number)
            if not amount.is_finite():
                raise InvalidOperation
        except InvalidOperation:
            self.fail(f"{value!r} is not a time offset; expected a number with a unit, e.g. 2.5s, 40ms or "
                      "1700000000000000us", param, ctx)
        us = int((amount * TIME_UNITS_US[unit or self.bare_unit]).to_integral_value(ROUND_HALF_EVEN))
        return TimeOffsetValue(us, bare=unit is None)


class TimeOffsetValue(int):
    """A time offset in µs that remembers whether it was written without a unit."""

    bare: bool

    def __new__(cls, us: int, *, bare: bool) -> TimeOffsetValue:
        obj = super().__new__(cls, us)
        obj.bare = bare
        return obj


def warn_bare_time_offset(value: TimeOffsetValue | None) -> None:
    """``convert h5`` read a bare ``--time-offset`` as µs before units existed; say how to write it now."""
    if value is not None and value.bare:
        seconds = format(Decimal(int(value)).scaleb(-6), "f")
        seconds = seconds.rstrip("0").rstrip(".") if "." in seconds else seconds
        click.echo(f"Note: --time-offset {int(value)} is read as µs (a bare number's old meaning in convert h5); "
                   f"write {int(value)}us or {seconds}s to be explicit (seconds, as in convert events)", err=True)
