"""The exception hierarchy of evprep.

Every error a user can cause (a missing file, a damaged bag, a bad option combination) is an
``EvprepError``; the command line (``evprep.cli``) prints it as one ``Error: ...`` line and exits with status 1.
Anything else escaping the library is a bug in evprep and keeps its traceback.

Messages name the file, the place in it and what was expected, e.g.
``outdoor_day1_data.bag: topic /davis/left/events: message 12: expected 13·n event bytes, got 27``.
They name no command-line flags: the library does not know how it was called. An error that a flag can fix
carries ``fix``, a key of the remedy (``"overwrite"``, ``"gps"``, …), and the CLI adds the advice for it;
``fix_args`` holds the values that advice quotes (the offset in use, which topic option).
"""

from __future__ import annotations

import os
from typing import Any


class EvprepError(Exception):
    """Base class of every error evprep reports to the user."""

    def __init__(self, message: str, *, path: str | os.PathLike[str] | None = None, where: str | None = None,
                 fix: str | None = None, fix_args: dict[str, Any] | None = None):
        self.path = os.fspath(path) if path is not None else None
        self.where = where
        self.reason = message
        self.fix = fix
        self.fix_args = dict(fix_args or {})
        parts = [p for p in (self.path, where, message) if p]
        super().__init__(": ".join(parts))


class InputError(EvprepError):
    """An input path is missing, or is not what was expected there (a folder where a file belongs)."""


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
    """An output cannot be written: it exists, its folder is missing, or it holds files that are not ours."""


class OutputExistsError(OutputError):
    """The output exists and replacing it was not asked for (``fix="overwrite"``)."""


class CheckpointError(EvprepError):
    """A checkpoint cannot be read, or it does not belong to the run that loads it."""


class Notice(EvprepError):
    """Something the user should know that did not stop the work (a source's warnings); reported, never raised."""
