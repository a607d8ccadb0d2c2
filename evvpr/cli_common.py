"""Pieces shared by evvpr's commands (cli.py, cli_baselines.py): repeated options, the advice a command adds
to a library error, and the summary of a recall table."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from evprep.errors import EvprepError
from evvpr.errors import DeviceError

if TYPE_CHECKING:
    from evvpr.evaluate import RecallTable


def config_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """``--config FILE.toml`` and repeatable ``--set SECTION.KEY=VALUE``, shared by train and init."""
    f = click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
                     help="Override one configuration value (repeatable), e.g. --set train.lr=1e-5.")(f)
    return click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path),
                        help="TOML configuration (e.g. pipelines/event_vpr.toml).")(f)


device_option = click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True,
                             help="Where the network runs (under torchrun: one process per GPU).")

threads_option = click.option("--threads", type=click.IntRange(min=0), metavar="N",
                              help="CPU threads of torch (0 = automatic: the cores this process may use; "
                                   "train: default train.threads).")


@contextmanager
def advice(*hints: tuple[type[EvprepError], str]) -> Iterator[None]:
    """Library errors with the command line's advice: the library names no flags, the command knows them.

    The first hint whose error type matches appends its text to the message; a DeviceError names --device."""
    try:
        yield
    except DeviceError as err:
        raise click.ClickException(f"--device {err.device}, but {err.reason}") from None
    except EvprepError as err:
        for kind, text in hints:
            if isinstance(err, kind):
                raise click.ClickException(f"{err}{text}") from None
        raise


def echo_recalls(table: RecallTable, what: str, out_dir: Path) -> None:
    """A RecallTable as text, then one line: how many queries, how many without a positive, where it went."""
    click.echo(table.table.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    overall = table.overall
    handling = "counted as misses" if table.no_positive == "keep" else "left out"
    click.echo(f"{what}: {int(overall['queries'])} queries, {int(overall['without_positive'])} without a database "
               f"bin within {table.phi_m:g} m ({handling}); wrote {out_dir}")
