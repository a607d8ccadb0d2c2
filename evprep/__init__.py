"""evprep: event-camera driving recordings → training-ready place-recognition datasets.

The library never prints or exits; errors are :class:`evprep.errors.EvprepError` subclasses. It never
imports torch, so it installs and runs on machines that only convert data.
"""

__version__ = "0.1.0"

from evprep.errors import ConfigError, EvprepError, FormatError, ShardError, SourceError, SplitError
from evprep.events import EventChunk
from evprep.geo import PoseTrack
from evprep.recording import Recording, RecordingWriter

__all__ = [
    "BinData",
    "ConfigError",
    "EventChunk",
    "EvprepError",
    "FormatError",
    "PoseTrack",
    "Recording",
    "RecordingWriter",
    "ShardError",
    "ShardSet",
    "SourceError",
    "SplitError",
    "__version__",
]


def __getattr__(name: str) -> object:
    # The shard reader pulls in pandas; import it only when asked for.
    if name in ("ShardSet", "BinData"):
        from evprep import shards

        return getattr(shards, name)
    raise AttributeError(f"module 'evprep' has no attribute {name!r}")
