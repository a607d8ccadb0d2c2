"""The split statistics table: one row per recording with the paper's columns, plus an ``all`` row.

Columns (the paper's appendix tables first): ``total`` (bins in the shards), ``db_train``, ``q_train``,
``db_test``, ``q_test``, ``random_negatives``, ``hard_negatives``; then ``duration_s``, ``distance_m``,
``events`` (of the recording), ``mean_events_per_bin`` (of its bins in the shards), the bins dropped by
each reason, the training bins removed by the buffer, and the queries without a positive per split.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from evprep.atomic import atomic_path
from evprep.manifest import Role, Split
from evprep.split.binning import DROP_REASONS
from evprep.split.geometry import SplitLabel

PAPER_COLUMNS = ("total", "db_train", "q_train", "db_test", "q_test", "random_negatives", "hard_negatives")
COLUMNS = (
    "recording", *PAPER_COLUMNS, "duration_s", "distance_m", "events", "mean_events_per_bin",
    *(f"dropped_{r}" for r in DROP_REASONS), "buffer_removed", "q_train_without_positive", "q_test_without_positive",
)


def _split_names(split: pd.Series) -> np.ndarray:
    # Bins tables carry the split as text ("train"/"test"); the builder's working table as SplitLabel codes.
    if split.dtype == object or pd.api.types.is_string_dtype(split):
        return split.to_numpy()
    codes = split.to_numpy()
    return np.select([codes == SplitLabel.TRAIN, codes == SplitLabel.TEST], [Split.TRAIN.value, Split.TEST.value], "")


def stats_from_parts(manifest: dict[str, Any], bins: pd.DataFrame) -> pd.DataFrame:
    """The table from a manifest and a bins table (columns recording, split, role, has_positive, n_events)."""
    split = _split_names(bins["split"])
    train, test = split == Split.TRAIN, split == Split.TEST
    query, database = bins["role"].to_numpy() == Role.QUERY, bins["role"].to_numpy() == Role.DATABASE
    has = bins["has_positive"].to_numpy().astype(bool)
    n_events = (bins["n_events"].to_numpy() if "n_events" in bins
                else (bins["ev_hi"] - bins["ev_lo"]).to_numpy())
    rec = bins["recording"].to_numpy()
    thresholds = manifest["thresholds"]
    rows = []
    for facts in manifest["recordings"]:
        this = rec == facts["name"]
        q_train, q_test = this & train & query, this & test & query
        total = int(this.sum())
        rows.append({
            "recording": facts["name"],
            "total": total,
            "db_train": int((this & train & database).sum()),
            "q_train": int(q_train.sum()),
            "db_test": int((this & test & database).sum()),
            "q_test": int(q_test.sum()),
            "random_negatives": int(thresholds["random_negatives"]),
            "hard_negatives": int(thresholds["hard_negatives"]),
            "duration_s": float(facts["duration_s"]),
            "distance_m": float(facts["distance_m"]),
            "events": int(facts["events"]),
            "mean_events_per_bin": float(n_events[this].mean()) if total else 0.0,
            **{f"dropped_{r}": int(facts["dropped"].get(r, 0)) for r in DROP_REASONS},
            "buffer_removed": int(facts["buffer_removed"]),
            "q_train_without_positive": int((q_train & ~has).sum()),
            "q_test_without_positive": int((q_test & ~has).sum()),
        })
    table = pd.DataFrame(rows, columns=list(COLUMNS))
    all_row: dict[str, Any] = {c: table[c].sum() for c in COLUMNS[1:]}
    all_row["recording"] = "all"
    all_row["random_negatives"] = int(thresholds["random_negatives"])
    all_row["hard_negatives"] = int(thresholds["hard_negatives"])
    all_row["mean_events_per_bin"] = float(n_events.mean()) if len(n_events) else 0.0
    table = pd.concat([table, pd.DataFrame([all_row], columns=list(COLUMNS))], ignore_index=True)
    for c in COLUMNS[1:]:
        if c not in ("duration_s", "distance_m", "mean_events_per_bin"):
            table[c] = table[c].astype(np.int64)
    return table


def shard_stats(directory: str | os.PathLike[str]) -> pd.DataFrame:
    """The table of a shard directory, from the manifest and the bins tables of shards whose sha256 matches."""
    from evprep.shards import ShardSet

    with ShardSet(Path(directory), verify=True) as shards:  # never count bins of a damaged shard
        return stats_from_parts(shards.manifest, shards.bins)


def write_stats(table: pd.DataFrame, path: str | os.PathLike[str]) -> Path:
    """CSV, published atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        table.to_csv(tmp, index=False, float_format="%.3f")
    return path


def shard_dir_summary(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """What ``evprep info DIR`` shows for a shard directory (from the manifest only: fast, no hashing)."""
    from evprep.manifest import read_manifest

    m = read_manifest(directory)
    c = m.get("counts", {})
    g = m.get("guarantee", {})
    return {
        "path": str(directory),
        "format_version": m["format_version"],
        "evprep_version": m.get("evprep_version"),
        "recordings": [r["name"] for r in m.get("recordings", [])],
        "sensor_size": m["sensor_size"],
        "crs": m["crs"],
        "has_frames": m.get("has_frames", False),
        "config": m.get("config", {}),
        "thresholds": m["thresholds"],
        "shards": {split.value: sum(1 for s in m["shards"] if s["split"] == split) for split in Split},
        "bytes": sum(int(s.get("bytes", 0)) for s in m["shards"]),
        "counts": c,
        "guarantee": g,
        # info reads the manifest only: the shards' checksums are evprep verify's (and stats', plot's) job.
        "checksums_verified": False,
    }


def format_shard_dir_summary(s: dict[str, Any]) -> list[str]:
    c, g, t, cfg = s["counts"], s["guarantee"], s["thresholds"], s["config"]
    width, height = s["sensor_size"]
    dmin = g.get("min_train_test_distance_m")
    lines = [
        f"{s['path']} (shard directory)",
        f"  recordings  {len(s['recordings'])}: {', '.join(s['recordings'])}",
        f"  sensor      {width} x {height}" + (", with frames" if s["has_frames"] else ""),
        f"  crs         {s['crs']}",
        f"  bins        window {cfg.get('window')}, stride {cfg.get('stride')}, cells {cfg.get('cell_m')} m",
        f"  train       {c.get('db_train', 0):,} database + {c.get('q_train', 0):,} queries "
        f"in {s['shards']['train']} shards",
        f"  test        {c.get('db_test', 0):,} database + {c.get('q_test', 0):,} queries "
        f"in {s['shards']['test']} shards",
        f"  thresholds  lambda {t['lambda_m']:g} m, delta {t['delta_m']:g} m, phi {t['phi_m']:g} m, "
        f"negatives {t['random_negatives']} random / {t['hard_negatives']} hard",
        f"  guarantee   no test bin within {g.get('buffer_m', 0):g} m of a training bin: "
        + ("holds" if g.get("holds") else "DOES NOT HOLD")
        + (f" (minimum distance {dmin:.1f} m)" if dmin is not None else " (no training split)"),
        f"  size        {s['bytes'] / 1e6:,.1f} MB (shard checksums not verified: run evprep verify)",
    ]
    return lines
