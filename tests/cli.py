"""Running the commands in-process, as every CLI test does: click's CliRunner with the arguments as strings."""

from __future__ import annotations

from click.testing import CliRunner


def evprep(*args: object) -> tuple[int, str]:
    """``evprep ARGS…``: the exit code and what it printed (stdout and stderr). An exception that is not a
    click exit propagates: a traceback is never an expected outcome."""
    from evprep.cli import main

    result = CliRunner().invoke(main, [str(a) for a in args])
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result.exit_code, result.output

