"""The trainer's outputs go through evprep.atomic: a failed write leaves neither the file nor a ``.partial``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from evvpr.checkpoint import save_checkpoint
from evvpr.evaluate import RecallTable, write_embeddings, write_recalls


class DiskFull(OSError):
    pass


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def recall_table() -> RecallTable:
    return RecallTable(pd.DataFrame([{"recording": "all", "queries": 4, "without_positive": 0, "R@1": 50.0,
                                      "R@5": 100.0}]), 20.0, "keep")


def test_recall_files_are_complete_or_absent(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from matplotlib.figure import Figure

    def half_png(self: Figure, path: Path, **kwargs: object) -> None:
        Path(path).write_bytes(b"\x89PNG")
        raise DiskFull

    written = write_recalls(recall_table(), tmp_path / "ok")
    assert [p.name for p in written] == ["recalls.csv", "recalls.json", "recall_at_n.png"]
    monkeypatch.setattr(Figure, "savefig", half_png)
    with pytest.raises(DiskFull):
        write_recalls(recall_table(), tmp_path / "bad")
    assert leftovers(tmp_path / "bad") == ["recalls.csv", "recalls.json"]  # the plot is absent, not half-written


def test_descriptors_file_failure_leaves_nothing(tmp_path: Path) -> None:
    bins = pd.DataFrame({"id": [0], "role": [0], "t_start": [0], "t_end": [1], "easting": [0.0], "northing": [0.0],
                         "lat": [0.0], "lon": [0.0], "split": ["test"]})  # no "recording" column: the write fails
    with pytest.raises(KeyError):
        write_embeddings(tmp_path / "d.h5", np.zeros((1, 4)), bins, checkpoint=tmp_path / "c.pt", crs="local",
                         config_toml="")
    assert leftovers(tmp_path) == []


def test_checkpoint_failure_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def half_save(obj: object, path: Path) -> None:
        Path(path).write_bytes(b"PK")
        raise DiskFull

    monkeypatch.setattr(torch, "save", half_save)
    with pytest.raises(DiskFull):
        save_checkpoint(tmp_path / "last.pt", {"step": 1})
    assert leftovers(tmp_path) == []
