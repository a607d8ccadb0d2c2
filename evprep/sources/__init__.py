"""One module per raw format, all behind the :class:`~evprep.sources.base.Source` protocol."""

from evprep.sources.base import Frame, Source

__all__ = ["Frame", "Source"]
