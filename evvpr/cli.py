"""The ``evvpr`` command line (training and evaluation arrive with the trainer)."""

from __future__ import annotations

import click

from evvpr import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="evvpr")
def main() -> None:
    """Train and evaluate Event-VPR on evprep shard directories."""


if __name__ == "__main__":
    main()
