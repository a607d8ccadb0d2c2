"""Pieces shared by the evprep (and evvpr) command lines: error handling and repeated options."""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from evprep import atomic
from evprep.codecs import CODECS, DEFAULT_CODEC
from evprep.errors import EvprepError

F = TypeVar("F", bound=Callable[..., Any])


def _on_interrupt(signum: int, frame: Any) -> None:
    # Remembered as well as raised: a library that swallows the KeyboardInterrupt cannot make a run that
    # was interrupted publish its output (atomic.check_interrupted runs before every publish).
    atomic.interrupted.set()
    raise KeyboardInterrupt


class ErrorReportingGroup(click.Group):
    """A click group that prints library errors as one ``Error: ...`` line and exits with status 1.

    Operating-system failures a user causes (a full disk, a read-only folder) are library errors too;
    an interrupt exits with status 130 and says whether anything was published before it came.
    """

    def invoke(self, ctx: click.Context) -> Any:
        if ctx.parent is None:
            atomic.published.clear()
            atomic.writing.clear()
            atomic.interrupted.clear()
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, _on_interrupt)
        try:
            return super().invoke(ctx)
        except EvprepError as err:
            raise click.ClickException(str(err)) from None
        except OSError as err:
            mapped = atomic.os_error_message(err)
            if mapped is None:
                raise
            raise click.ClickException(str(mapped)) from None
        except KeyboardInterrupt:
            if atomic.published:
                click.echo(f"Interrupted after {atomic.published[-1]} was complete; it is kept.", err=True)
            else:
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
