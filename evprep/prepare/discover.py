"""Finding a dataset's recordings the way each dataset is published (and the way ``evprep synth`` writes it).

Every recording becomes a :class:`RecordingJob`: its output name, the converter (``kind``) that reads it,
its input files and its conversion options. Discovery only looks at names and folders; nothing is opened,
so a damaged file is found by its conversion task (and reported there, without stopping the others).
"""

from __future__ import annotations

import fnmatch
import os
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evprep.codecs import CODECS
from evprep.errors import ConfigError, FormatError, InputError

DATASETS = ("mvsec", "ddd17", "robotcar", "brisbane", "catalog")
KINDS = ("mvsec", "ddd17", "robotcar", "brisbane", "h5")

#: The inputs (file roles) and the options each converter takes: the options of ``evprep convert <kind>``
#: with the option name's dashes as underscores. ``frames`` and ``compression`` are common to all.
INPUTS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # kind: (required inputs, optional inputs)
    "mvsec": (("data", "gt"), ()),
    "ddd17": (("file",), ()),
    "brisbane": (("events", "nmea"), ()),
    "robotcar": (("traversal",), ("lut", "gps")),
    "h5": (("file",), ("poses",)),
}
COMMON_OPTIONS: dict[str, type | tuple[type, ...]] = {"frames": bool, "compression": str}
OPTIONS: dict[str, dict[str, type | tuple[type, ...]]] = {
    "mvsec": {"camera": str},
    "ddd17": {"rotate180": bool},
    "brisbane": {"gps_offset_s": (int, float), "traverse": str},
    "robotcar": {"camera": str, "width": int, "height": int, "seed": int, "dvs_params": str},
    "h5": {"sensor_size": str, "time_offset_us": int},
}
ROBOTCAR_CONDITIONS = "conditions.csv"
#: Derived DDD files (formats.md §2.7): exports of a recording, not recordings.
DDD_DERIVED = ("*_export.hdf5", "*.exported.hdf5")


@dataclass(frozen=True)
class RecordingJob:
    """One recording to convert: ``OUT/recordings/<name>.h5`` from ``inputs`` by the ``kind`` converter."""

    name: str
    kind: str
    inputs: dict[str, str]
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def main_input(self) -> Path:
        return Path(next(iter(self.inputs.values())))

    def input_paths(self) -> list[Path]:
        return [Path(p) for p in self.inputs.values()]


# -- options ----------------------------------------------------------------------------------------


def check_options(kind: str, options: dict[str, Any], where: str, path: Path | None = None) -> dict[str, Any]:
    """Refuse unknown option names, wrong types and unknown codecs, naming the place they came from."""
    allowed = {**COMMON_OPTIONS, **OPTIONS[kind]}
    for key, value in options.items():
        if key not in allowed:
            raise ConfigError(f"unknown option {key!r} for {kind} recordings; known: {', '.join(sorted(allowed))}",
                              path=path, where=where)
        expected = allowed[key]
        if (isinstance(value, bool) and expected is not bool) or not isinstance(value, expected):
            names = " or ".join(t.__name__ for t in (expected if isinstance(expected, tuple) else (expected,)))
            raise ConfigError(f"{key} must be {names}, got {value!r}", path=path, where=where)
    if "sensor_size" in options:
        try:
            parse_sensor_size(options["sensor_size"])
        except ConfigError as err:
            raise ConfigError(err.reason, path=path, where=where) from None
    if "compression" in options and options["compression"] not in CODECS:
        raise ConfigError(f"compression must be one of {', '.join(sorted(CODECS))}, got {options['compression']!r}",
                          path=path, where=where)
    return dict(options)


def parse_sensor_size(value: str | None) -> tuple[int, int] | None:
    """``640x480`` → (640, 480); ``None`` stays ``None`` (the converter's default)."""
    if value is None:
        return None
    try:
        width, height = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise ConfigError(f"sensor_size must be WIDTHxHEIGHT such as 640x480, got {value!r}") from None
    if width <= 0 or height <= 0:
        raise ConfigError(f"sensor_size must be positive, got {value!r}")
    return width, height


def check_dataset(dataset: str) -> str:
    if dataset not in DATASETS:
        raise ConfigError(f"unknown dataset {dataset!r}; choose one of {', '.join(DATASETS)}")
    return dataset


def load_prepare_options(config: Path | None, kind: str) -> dict[str, Any]:
    """The ``[prepare]`` table of a dataset's TOML config: conversion options for every recording."""
    check_dataset(kind)
    if config is None:
        return {}
    try:
        with config.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("no such file", path=config) from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"not valid TOML: {err}", path=config) from None
    table = data.get("prepare", {})
    if not isinstance(table, dict):
        raise ConfigError("'prepare' must be a table", path=config)
    if kind != "catalog":
        return check_options(kind, table, "[prepare]", config)
    # A catalog mixes kinds: each option must suit one of them (it reaches the recordings of those kinds).
    for key, value in table.items():
        fits = [k for k in KINDS if key in COMMON_OPTIONS or key in OPTIONS[k]]
        if not fits:
            raise ConfigError(f"unknown option {key!r} for any kind of recording", path=config, where="[prepare]")
        check_options(fits[0], {key: value}, "[prepare]", config)
    return dict(table)


def default_config(dataset: str) -> Path | None:
    """``pipelines/<dataset>.toml`` of this checkout, when it has one (the paper's settings)."""
    path = Path(__file__).resolve().parents[2] / "pipelines" / f"{dataset}.toml"
    return path if dataset != "catalog" and path.is_file() else None


# -- per dataset --------------------------------------------------------------------------------------


def discover(dataset: str, root: Path, options: dict[str, Any] | None = None,
             only: Sequence[str] = ()) -> list[RecordingJob]:
    """The recordings of ``dataset`` under ``root`` (a catalog TOML file for ``catalog``), sorted by name."""
    check_dataset(dataset)
    root = Path(root).resolve()  # workers may run in another folder
    if dataset == "catalog":
        if not root.is_file():
            raise InputError("no such catalog file (a TOML file listing the recordings)", path=root)
        jobs = read_catalog(root, options or {})
    else:
        if not root.is_dir():
            raise InputError("no such dataset folder", path=root)
        finder = {"mvsec": find_mvsec, "ddd17": find_ddd17, "robotcar": find_robotcar, "brisbane": find_brisbane}
        jobs = [RecordingJob(j.name, j.kind, j.inputs, dict(options or {})) for j in finder[dataset](root)]
    if only:
        jobs = [j for j in jobs if any(fnmatch.fnmatchcase(j.name, pattern) for pattern in only)]
        if not jobs:
            raise ConfigError(f"no recording matches the patterns {' '.join(only)}", path=root, fix="only")
    if not jobs:
        raise InputError(f"no {dataset} recordings found ({WHAT_IS_FOUND[dataset]})", path=root)
    _check_unique(jobs, root)
    for job in jobs:
        _check_inputs(job)
    return sorted(jobs, key=lambda j: j.name)


WHAT_IS_FOUND = {
    "mvsec": "expected <seq>_data.bag + <seq>_gt.bag, or the .hdf5 pair",
    "ddd17": "expected rec<time>.hdf5 files",
    "robotcar": "expected traversal folders with stereo/ or mono_*/ images and gps/ins.csv",
    "brisbane": "expected .parquet or .bag event files with an .nmea file each",
    "catalog": "the catalog has no [[recording]] entries",
}


def _check_inputs(job: RecordingJob) -> None:
    for role, value in job.inputs.items():
        path = Path(value)
        if path.exists():
            continue
        if job.kind == "mvsec" and role == "gt":
            raise InputError(f"no {path.name} beside it: MVSEC sequences come as <seq>_data + <seq>_gt pairs",
                              path=job.inputs["data"])
        raise InputError(f"no such {'folder' if role == 'traversal' else 'file'} (the {role} of recording "
                          f"{job.name!r})", path=path)


def _check_unique(jobs: list[RecordingJob], root: Path) -> None:
    seen: dict[str, RecordingJob] = {}
    for job in jobs:
        if job.name in seen:
            raise ConfigError(f"two recordings would both be named {job.name!r} ({seen[job.name].main_input} and "
                              f"{job.main_input}); recordings are identified by name", path=root)
        seen[job.name] = job


def _walk(root: Path) -> Iterable[Path]:
    """Every file under ``root`` in a stable order (hidden folders, e.g. a previous run's scratch, skipped)."""
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(files):
            if not name.startswith("."):
                yield Path(folder) / name


def find_mvsec(root: Path) -> list[RecordingJob]:
    """``<seq>_data.bag`` + ``<seq>_gt.bag`` pairs (or ``.hdf5``), in any folder below ``root``.

    A sequence published both ways is taken from the bags (the primary release; the HDF5 files came later).
    """
    by_name: dict[str, RecordingJob] = {}
    for path in _walk(root):
        for ext in (".bag", ".hdf5"):
            if not path.name.endswith(f"_data{ext}"):
                continue
            seq = path.name[: -len(f"_data{ext}")]
            gt = path.with_name(f"{seq}_gt{ext}")  # checked once the selection (--only) is made
            if seq in by_name and ext == ".hdf5":
                continue
            by_name[seq] = RecordingJob(seq, "mvsec", {"data": str(path), "gt": str(gt)})
    return list(by_name.values())


def find_ddd17(root: Path) -> list[RecordingJob]:
    """Every ``.hdf5`` drive (``rec<unix_s>.hdf5`` in the dataset's run folders), without the derived exports."""
    return [RecordingJob(path.stem, "ddd17", {"file": str(path)}) for path in _walk(root)
            if path.suffix == ".hdf5" and not any(fnmatch.fnmatchcase(path.name, d) for d in DDD_DERIVED)]


def _is_traversal(folder: Path) -> bool:
    has_images = (folder / "stereo").is_dir() or any(folder.glob("mono_*/"))
    return has_images and (folder / "gps").is_dir()


def find_robotcar(root: Path) -> list[RecordingJob]:
    """Traversal folders ``<date>/`` (stereo or mono images + ``gps/``) directly under ``root``.

    With ``root/conditions.csv`` (lines ``<traversal folder>,<condition>``, as the robotcar recipe reads it)
    only the traversals listed there are taken, named ``<condition>-<traversal>``.
    """
    conditions = root / ROBOTCAR_CONDITIONS
    if conditions.is_file():
        return _robotcar_from_conditions(root, conditions)
    return [RecordingJob(d.name, "robotcar", {"traversal": str(d)})
            for d in sorted(root.iterdir()) if d.is_dir() and not d.name.startswith(".") and _is_traversal(d)]


def _robotcar_from_conditions(root: Path, conditions: Path) -> list[RecordingJob]:
    jobs = []
    for number, line in enumerate(conditions.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) != 2 or not all(parts):
            raise FormatError(f"expected '<traversal folder>,<condition>', got {line!r}", path=conditions,
                              where=f"line {number}")
        traversal, condition = parts
        folder = root / traversal
        if not folder.is_dir():
            raise InputError(f"traversal folder {traversal!r} does not exist in {root}", path=conditions,
                              where=f"line {number}")
        jobs.append(RecordingJob(f"{condition}-{traversal}", "robotcar", {"traversal": str(folder)}))
    return jobs


def find_brisbane(root: Path) -> list[RecordingJob]:
    """Event files (``.parquet``, else ``.bag``) paired with the ``.nmea`` of the same traverse.

    The pair is found by the same stem (``<name>.parquet`` + ``<name>.nmea``, as ``evprep synth`` writes
    it) or by the traverse the file names give (``dvs_vpr_2020-04-21-17-03-03…parquet`` +
    ``…-sunset1_concat.nmea``); the recording is named after the traverse when it is known.
    """
    from evprep.sources.brisbane import detect_traverse

    files = list(_walk(root))
    nmeas = [p for p in files if p.suffix == ".nmea"]
    by_name: dict[str, RecordingJob] = {}
    for path in files:
        if path.suffix not in (".parquet", ".bag"):
            continue
        traverse = detect_traverse(path)
        same_stem = [n for n in nmeas if n.stem == path.stem]
        by_traverse = [n for n in nmeas if traverse is not None and detect_traverse(n) == traverse]
        matches = same_stem or by_traverse
        if len(matches) != 1:
            listed = ", ".join(m.name for m in matches)
            what = f"{len(matches)} .nmea files ({listed})" if matches else "no .nmea file"
            raise InputError(f"{what} for this event file: expected one with the same name or traverse", path=path)
        name = traverse or path.stem
        if name in by_name and path.suffix == ".bag":
            continue  # the denoised parquet of a traverse is preferred to its bag
        by_name[name] = RecordingJob(name, "brisbane", {"events": str(path), "nmea": str(matches[0])})
    return list(by_name.values())


# -- catalog ------------------------------------------------------------------------------------------


def read_catalog(path: Path, defaults: dict[str, Any]) -> list[RecordingJob]:
    """A TOML catalog: ``[defaults]`` options and one ``[[recording]]`` table per recording.

    Input paths are relative to the catalog's folder. ``kind`` is one of :data:`KINDS`; the other keys are
    the kind's inputs (:data:`INPUTS`) and options (:data:`OPTIONS`).
    """
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"not valid TOML: {err}", path=path) from None
    unknown = sorted(set(data) - {"defaults", "recording"})
    if unknown:
        raise ConfigError(f"unknown table {unknown[0]!r}; a catalog has [defaults] and [[recording]]", path=path)
    entries = data.get("recording", [])
    if not isinstance(entries, list):
        raise ConfigError("'recording' must be an array of tables ([[recording]])", path=path)
    catalog_defaults = data.get("defaults", {})
    return [_catalog_entry(path, k, entry, {**defaults, **catalog_defaults}) for k, entry in enumerate(entries)]


def _catalog_entry(path: Path, index: int, entry: dict[str, Any], defaults: dict[str, Any]) -> RecordingJob:
    where = f"recording {index + 1}"
    entry = dict(entry)
    name, kind = entry.pop("name", None), entry.pop("kind", None)
    if not isinstance(name, str) or not name or "/" in name:
        raise ConfigError(f"needs a name (a file stem such as 'day1'), got {name!r}", path=path, where=where)
    if kind not in KINDS:
        raise ConfigError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}", path=path, where=where)
    required, optional = INPUTS[kind]
    inputs: dict[str, str] = {}
    for role in required + optional:
        value = entry.pop(role, None)
        if value is None:
            if role in required:
                raise ConfigError(f"{kind} recordings need {role!r} (a path)", path=path, where=where)
            continue
        if not isinstance(value, str):
            raise ConfigError(f"{role} must be a path string, got {value!r}", path=path, where=where)
        inputs[role] = str((path.parent / value).resolve())
    shared = {k: v for k, v in defaults.items() if k in COMMON_OPTIONS or k in OPTIONS[kind]}
    options = check_options(kind, {**shared, **entry}, where, path)
    return RecordingJob(name, kind, inputs, options)
