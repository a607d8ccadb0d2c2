"""Every output goes through evprep.atomic: a write that fails half-way leaves neither a final file nor a
``.partial`` behind. Each test makes the real writer of one output kind fail after it has written something."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from evprep.atomic import (
    atomic_directory,
    atomic_path,
    check_output,
    partial_path,
    write_bytes_atomic,
    write_text_atomic,
)
from evprep.emulator.v2e_text import V2eTextWriter
from evprep.errors import OutputError, OutputExistsError
from evprep.events import EventChunk
from evprep.manifest import write_manifest
from evprep.shards import ShardSet
from evprep.split.plots import plot_split
from evprep.split.stats import write_stats
from evprep.synth.tiny import make_tiny_dataset


class DiskFull(OSError):
    pass


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny"), frames=False)


def test_check_output_refuses_an_existing_output_and_a_missing_folder(tmp_path: Path) -> None:
    (tmp_path / "a").write_text("x")
    with pytest.raises(OutputExistsError, match=r"a: output exists$") as err:
        check_output(tmp_path / "a", overwrite=False)
    assert err.value.fix == "overwrite"
    check_output(tmp_path / "a", overwrite=True)
    with pytest.raises(OutputError, match=r"nope: output folder does not exist$"):
        check_output(tmp_path / "nope" / "b", overwrite=True)


def test_atomic_path_removes_the_partial_file_when_the_block_raises(tmp_path: Path) -> None:
    out = tmp_path / "x.bin"
    with pytest.raises(DiskFull), atomic_path(out) as tmp:
        tmp.write_bytes(b"half")
        raise DiskFull
    assert leftovers(tmp_path) == []


def test_text_and_bytes_writers_leave_nothing_when_the_write_fails(tmp_path: Path) -> None:
    with pytest.raises(UnicodeEncodeError):
        write_text_atomic(tmp_path / "t.txt", "ok \ud800")  # a lone surrogate cannot be encoded
    with pytest.raises(TypeError):
        write_bytes_atomic(tmp_path / "b.bin", "not bytes")  # type: ignore[arg-type]
    assert leftovers(tmp_path) == []
    assert write_text_atomic(tmp_path / "t.txt", "fine").read_text() == "fine"


def test_manifest_fsync_failure_leaves_no_manifest(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def failing_fsync(fd: int) -> None:
        raise DiskFull("fsync failed")

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(DiskFull):
        write_manifest(tmp_path, {"format": "evprep.shards"})
    assert leftovers(tmp_path) == []


def test_stats_csv_failure_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def half_csv(self: pd.DataFrame, path: Path, **kwargs: object) -> None:
        Path(path).write_text("recording,total\n")
        raise DiskFull

    monkeypatch.setattr(pd.DataFrame, "to_csv", half_csv)
    with pytest.raises(DiskFull):
        write_stats(pd.DataFrame({"recording": ["a"], "total": [1]}), tmp_path / "stats.csv")
    assert leftovers(tmp_path) == []


def test_split_plot_failure_leaves_nothing(tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from matplotlib.figure import Figure

    def half_png(self: Figure, path: Path, **kwargs: object) -> None:
        Path(path).write_bytes(b"\x89PNG")
        raise DiskFull

    monkeypatch.setattr(Figure, "savefig", half_png)
    with ShardSet(tiny, verify=False) as shards, pytest.raises(DiskFull):
        plot_split(shards.manifest, shards.bins, tmp_path / "split.png")
    assert leftovers(tmp_path) == []


def test_v2e_text_writer_failure_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "events.txt"
    chunk = EventChunk.from_arrays(np.array([1, 2]), np.array([3, 4]), np.array([10, 20]), np.array([True, False]))
    with pytest.raises(DiskFull), V2eTextWriter(out, t_origin_us=0) as writer:
        writer.add_events(chunk)
        assert partial_path(out).exists()
        raise DiskFull
    assert leftovers(tmp_path) == []


def test_a_failing_publish_removes_the_partial_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "events.txt"
    writer = V2eTextWriter(out, t_origin_us=0)

    def failing_replace(src: object, dst: object) -> None:
        raise DiskFull("rename failed")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(DiskFull), writer:
        writer.commit()
    assert leftovers(tmp_path) == []


def test_atomic_directory_swaps_in_a_whole_folder_or_nothing(tmp_path: Path) -> None:
    out = tmp_path / "export"
    with pytest.raises(DiskFull), atomic_directory(out) as partial:
        (partial / "a.png").write_bytes(b"x")
        raise DiskFull
    assert leftovers(tmp_path) == [".export.lock"]  # the lock file stays; nothing else
    with atomic_directory(out) as partial:
        (partial / "a.png").write_bytes(b"x")
    with atomic_directory(out) as partial:
        (partial / "b.png").write_bytes(b"y")
    assert leftovers(tmp_path) == [".export.lock", "export"] and leftovers(out) == ["b.png"]
