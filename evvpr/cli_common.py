"""Pieces shared by evvpr's commands (cli.py, cli_baselines.py): repeated options and the summary of a recall
table. Library errors get their advice from evprep/cli/common.py's ErrorReportingGroup (``fix`` keys)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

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


def echo_recalls(table: RecallTable, what: str, out_dir: Path) -> None:
    """A RecallTable as text, then one line: how many queries, how many without a positive, where it went."""
    click.echo(table.table.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    overall = table.overall
    handling = "counted as misses" if table.no_positive == "keep" else "left out"
    click.echo(f"{what}: {int(overall['queries'])} queries, {int(overall['without_positive'])} without a database "
               f"bin within {table.phi_m:g} m ({handling}); wrote {out_dir}")
