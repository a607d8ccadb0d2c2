"""Outputs that appear under their final name only when complete: the one way evprep and evvpr publish files.

A writer works on ``<name>.partial`` beside the final path and renames it into place when done
(``os.replace``, atomic on one file system). Leaving the ``with`` block without publishing — an exception,
Ctrl-C — deletes the partial file (or folder), so an interrupted run never leaves anything that looks
complete, and a rerun starts clean.

* :class:`PartialFileWriter` — base of the writers that hold a handle open (recording, v2e files);
* :func:`atomic_path` — a partial path for any library that writes a file by name (h5py, pandas, matplotlib,
  torch.save); :func:`write_text_atomic`, :func:`write_bytes_atomic` for small files;
* :func:`atomic_dir` — a partial folder, swapped in whole (exports);
* :func:`check_output` — the refusal of an existing output, shared by all of them.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import Self

from evprep.errors import OutputError, OutputExistsError


def partial_path(path: Path) -> Path:
    return path.with_name(path.name + ".partial")


def check_output(path: Path, overwrite: bool) -> None:
    """Refuse an existing output unless ``overwrite``, and an output whose folder does not exist."""
    if path.exists() and not overwrite:
        raise OutputExistsError("output exists", path=path, fix="overwrite")
    if not path.parent.is_dir():
        raise OutputError("output folder does not exist", path=path.parent)


class PartialFileWriter:
    """Base class: subclasses open their handle on :attr:`partial` and implement :meth:`_close_handle`."""

    path: Path
    partial: Path
    _closed: bool

    def _start(self, path: Path, overwrite: bool) -> Path:
        """Check the output, set up the paths and remove a partial file left by an interrupted run.

        Returns the partial path to open. An existing output is refused unless ``overwrite``.
        """
        check_output(path, overwrite)
        self.path = path
        self.partial = partial_path(path)
        self.partial.unlink(missing_ok=True)
        self._closed = False
        return self.partial

    def _close_handle(self) -> None:
        raise NotImplementedError

    def _publish(self) -> Path:
        try:
            self._close_handle()
            self._closed = True
            os.replace(self.partial, self.path)
        except BaseException:
            self.partial.unlink(missing_ok=True)
            raise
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


def write_bytes_atomic(path: Path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


@contextmanager
def atomic_dir(path: Path, *, overwrite: bool = False) -> Iterator[Path]:
    """A folder ``<name>.partial`` to fill; when the block completes it replaces ``path`` (an existing one is
    refused unless ``overwrite``); when it raises, the partial folder is removed."""
    check_output(path, overwrite)
    tmp = partial_path(path)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
