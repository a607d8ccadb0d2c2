"""evvpr's own exceptions: precise subclasses of evprep's hierarchy (evprep/errors.py), so that one handler
reports every library error; their ``fix`` keys name the remedy and the command line words it
(evprep/cli/common.py's ADVICE)."""

from __future__ import annotations

from evprep.errors import ConfigError, EvprepError, ShardError


class DeviceError(ConfigError):
    """The device asked for is not available to torch."""

    def __init__(self, device: str, message: str):
        super().__init__(message, where=f"device {device}", fix="device")
        self.device = device


class MismatchError(ConfigError):
    """Results to be compared were evaluated with different φ or on different queries."""


class MissingFramesError(ShardError):
    """The shards have no intensity frames, and the method asked for needs them."""


class DivergedError(EvprepError):
    """Training produced a NaN or infinite loss, gradient or weight: the run stops without saving it."""
