"""The exception hierarchy of evprep.

Every error a user can cause (a missing file, a damaged bag, a bad option combination) is an
``EvprepError``; ``cli.py`` prints it as one ``Error: ...`` line and exits with status 1. Anything else
escaping the library is a bug in evprep and keeps its traceback.

Messages name the file, the place in it and what was expected, e.g.
``outdoor_day1_data.bag: topic /davis/left/events: message 12: expected 13·n event bytes, got 27``.
"""

from __future__ import annotations

import os


class EvprepError(Exception):
    """Base class of every error evprep reports to the user."""

    def __init__(self, message: str, *, path: str | os.PathLike[str] | None = None, where: str | None = None):
        self.path = os.fspath(path) if path is not None else None
        self.where = where
        self.reason = message
        parts = [p for p in (self.path, where, message) if p]
        super().__init__(": ".join(parts))


class SourceError(EvprepError):
    """A raw recording cannot be read: missing, unreadable, or missing what the conversion needs."""


class FormatError(EvprepError):
    """A file does not have the expected layout (wrong type, missing dataset, damaged record)."""


class SplitError(EvprepError):
    """The recordings and the split configuration do not give a valid split."""


class ShardError(EvprepError):
    """A shard directory is incomplete, damaged, or does not match its manifest."""


class ConfigError(EvprepError):
    """A configuration value or a combination of options is invalid."""


class OutputError(EvprepError):
    """An output cannot be written where asked: it exists already, or its folder is missing."""


class CheckpointError(EvprepError):
    """A checkpoint or run directory is missing, unreadable, or not what the command needs."""
