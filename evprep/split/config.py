"""The configuration of ``evprep split``: one frozen dataclass, read from TOML and overridden by flags.

A TOML file either holds the keys at its top level or in a ``[split]`` table (so one pipeline file can
also carry the trainer's sections). Every key is a field of :class:`SplitConfig`; an unknown key is an
error that names it. Values with units are strings a person can read (``"time:50ms"``,
``"distance:2m"``); they are parsed and checked once, in :func:`validate`, before any work starts.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, NamedTuple

from evprep.errors import ConfigError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser, packaged as tomli
    import tomli as tomllib  # type: ignore[no-redef]


class Window(NamedTuple):
    """``kind`` is ``time`` (``value`` in µs) or ``count`` (``value`` events)."""

    kind: str
    value: int


class Stride(NamedTuple):
    """``kind`` is ``time`` (µs), ``count`` (events) or ``distance`` (``value`` in metres)."""

    kind: str
    value: float


class QueryRule(NamedTuple):
    """``random`` (``fraction`` of each split's bins are queries) or ``glob`` (recordings matching ``pattern``)."""

    kind: str
    fraction: float
    pattern: str


@dataclass(frozen=True)
class SplitConfig:
    window: str = "time:50ms"
    stride: str | None = None  # None = the window (adjacent, non-overlapping bins)
    min_events: int = 100
    max_gps_gap_s: float = 2.0
    min_speed_mps: float = 0.0  # 0 keeps standstill bins
    cell_m: float = 100.0
    test_fraction: float = 0.2  # 1.0 = everything is test (an evaluation-only dataset, as DDD17 in the paper)
    buffer_m: float | None = None  # None = delta_m
    queries: str = "random:0.25"
    lambda_m: float = 10.0
    delta_m: float = 25.0
    phi_m: float = 20.0
    random_negatives: int = 500
    hard_negatives: int = 10
    seed: int = 0
    shard_bins: int = 2048
    shard_mb: float = 512.0
    shard_codec: str = "none"  # uncompressed reads fastest (docs/split.md); blosc-lz4 is ~3x smaller on disk
    frames: bool = True

    # -- derived, parsed values ------------------------------------------------------------------
    @property
    def buffer(self) -> float:
        return self.delta_m if self.buffer_m is None else self.buffer_m

    @property
    def parsed_window(self) -> Window:
        return parse_window(self.window)

    @property
    def parsed_stride(self) -> Stride:
        if self.stride is None:
            w = self.parsed_window
            return Stride(w.kind, float(w.value))
        return parse_stride(self.stride)

    @property
    def parsed_queries(self) -> QueryRule:
        return parse_queries(self.queries)

    @property
    def max_gps_gap_us(self) -> int:
        return int(round(self.max_gps_gap_s * 1e6))

    def to_dict(self) -> dict[str, Any]:
        """The resolved configuration as written into the manifest (``buffer_m`` filled in)."""
        data = dataclasses.asdict(self)
        data["buffer_m"] = self.buffer
        if data["stride"] is None:
            data["stride"] = self.window
        return data

    def hash(self) -> str:
        """sha256 of the resolved configuration's canonical JSON: equal hashes mean equal splits."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


FIELD_NAMES = tuple(f.name for f in fields(SplitConfig))

_TIME_UNITS = {"us": 1, "ms": 1_000, "s": 1_000_000}


def parse_duration_us(text: str, *, what: str, shown: str | None = None) -> int:
    """``50ms`` → 50000; errors quote ``shown`` (the whole option value) when given."""
    shown = text if shown is None else shown
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*(us|ms|s)\s*", text)
    if not match:
        raise ConfigError(f"{what} {shown!r}: expected a duration such as 50ms, 0.5s or 20000us")
    value = float(match.group(1)) * _TIME_UNITS[match.group(2)]
    if value < 1:
        raise ConfigError(f"{what} {shown!r}: must be at least 1 µs")
    return int(round(value))


def parse_window(text: str) -> Window:
    kind, _, rest = text.partition(":")
    if kind == "time":
        return Window("time", parse_duration_us(rest, what="window", shown=text))
    if kind == "count":
        if not rest.strip().isdigit() or int(rest) < 1:
            raise ConfigError(f"window {text!r}: expected count:N with N a positive integer")
        return Window("count", int(rest))
    raise ConfigError(f"window {text!r}: expected time:<duration> (e.g. time:50ms) or count:<events>")


def parse_stride(text: str) -> Stride:
    kind, _, rest = text.partition(":")
    if kind == "time":
        return Stride("time", float(parse_duration_us(rest, what="stride", shown=text)))
    if kind == "count":
        if not rest.strip().isdigit() or int(rest) < 1:
            raise ConfigError(f"stride {text!r}: expected count:N with N a positive integer")
        return Stride("count", float(int(rest)))
    if kind == "distance":
        match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*m\s*", rest)
        if not match or float(match.group(1)) <= 0:
            raise ConfigError(f"stride {text!r}: expected distance:<metres>m with a positive distance, e.g. 2m")
        return Stride("distance", float(match.group(1)))
    raise ConfigError(f"stride {text!r}: expected time:<duration>, count:<events> or distance:<metres>m")


def parse_queries(text: str) -> QueryRule:
    if text.startswith("random:"):
        try:
            fraction = float(text.split(":", 1)[1])
        except ValueError:
            fraction = math.nan
        if not 0.0 < fraction < 1.0:
            raise ConfigError(f"queries {text!r}: expected random:<fraction> with 0 < fraction < 1")
        return QueryRule("random", fraction, "")
    if not text.strip():
        raise ConfigError("queries: expected random:<fraction> or a glob of recording names")
    return QueryRule("glob", 0.0, text)


def validate(cfg: SplitConfig) -> SplitConfig:
    """Check every value and every combination; raises :class:`ConfigError` with a whole sentence."""
    for name in FIELD_NAMES:
        value = getattr(cfg, name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{name} must be a finite number, got {value}")
    if cfg.seed < 0:
        raise ConfigError(f"seed must be 0 or more, got {cfg.seed}")
    window = cfg.parsed_window
    stride = cfg.parsed_stride
    cfg.parsed_queries  # noqa: B018 - parses and raises on a bad rule
    if stride.kind == "count" and window.kind != "count":
        raise ConfigError(f"stride {cfg.stride!r}: a count stride needs a count window, the window is {cfg.window!r}")
    if cfg.min_events < 0:
        raise ConfigError(f"min_events must be 0 or more, got {cfg.min_events}")
    if not cfg.max_gps_gap_s > 0:
        raise ConfigError(f"max_gps_gap_s must be positive, got {cfg.max_gps_gap_s}")
    if cfg.min_speed_mps < 0:
        raise ConfigError(f"min_speed_mps must be 0 or more, got {cfg.min_speed_mps}")
    if not cfg.cell_m > 0:
        raise ConfigError(f"cell_m must be positive, got {cfg.cell_m}")
    if not 0.0 < cfg.test_fraction <= 1.0:
        raise ConfigError(f"test_fraction must be more than 0 and at most 1 (1 = test only), got {cfg.test_fraction}")
    for name in ("lambda_m", "delta_m", "phi_m"):
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"{name} must be positive, got {getattr(cfg, name)}")
    if cfg.lambda_m >= cfg.delta_m:
        raise ConfigError(
            f"lambda_m ({cfg.lambda_m:g} m) must be smaller than delta_m ({cfg.delta_m:g} m): a potential positive "
            "cannot also be a negative"
        )
    if cfg.buffer < cfg.delta_m:
        raise ConfigError(
            f"buffer_m ({cfg.buffer:g} m) must be at least delta_m ({cfg.delta_m:g} m), otherwise a test place "
            "can be within delta of a training place"
        )
    if cfg.random_negatives < 1 or cfg.hard_negatives < 1:
        raise ConfigError("random_negatives and hard_negatives must be at least 1")
    if cfg.hard_negatives > cfg.random_negatives:
        raise ConfigError(
            f"hard_negatives ({cfg.hard_negatives}) cannot exceed random_negatives ({cfg.random_negatives})"
        )
    if cfg.shard_bins < 1 or not cfg.shard_mb > 0:
        raise ConfigError("shard_bins and shard_mb must be positive")
    from evprep.codecs import CODECS

    if cfg.shard_codec not in CODECS:
        raise ConfigError(f"shard_codec {cfg.shard_codec!r}: choose one of {', '.join(CODECS)}")
    return cfg


def _check_types(values: dict[str, Any], where: str) -> dict[str, Any]:
    hints = {f.name: f.type for f in fields(SplitConfig)}
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key not in hints:
            raise ConfigError(f"unknown key {key!r}; known keys: {', '.join(FIELD_NAMES)}", where=where)
        hint = str(hints[key])
        if value is None:
            if "None" not in hint:
                raise ConfigError(f"{key} must not be empty", where=where)
        elif hint.startswith("bool"):
            if not isinstance(value, bool):
                raise ConfigError(f"{key} must be true or false, got {value!r}", where=where)
        elif hint.startswith("int"):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{key} must be an integer, got {value!r}", where=where)
        elif hint.startswith("float"):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"{key} must be a number, got {value!r}", where=where)
            value = float(value)
        elif hint.startswith("str") and not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}", where=where)
        out[key] = value
    return out


def load_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The split keys of a TOML file (its ``[split]`` table if it has one, else its top level)."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("no such file", path=path) from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"not valid TOML: {err}", path=path) from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"byte {err.start}: not UTF-8 text (TOML must be UTF-8)", path=path) from None
    except IsADirectoryError:
        raise ConfigError("is a folder, expected a TOML file", path=path) from None
    if "split" in data:
        if not isinstance(data["split"], dict):
            raise ConfigError("'split' must be a table", path=path)
        section, where = data["split"], "[split]"
    else:
        # Tables at the top level belong to other tools sharing the file (the trainer's [model], [train]…).
        section = {k: v for k, v in data.items() if not isinstance(v, dict)}
        where = "top level"
        if not section:
            raise ConfigError("has no [split] table and no split keys at the top level", path=path)
    try:
        return _check_types(section, where)
    except ConfigError as err:
        raise ConfigError(err.reason, path=path, where=err.where) from None


def build_config(toml_path: str | os.PathLike[str] | None = None, **overrides: Any) -> SplitConfig:
    """Defaults ← TOML file ← overrides (``None`` overrides are ignored: the flag was not given)."""
    values: dict[str, Any] = {}
    if toml_path is not None:
        values.update(load_toml(toml_path))
    given = {k: v for k, v in overrides.items() if v is not None}
    values.update(_check_types(given, "options"))
    return validate(SplitConfig(**values))
