"""Run configuration: frozen dataclasses per section, loaded from TOML with ``--set section.key=value`` overrides.

Values that the shard manifest provides (λ, δ, φ and the mining sizes) default to ``None`` here and are
filled from the manifest by :func:`resolve_from_manifest`, so the saved ``config.toml`` of a run is complete.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from evprep.errors import ConfigError

REPRESENTATIONS = ("est", "est-fixed", "evg", "ef", "4ch", "frames")
BACKBONES = ("resnet18", "resnet34", "resnet50", "vgg16", "alexnet")


@dataclass(frozen=True)
class ModelConfig:
    representation: str = "est"
    channels: int = 9  # C time channels of the voxel grids [ref]
    est_init: str = "exact"  # kernel start: "exact" trilinear (instant) or "regression" onto it (the reference)
    est_kernel: str = "table"  # "table" (fast, interpolated MLP table) or "direct" (MLP per event and channel)
    est_table_size: int = 256  # table entries per channel spacing 1/(C-1) of the fast EST (see est.py)
    # Input geometry: "reference" = the EST reference (centre square crop, nearest resize to 224×224);
    # otherwise crop ("none", "center-square" or "HxW", centred) then resize ("none" or "HxW").
    input: str = "reference"
    crop: str = "none"
    resize: str = "none"
    resize_mode: str = "nearest"
    normalize: str = "none"  # per-sample scaling of the network input: "none" [ref] or "rms" (root mean square)
    backbone: str = "resnet34"
    backbone_cut: str = "layer4"  # last ResNet stage kept: "layer4" [paper] or "layer3" (stride 16, small inputs)
    weights: str = ""  # local torchvision state_dict file; empty = random init (weights=None)
    clusters: int = 64  # NetVLAD K [ref]


@dataclass(frozen=True)
class MiningConfig:
    lambda_m: float | None = None  # potential positives within λ (manifest)
    delta_m: float | None = None  # negatives beyond δ (manifest)
    random_negatives: int | None = None  # n_sample (manifest)
    hard_negatives: int | None = None  # n_neg (manifest)
    margin: float = 0.1
    distance: str = "l2"  # distance in the loss: "l2" (the paper's eq. 12) or "squared" (the original NetVLAD)
    violation: str = "squared"  # distance of the margin test d(q,n) <= d(q,p) + m: "squared" (eq. 11) or "l2"
    cache_refresh: int = 1000  # training queries between descriptor-cache refreshes


@dataclass(frozen=True)
class TrainConfig:
    optimizer: str = "adam"
    lr: float = 1e-4
    momentum: float = 0.9
    weight_decay: float = 0.0
    lr_step_epochs: int = 10
    lr_gamma: float = 0.5
    epochs: int = 30
    queries_per_epoch: int = 0  # 0 = every training query each epoch
    batch_size: int = 4  # triplet tuples per step
    max_steps: int = 0  # 0 = no limit (total optimiser steps; for smoke runs and tests)
    patience: int = 10  # epochs without a better validation R@5 before stopping; 0 = never stop early
    validation: str = "train-holdout"  # "train-holdout" (a fraction of training queries) or "test"
    val_fraction: float = 0.1
    grad_clip: float = 0.0  # max gradient norm; 0 = no clipping
    augment_shift_px: int = 0  # training bins translated by up to ± this many sensor pixels; 0 = off
    augment_drop: float = 0.0  # fraction of a training bin's events dropped at random; 0 = off
    amp: bool = True  # bfloat16 autocast, on CUDA only
    seed: int = 0
    num_workers: int = 0
    cache_batch_size: int = 16
    log_every: int = 10
    checkpoint_every: int = 0  # steps between last.pt saves inside an epoch; 0 = at each cache refresh only
    kmeans_samples: int = 50_000
    kmeans_per_bin: int = 100
    tensorboard: bool = False
    threads: int = 0  # CPU threads of torch; 0 = automatic (evvpr/threads.py)


@dataclass(frozen=True)
class EvalConfig:
    phi_m: float | None = None  # true positive within φ (manifest)
    recall_n: tuple[int, ...] = (1, 5, 10, 20)
    no_positive: str = "keep"  # queries without a database bin within φ: "keep" (count as misses) or "drop"
    batch_size: int = 16


@dataclass(frozen=True)
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    mining: MiningConfig = field(default_factory=MiningConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {f.name: _section_dict(getattr(self, f.name)) for f in fields(self)}


def _section_dict(section: Any) -> dict[str, Any]:
    out = {}
    for f in fields(section):
        value = getattr(section, f.name)
        out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


def parse_size(text: str, what: str) -> tuple[int, int] | None:
    """``"HxW"`` → (H, W); ``"none"`` → None."""
    if text == "none":
        return None
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.isdigit() and int(p) > 0 for p in parts):
        raise ConfigError(f"expected 'none' or HEIGHTxWIDTH such as 224x224, got {text!r}", where=what)
    return int(parts[0]), int(parts[1])


def _check(config: Config) -> Config:
    m, mi, t, e = config.model, config.mining, config.train, config.eval
    choices = {
        "model.representation": (m.representation, REPRESENTATIONS),
        "model.backbone": (m.backbone, BACKBONES),
        "model.backbone_cut": (m.backbone_cut, ("layer4", "layer3")),
        "model.est_kernel": (m.est_kernel, ("table", "direct")),
        "model.est_init": (m.est_init, ("exact", "regression")),
        "model.input": (m.input, ("reference", "custom")),
        "model.resize_mode": (m.resize_mode, ("nearest", "bilinear")),
        "model.normalize": (m.normalize, ("none", "rms")),
        "mining.distance": (mi.distance, ("l2", "squared")),
        "mining.violation": (mi.violation, ("l2", "squared")),
        "train.optimizer": (t.optimizer, ("adam", "sgd")),
        "train.validation": (t.validation, ("train-holdout", "test")),
        "eval.no_positive": (e.no_positive, ("keep", "drop")),
    }
    for key, (value, allowed) in choices.items():
        if value not in allowed:
            raise ConfigError(f"expected one of {', '.join(allowed)}, got {value!r}", where=key)
    if m.crop not in ("none", "center-square"):
        parse_size(m.crop, "model.crop")
    parse_size(m.resize, "model.resize")
    if m.channels < 2:
        raise ConfigError(f"needs at least 2 time channels, got {m.channels}", where="model.channels")
    positive = {"model.clusters": m.clusters, "model.est_table_size": m.est_table_size,
                "train.epochs": t.epochs, "train.batch_size": t.batch_size, "train.lr": t.lr,
                "mining.cache_refresh": mi.cache_refresh, "eval.batch_size": e.batch_size,
                "train.cache_batch_size": t.cache_batch_size, "train.log_every": t.log_every,
                "train.kmeans_per_bin": t.kmeans_per_bin, "train.kmeans_samples": t.kmeans_samples}
    for key, value in positive.items():
        if not value > 0:
            raise ConfigError(f"must be positive, got {value}", where=key)
    for section in (m, mi, t, e):  # NaN passes every comparison below, and infinity most of them
        for f in fields(section):
            value = getattr(section, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"must be a finite number, got {value}", where=f"{_name(section)}.{f.name}")
    at_least_zero = {"train.seed": t.seed, "train.max_steps": t.max_steps,
                     "train.queries_per_epoch": t.queries_per_epoch, "train.patience": t.patience,
                     "train.num_workers": t.num_workers, "train.threads": t.threads,
                     "train.checkpoint_every": t.checkpoint_every, "train.weight_decay": t.weight_decay,
                     "train.grad_clip": t.grad_clip, "train.momentum": t.momentum, "mining.margin": mi.margin,
                     "mining.random_negatives": mi.random_negatives, "mining.hard_negatives": mi.hard_negatives}
    for key, value in at_least_zero.items():
        if value is not None and value < 0:
            raise ConfigError(f"must be 0 or more, got {value}", where=key)
    for key, value in {"train.lr_step_epochs": t.lr_step_epochs, "train.lr_gamma": t.lr_gamma}.items():
        if not value > 0:
            raise ConfigError(f"must be positive, got {value}", where=key)
    if t.augment_shift_px < 0:
        raise ConfigError(f"must be 0 or more, got {t.augment_shift_px}", where="train.augment_shift_px")
    if not 0.0 <= t.augment_drop < 1.0:
        raise ConfigError(f"must be in [0, 1), got {t.augment_drop}", where="train.augment_drop")
    if not 0.0 <= t.val_fraction < 1.0:
        raise ConfigError(f"must be in [0, 1), got {t.val_fraction}", where="train.val_fraction")
    if not e.recall_n or any(n < 1 for n in e.recall_n):
        raise ConfigError("expected a list of positive integers", where="eval.recall_n")
    for key, value in (("mining.lambda_m", mi.lambda_m), ("mining.delta_m", mi.delta_m), ("eval.phi_m", e.phi_m)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ConfigError(f"must be a positive number of metres, got {value}", where=key)
    return config


def _name(section: Any) -> str:
    return {ModelConfig: "model", MiningConfig: "mining", TrainConfig: "train", EvalConfig: "eval"}[type(section)]


def _coerce(section: str, key: str, value: Any, current: Any, annotation: str) -> Any:
    where = f"{section}.{key}"
    if "tuple" in annotation:
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise ConfigError(f"expected a list of integers, got {value!r}", where=where)
        return tuple(value)
    if "bool" in annotation:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true or false, got {value!r}", where=where)
        return value
    if "float" in annotation:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"expected a number, got {value!r}", where=where)
        return float(value)
    if "int" in annotation:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"expected an integer, got {value!r}", where=where)
        return value
    if not isinstance(value, str):
        raise ConfigError(f"expected a string, got {value!r}", where=where)
    return value


def apply_values(config: Config, values: dict[str, Any], origin: str = "config") -> Config:
    """Apply a nested ``{section: {key: value}}`` mapping; unknown names and wrong types are ConfigErrors."""
    sections = {f.name: getattr(config, f.name) for f in fields(config)}
    updated = dict(sections)
    for section, entries in values.items():
        if section not in sections:
            raise ConfigError(f"unknown section [{section}]; expected one of {', '.join(sections)}", path=origin)
        if not isinstance(entries, dict):
            raise ConfigError(f"[{section}] must be a table", path=origin)
        known = {f.name: f for f in fields(sections[section])}
        changes = {}
        for key, value in entries.items():
            if key not in known:
                raise ConfigError(f"unknown key {section}.{key}; expected one of {', '.join(known)}", path=origin)
            current = getattr(sections[section], key)
            changes[key] = _coerce(section, key, value, current, str(known[key].type))
        updated[section] = replace(updated[section], **changes)
    return _check(Config(**updated))


def parse_override(text: str) -> tuple[str, str, Any]:
    """``section.key=value``; the value is read as a TOML value, or as a plain string when it is not one."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"expected section.key=value, got {text!r}", where="--set")
    name, raw = text.split("=", 1)
    section, key = name.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return section, key, value


def load_config(path: Path | None = None, overrides: tuple[str, ...] | list[str] = ()) -> Config:
    """Defaults ← TOML file ← ``--set`` overrides (later wins)."""
    config = Config()
    if path is not None:
        try:
            data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError("no such configuration file", path=path) from None
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"not valid TOML: {err}", path=path) from None
        data.pop("split", None)  # `evprep split`'s table: one pipeline file can hold both (docs/split.md)
        config = apply_values(config, data, origin=str(path))
    nested: dict[str, dict[str, Any]] = {}
    for text in overrides:
        section, key, value = parse_override(text)
        nested.setdefault(section, {})[key] = value
    return apply_values(config, nested, origin="--set") if nested else config


def config_from_dict(data: dict[str, Any]) -> Config:
    return apply_values(Config(), {k: {kk: vv for kk, vv in v.items() if vv is not None} for k, v in data.items()})


def resolve_from_manifest(config: Config, thresholds: dict[str, Any]) -> Config:
    """Fill λ, δ, φ and the mining sizes that the configuration leaves to the shard manifest."""
    mi, ev = config.mining, config.eval
    try:
        mining = replace(
            mi,
            lambda_m=mi.lambda_m if mi.lambda_m is not None else float(thresholds["lambda_m"]),
            delta_m=mi.delta_m if mi.delta_m is not None else float(thresholds["delta_m"]),
            random_negatives=mi.random_negatives if mi.random_negatives is not None
            else int(thresholds["random_negatives"]),
            hard_negatives=mi.hard_negatives if mi.hard_negatives is not None else int(thresholds["hard_negatives"]),
        )
        evaluation = replace(ev, phi_m=ev.phi_m if ev.phi_m is not None else float(thresholds["phi_m"]))
    except KeyError as err:
        raise ConfigError(f"the shard manifest has no threshold {err.args[0]}; set it with --set") from None
    return _check(replace(config, mining=mining, eval=evaluation))


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    escaped = str(value).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{escaped}"'


def to_toml(config: Config) -> str:
    """The resolved configuration as TOML (keys still ``None`` are left out: they come from the manifest)."""
    lines = []
    for section, entries in config.to_dict().items():
        lines.append(f"[{section}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in entries.items() if v is not None)
        lines.append("")
    return "\n".join(lines)


__all__ = ["BACKBONES", "REPRESENTATIONS", "Config", "EvalConfig", "MiningConfig", "ModelConfig", "TrainConfig",
           "apply_values", "config_from_dict", "load_config", "parse_override", "parse_size",
           "resolve_from_manifest", "to_toml"]
