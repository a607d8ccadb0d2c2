"""Regenerate docs/images/sample.png: the same place of the synthetic town in each condition, as the DAVIS
intensity frame and as a 50 ms bin of emulated events (red ON, blue OFF).

Usage: .venv/bin/python pipelines/make_sample_figure.py [-o docs/images/sample.png] [--seed 7] [--place 120]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from evprep.synth.traverse import Traversal, TraversalSpec
from evprep.synth.world import Town

CONDITIONS = ("day", "dusk", "night", "fog", "rain")
BIN_US = 50_000


def event_image(x: np.ndarray, y: np.ndarray, p: np.ndarray, width: int, height: int) -> np.ndarray:
    """White background; pixels with more ON than OFF events red, the others with events blue."""
    net = np.zeros((height, width), np.int32)
    np.add.at(net, (y, x), np.where(p > 0, 1, -1))
    img = np.full((height, width, 3), 255, np.uint8)
    img[net > 0] = (215, 40, 40)
    img[net < 0] = (40, 70, 215)
    return img


def condition_panels(town: Town, condition: str, place_m: float, seed: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(frame, event image, events in the bin) of a traversal passing ``place_m`` at cruise speed."""
    spec = TraversalSpec(condition, condition=condition, seed=seed, start_s_m=place_m - 6.0, distance_m=6.0,
                         start_speed_mps=9.0, render_hz=200.0)
    trav = Traversal(town, spec)
    chunks = list(trav.events())
    t = np.concatenate([c.t for c in chunks])
    x = np.concatenate([c.x for c in chunks])
    y = np.concatenate([c.y for c in chunks])
    p = np.concatenate([c.p for c in chunks])
    t_end = int(trav.motion.t_us[-1])
    sel = t >= t_end - BIN_US
    frames = list(trav.aps_frames())
    frame = frames[-1][1]
    w, h = town.camera.width, town.camera.height
    return frame, event_image(x[sel], y[sel], p[sel], w, h), int(sel.sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-o", "--output", type=Path, default=Path("docs/images/sample.png"))
    parser.add_argument("--seed", type=int, default=7, help="town seed (the quickstart's is 7)")
    parser.add_argument("--place", type=float, default=120.0, help="arc length of the place shown (m)")
    parser.add_argument("--loop", type=float, default=800.0, help="loop length of the town (m)")
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    town = Town(seed=args.seed, approx_length_m=args.loop)
    fig, axes = plt.subplots(2, len(CONDITIONS), figsize=(2.3 * len(CONDITIONS), 3.9), dpi=100)
    for k, cond in enumerate(CONDITIONS):
        frame, events, n = condition_panels(town, cond, args.place, seed=k + 1)
        axes[0, k].imshow(frame, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        axes[0, k].set_title(f"{cond}: frame", fontsize=9)
        axes[1, k].imshow(events, interpolation="nearest")
        axes[1, k].set_title(f"{n / 1000:.0f} k events / 50 ms", fontsize=9)
        for ax in axes[:, k]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.tight_layout(pad=0.3)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output)
    print(f"wrote {args.output} ({args.output.stat().st_size / 1024:.0f} KB)")


if __name__ == "__main__":
    main()
