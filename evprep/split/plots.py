"""The map of a split: bins coloured by split and role, one marker per recording, the cells behind them.

This is the picture a user looks at to trust the split: test cells shaded, training bins never inside
the buffer around them, queries and database bins of every traversal on the same streets.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never a window (and no display on servers)

import matplotlib.pyplot as plt
import pandas as pd
from matplotlib.collections import PatchCollection
from matplotlib.patches import Rectangle

from evprep.atomic import atomic_path
from evprep.manifest import Role, Split

MARKERS = ("o", "s", "^", "v", "D", "P", "X", "<", ">", "*", "h", "p")
COLOURS = {(Split.TRAIN, Role.DATABASE): "#1f77b4", (Split.TRAIN, Role.QUERY): "#17becf",
           (Split.TEST, Role.DATABASE): "#d62728", (Split.TEST, Role.QUERY): "#ff9896"}
LABELS = {key: f"{key[0]} {'database' if key[1] is Role.DATABASE else 'query'}" for key in COLOURS}


def plot_split(manifest: dict[str, Any], bins: pd.DataFrame, output: str | os.PathLike[str], *,
               title: str | None = None, max_points: int = 200_000) -> Path:
    """Write the map as PNG (or any format matplotlib infers from the suffix), atomically."""
    output = Path(output)
    fig, ax = plt.subplots(figsize=(9, 9), dpi=120)
    cell = float(manifest["cells"]["cell_m"])
    for split, colour in ((Split.TRAIN, "#1f77b4"), (Split.TEST, "#d62728")):
        patches = [Rectangle((ix * cell, iy * cell), cell, cell) for ix, iy in manifest["cells"][split]]
        ax.add_collection(PatchCollection(patches, facecolor=colour, alpha=0.08, edgecolor=colour, linewidth=0.6))
    step = max(1, len(bins) // max_points)  # thin huge datasets evenly; the picture stays the same
    shown = bins.iloc[::step]
    recordings = sorted(bins["recording"].unique())
    for r_index, recording in enumerate(recordings):
        of_recording = shown[shown["recording"] == recording]
        marker = MARKERS[r_index % len(MARKERS)]
        for key, colour in COLOURS.items():
            sel = of_recording[(of_recording["split"] == key[0]) & (of_recording["role"] == key[1])]
            if len(sel):
                ax.scatter(sel["easting"], sel["northing"], s=8, c=colour, marker=marker, linewidths=0, alpha=0.8)
    # Legend: colours for split/role, marker shapes for recordings (drawn as grey proxies).
    for key, colour in COLOURS.items():
        ax.scatter([], [], c=colour, marker="o", s=30, label=LABELS[key])
    for r_index, recording in enumerate(recordings):
        ax.scatter([], [], c="grey", marker=MARKERS[r_index % len(MARKERS)], s=30, label=recording)
    g = manifest["guarantee"]
    dmin = g["min_train_test_distance_m"]
    ax.set_title(title or (f"{len(bins):,} bins, cells {cell:g} m, buffer {g['buffer_m']:g} m, "
                           + (f"min train-test distance {dmin:.1f} m" if dmin is not None else "test only")),
                 fontsize=10)
    ax.set_xlabel(f"easting (m, {manifest['crs']})")
    ax.set_ylabel("northing (m)")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.legend(loc="best", fontsize=8, markerscale=1.0, framealpha=0.9)
    ax.grid(False)
    fig.tight_layout()
    try:
        with atomic_path(output) as tmp:
            fig.savefig(tmp, format=output.suffix.lstrip(".") or "png")
    finally:
        plt.close(fig)
    return output


def plot_shard_dir(directory: str | os.PathLike[str], output: str | os.PathLike[str]) -> Path:
    from evprep.shards import ShardSet

    with ShardSet(directory, verify=True) as shards:  # never plot bins of a damaged shard
        return plot_split(shards.manifest, shards.bins, output)
