"""Every command has help text and is documented in the README or a page of docs/ (sqlite-utils' rule)."""

from pathlib import Path

import click
import pytest

ROOT = Path(__file__).resolve().parents[1]
# The README is a landing page; commands are documented there or on their page under docs/.
README = "\n".join(p.read_text() for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))])


def command_paths(group: click.Group, prefix: str):
    for name, cmd in sorted(group.commands.items()):
        path = f"{prefix} {name}"
        yield path, cmd
        if isinstance(cmd, click.Group):
            yield from command_paths(cmd, path)


def all_commands():
    from evprep.cli import main as evprep_main

    out = list(command_paths(evprep_main, "evprep"))
    try:
        from evvpr.cli import main as evvpr_main
    except ImportError:  # the trainer's dependencies are an extra
        return out
    return out + list(command_paths(evvpr_main, "evvpr"))


@pytest.mark.parametrize(("path", "cmd"), all_commands(), ids=lambda v: v if isinstance(v, str) else "")
def test_command_has_help_and_is_in_the_readme(path, cmd):
    assert (cmd.help or "").strip(), f"{path} has no help text"
    assert f"`{path}" in README, f"{path} is not documented in README.md"
