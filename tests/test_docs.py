"""The README, docs/ and the commands agree (sqlite-utils' rule, for a landing page plus one page per stage).

- every command has help text and a reference section in docs/: a heading that names it in backticks,
  e.g. ``## `evprep convert mvsec DATA --gt GT -o OUT.h5` ``; no heading names a command that does not exist;
- every option of a command is named on (one of) the page(s) holding that section;
- the README's command table has one one-line row per command, ``| `evprep convert mvsec` | … |``, linking to
  the page that documents it, and no row for a command that does not exist;
- every relative link and image in README.md and docs/ resolves (file, and heading anchor for .md files);
- no prose line is in both the README and a docs page (the README links, docs/ holds the text once).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import click
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
#: A README command-table row: its first cell is exactly one command path in backticks.
TABLE_ROW = re.compile(r"^\| `((?:evprep|evvpr)(?: [a-z0-9-]+)*)` \|")
#: Markdown links and images: [text](target) or ![alt](target); the target has no spaces.
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
#: Prose shorter than this may repeat (a command, a path); longer lines are text said twice.
MIN_REPEATED_PROSE = 60


def command_paths(group: click.Group, prefix: str) -> Iterator[tuple[str, click.Command]]:
    for name, cmd in sorted(group.commands.items()):
        path = f"{prefix} {name}"
        yield path, cmd
        if isinstance(cmd, click.Group):
            yield from command_paths(cmd, path)


def all_commands() -> list[tuple[str, click.Command]]:
    from evprep.cli import main as evprep_main

    out = list(command_paths(evprep_main, "evprep"))
    try:
        from evvpr.cli import main as evvpr_main
    except ImportError:  # the trainer's dependencies are an extra
        return out
    return out + list(command_paths(evvpr_main, "evvpr"))


COMMANDS = all_commands()
LEAVES = {path: cmd for path, cmd in COMMANDS if not isinstance(cmd, click.Group)}
PROGRAMS = {path.split()[0] for path, _ in COMMANDS}


def outside_code(text: str) -> Iterator[tuple[int, str]]:
    """(line number, line) of the lines outside fenced code blocks (a `# comment` in bash is no heading)."""
    fenced = False
    for number, line in enumerate(text.splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
        elif not fenced:
            yield number, line


def headings(text: str) -> list[str]:
    return [line.lstrip("#").strip() for _, line in outside_code(text) if re.match(r"#{1,6} ", line)]


def slug(heading: str, seen: dict[str, int]) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces → '-', '-1', '-2' for repeats."""
    base = re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")
    count = seen.get(base, 0)
    seen[base] = count + 1
    return base if count == 0 else f"{base}-{count}"


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    return {slug(h, seen) for h in headings(path.read_text())}


def commands_named(heading: str) -> set[str]:
    """The commands a heading names: a backticked span that is a command path, or starts with one and a space."""
    named = set()
    for span in re.findall(r"`([^`]+)`", heading):
        known = [p for p, _ in COMMANDS if span == p or span.startswith(p + " ")]
        if known:
            named.add(max(known, key=len))
    return named


def reference_pages() -> dict[str, list[Path]]:
    pages: dict[str, list[Path]] = {}
    for page in DOCS:
        for path in set().union(*map(commands_named, headings(page.read_text()))):
            pages.setdefault(path, []).append(page)
    return pages


PAGES = reference_pages()


def test_docs_headings_name_only_existing_commands():
    stale = []
    for page in DOCS:
        for heading in headings(page.read_text()):
            for span in re.findall(r"`((?:evprep|evvpr) [^`]+)`", heading):
                if span.split()[0] in PROGRAMS and not commands_named(f"`{span}`"):
                    stale.append(f"{page.name}: {span}")
    assert not stale, "docs headings name commands that do not exist: " + "; ".join(stale)


def readme_rows() -> list[tuple[str, str]]:
    return [(m.group(1), line) for _, line in outside_code(README.read_text()) if (m := TABLE_ROW.match(line))]


def mentions(text: str, option: str) -> bool:
    return re.search(rf"(?<![\w-]){re.escape(option)}(?![\w-])", text) is not None


@pytest.mark.parametrize(("path", "cmd"), COMMANDS, ids=[p for p, _ in COMMANDS])
def test_command_has_help_and_a_reference_section(path, cmd):
    assert (cmd.help or "").strip(), f"{path} has no help text"
    if isinstance(cmd, click.Group):
        return  # documented through its commands
    assert path in PAGES, f"{path}: no docs/*.md heading names it, e.g. '## `{path} ARGS`'"


@pytest.mark.parametrize(("path", "cmd"), sorted(LEAVES.items()), ids=sorted(LEAVES))
def test_every_option_is_on_the_command_page(path, cmd):
    text = "\n".join(page.read_text() for page in PAGES.get(path, []))
    missing = [
        "/".join(param.opts + param.secondary_opts)
        for param in cmd.params
        if isinstance(param, click.Option) and not param.hidden
        and not any(mentions(text, name) for name in param.opts + param.secondary_opts)
    ]
    pages = ", ".join(p.name for p in PAGES.get(path, [])) or "its docs page"
    assert not missing, f"{path}: options not named on {pages}: {', '.join(missing)}"


def test_readme_command_table_has_one_row_per_command():
    rows = readme_rows()
    listed = [path for path, _ in rows]
    duplicates = sorted({p for p in listed if listed.count(p) > 1})
    assert not duplicates, f"README.md lists these commands twice: {duplicates}"
    missing = sorted(set(LEAVES) - set(listed))
    assert not missing, "README.md's command table lacks a row for: " + ", ".join(
        f"{p} (add '| `{p}` | what it does | [page](docs/PAGE.md#anchor) |')" for p in missing)
    unknown = sorted(p for p in listed if p not in LEAVES and p.split()[0] in PROGRAMS)
    assert not unknown, f"README.md's command table has rows for commands that do not exist: {unknown}"


def test_readme_rows_link_to_the_page_that_documents_the_command():
    for path, line in readme_rows():
        if path not in LEAVES:
            continue  # the trainer extra is not installed, or the row is reported by the test above
        targets = {(README.parent / t.split("#")[0]).resolve() for t in LINK.findall(line) if t.startswith("docs/")}
        pages = {p.resolve() for p in PAGES.get(path, [])}
        assert targets & pages, f"README.md row of {path} links to none of {sorted(p.name for p in pages)}"


@pytest.mark.parametrize("page", [README, *DOCS], ids=lambda p: p.relative_to(ROOT).as_posix())
def test_links_and_images_resolve(page):
    broken = []
    for number, line in outside_code(page.read_text()):
        for target in LINK.findall(line):
            if re.match(r"[a-z]+:", target):
                continue  # http(s), mailto: not checked offline
            file_part, _, anchor = target.partition("#")
            file = (page.parent / file_part).resolve() if file_part else page
            if not file.exists():
                broken.append(f"{page.name}:{number}: {target} (no such file)")
            elif anchor and file.suffix == ".md" and anchor not in anchors(file):
                broken.append(f"{page.name}:{number}: {target} (no heading with that anchor)")
    assert not broken, "\n".join(broken)


def test_no_prose_line_is_in_both_the_readme_and_docs():
    def prose(path: Path) -> set[str]:
        return {line.strip() for _, line in outside_code(path.read_text())
                if len(line.strip()) >= MIN_REPEATED_PROSE and not line.lstrip().startswith("|")}

    readme = prose(README)
    repeated = sorted((page.name, line) for page in DOCS for line in prose(page) & readme)
    assert not repeated, "said in README.md and in docs/ (keep it in docs, link from the README):\n" + "\n".join(
        f"{name}: {line}" for name, line in repeated)
