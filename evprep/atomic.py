"""Outputs that appear under their final name only when complete.

A writer works on ``<name>.partial`` beside the final path; :meth:`PartialFileWriter._publish` closes it and
renames it into place (``os.replace``, atomic on one file system). Leaving a ``with`` block without
publishing — an exception, Ctrl-C — closes and deletes the partial file, so an interrupted run never leaves
anything that looks complete, and a rerun starts clean.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import Self

from evprep.errors import EvprepError


def partial_path(path: Path) -> Path:
    return path.with_name(path.name + ".partial")


class PartialFileWriter:
    """Base class: subclasses open their handle on :attr:`partial` and implement :meth:`_close_handle`."""

    path: Path
    partial: Path
    _closed: bool

    def _start(self, path: Path, overwrite: bool) -> Path:
        """Check the output, set up the paths and remove a partial file left by an interrupted run.

        Returns the partial path to open. An existing output is refused unless ``overwrite``.
        """
        if path.exists() and not overwrite:
            raise EvprepError("output exists (use --overwrite to replace it)", path=path)
        if not path.parent.is_dir():
            raise EvprepError("output folder does not exist", path=path.parent)
        self.path = path
        self.partial = partial_path(path)
        self.partial.unlink(missing_ok=True)
        self._closed = False
        return self.partial

    def _close_handle(self) -> None:
        raise NotImplementedError

    def _publish(self) -> Path:
        self._close_handle()
        self._closed = True
        os.replace(self.partial, self.path)
        return self.path

    def abort(self) -> None:
        if not self._closed:
            self._close_handle()
            self._closed = True
        self.partial.unlink(missing_ok=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if not self._closed:
            self.abort()


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """``<name>.partial`` beside ``path``, renamed to ``path`` when the block completes and removed when it
    raises. (Writers that pick a format from the file name must be told the format explicitly.)"""
    tmp = partial_path(path)
    tmp.unlink(missing_ok=True)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: Path, text: str, *, fsync: bool = False) -> Path:
    """Write a small text file atomically; ``fsync`` when the file is a commit point (a manifest)."""
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        if fsync:
            fh.flush()
            os.fsync(fh.fileno())
    return path
