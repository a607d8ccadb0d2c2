"""The hand-made split case whose statistics are known (shared by test_stats and test_cli_split).

Two noiseless drives east along one straight road at 10 m/s, 2000 events/s, 1 s bins (centres every
10 m, at 5, 15, 25, ... m):

* ``a`` (database): 0–300 m, 30 bins; no events during [5 s, 6 s) → the bin at 55 m is dropped (few_events).
  Bins per 100 m cell (cell k holds the centres 100k + 5 ... 100k + 95 m): 9, 10, 10, 0.
* ``b`` (queries): 0–400 m, 40 bins; no pose fix strictly between 20 s and 23 s → the bins at 205, 215, 225 m
  are dropped (gps_gap). Bins per cell: 10, 10, 7, 10.

With ``test_fraction=0.25`` exactly one of the four cells becomes the test cell (any single cell is
nearer the target of 16.5 bins than any two). The 25 m buffer removes the training bins 10 m and 20 m
from the test cell's outermost bins. λ = 12 m (every b bin is 0 or 10 m from an a bin), φ = 20 m.
``EXPECTED[k]`` is the table for test cell k, worked out by hand; with cell 3 the test split would
have no database bins (a never drives there), which the split refuses.
"""

from __future__ import annotations

from pathlib import Path

from evprep.synth.tiny import write_straight_drive

CONFIG = {"window": "time:1s", "min_events": 10, "cell_m": 100.0, "test_fraction": 0.25, "buffer_m": 25.0,
          "queries": "b", "lambda_m": 12.0, "delta_m": 25.0, "phi_m": 20.0, "random_negatives": 300,
          "hard_negatives": 10, "frames": False}

# k: {recording: (db_train, q_train, db_test, q_test, buffer_removed, q_train_without, q_test_without)}
EXPECTED = {
    0: {"a": (18, 0, 9, 0, 2, 0, 0), "b": (0, 25, 0, 10, 2, 9, 0)},
    1: {"a": (15, 0, 10, 0, 4, 0, 0), "b": (0, 25, 0, 10, 2, 9, 0)},
    2: {"a": (17, 0, 10, 0, 2, 0, 0), "b": (0, 26, 0, 7, 4, 8, 0)},
}


def write_hand_made(directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    a = write_straight_drive(directory / "a.h5", length_m=300.0, silent=((5.0, 6.0),), seed=1)
    b = write_straight_drive(directory / "b.h5", length_m=400.0, pose_gaps=((20.0, 23.0),), seed=2,
                             t0_us=1_600_000_000_000_000 + 86_400_000_000)
    return [a, b]
