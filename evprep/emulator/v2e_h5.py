"""Writer of v2e's ``--dvs_h5`` layout (specs/formats.md §4, v2e-model.md §3).

Dataset ``events`` at the root, shape (N, 4), uint32, gzip, resizable to (None, 4): columns
``[t_µs, x, y, p]`` with p 1 = ON, 0 = OFF. Times are relative to the first frame (v2e's time origin) and
converted as v2e does, ``uint32(float32(t_s) · 1e6)`` (truncation, float32 rounding). With ``frames``
(v2e's ``--ddd_output``) also ``frame`` (n, H, W) uint8, ``frame_ts`` (n,) uint32 µs and ``frame_idx``
(n,) uint64, the number of events written up to that frame.

Like every evprep output, the file is written under ``<name>.partial`` and renamed when complete. The root
attribute ``t_offset_us`` (not in v2e's files) keeps the absolute µs of time zero.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from evprep.atomic import PartialFileWriter
from evprep.errors import OutputError
from evprep.events import EventChunk

#: Rows per HDF5 chunk and per write; v2e extends the dataset after every frame, we buffer.
V2E_CHUNK_ROWS = 1 << 16
UINT32_US_LIMIT = 2**32


def v2e_time_us(t_rel_us: np.ndarray) -> np.ndarray:
    """v2e's µs column: float32 seconds times 1e6, truncated to uint32."""
    seconds = (np.asarray(t_rel_us, np.float64) / 1e6).astype(np.float32)
    return (seconds * np.float32(1e6)).astype(np.uint32)


class V2eH5Writer(PartialFileWriter):
    """Streams events (and optionally frames) into a v2e-layout HDF5 file; call :meth:`commit` at the end."""

    def __init__(self, path: str | os.PathLike[str], *, t_origin_us: int, overwrite: bool = False,
                 frames: bool = False) -> None:
        partial = self._start(Path(path), overwrite)
        self.t_origin_us = int(t_origin_us)
        self._h5 = h5py.File(partial, "w")
        self._h5.attrs["t_offset_us"] = np.int64(self.t_origin_us)
        self._events = self._h5.create_dataset(
            "events", shape=(0, 4), maxshape=(None, 4), dtype="<u4", chunks=(V2E_CHUNK_ROWS, 4), compression="gzip"
        )
        self._pending: list[np.ndarray] = []
        self._pending_rows = 0
        self._n = 0
        self._with_frames = frames
        self._n_frames = 0
        self._pending_frames: list[tuple[int, int]] = []  # (frame number, µs) awaiting frame_idx

    @property
    def n_events(self) -> int:
        return self._n + self._pending_rows

    def add_events(self, chunk: EventChunk) -> None:
        if not len(chunk):
            return
        t_rel = chunk.t - self.t_origin_us
        if int(t_rel[0]) < 0 or int(t_rel[-1]) >= UINT32_US_LIMIT:
            raise OutputError(f"event time {int(t_rel[-1])} µs after the first frame does not fit v2e's uint32 µs "
                              "column (about 71.6 min)", path=self.path)
        rows = np.empty((len(chunk), 4), np.uint32)
        rows[:, 0] = v2e_time_us(t_rel)
        rows[:, 1] = chunk.x
        rows[:, 2] = chunk.y
        rows[:, 3] = chunk.p
        self._pending.append(rows)
        self._pending_rows += len(rows)
        self._resolve_frames(chunk)
        if self._pending_rows >= V2E_CHUNK_ROWS:
            self._flush()

    def add_frame(self, t_us: int, image: np.ndarray) -> None:
        """One input frame (``--ddd_output``), added before the events after it.

        The image and its time are written at once; its ``frame_idx`` (the number of events up to and
        including its time) is filled in when an event after it arrives, or at :meth:`commit`. Only the
        times of such frames wait in memory.
        """
        if not self._with_frames:
            return
        image = np.asarray(image, np.uint8)
        if "frame" not in self._h5:
            h, w = image.shape
            self._h5.create_dataset("frame", shape=(0, h, w), maxshape=(None, h, w), dtype="u1",
                                    chunks=(1, h, w), compression="gzip")
            self._h5.create_dataset("frame_ts", shape=(0,), maxshape=(None,), dtype="<u4", chunks=(4096,))
            self._h5.create_dataset("frame_idx", shape=(0,), maxshape=(None,), dtype="<u8", chunks=(4096,))
        k = self._n_frames
        for name, value in (("frame", image), ("frame_ts", v2e_time_us(np.array([t_us - self.t_origin_us]))[0]),
                            ("frame_idx", np.uint64(0))):
            ds = self._h5[name]
            ds.resize((k + 1, *ds.shape[1:]))
            ds[k] = value
        self._n_frames += 1
        self._pending_frames.append((k, int(t_us)))

    def _resolve_frames(self, chunk: EventChunk | None) -> None:
        while self._pending_frames:
            k, t_us = self._pending_frames[0]
            if chunk is None:
                index = self.n_events
            elif len(chunk) and int(chunk.t[-1]) > t_us:
                index = self.n_events - len(chunk) + int(np.searchsorted(chunk.t, t_us, side="right"))
            else:
                return
            self._pending_frames.pop(0)
            self._h5["frame_idx"][k] = np.uint64(index)

    def _flush(self) -> None:
        if not self._pending:
            return
        rows = np.concatenate(self._pending)
        self._events.resize((self._n + len(rows), 4))
        self._events[self._n:] = rows
        self._n += len(rows)
        self._pending, self._pending_rows = [], 0

    def _close_handle(self) -> None:
        self._h5.close()

    def commit(self) -> Path:
        self._resolve_frames(None)
        self._flush()
        return self._publish()
