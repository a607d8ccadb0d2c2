"""Writers of event HDF5 files in the DSEC layout and in v2e's ``--dvs_h5`` layout (formats.md §4, §5)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import h5py
import hdf5plugin
import numpy as np

from evprep.events import EventChunk, ms_to_idx


def _filters(compression: str) -> dict[str, object]:
    if compression == "none":
        return {}
    if compression == "gzip":
        return {"compression": "gzip", "compression_opts": 4}
    if compression == "blosc-zstd":  # what the released DSEC files use (filter 32001)
        return dict(hdf5plugin.Blosc(cname="zstd", clevel=1, shuffle=hdf5plugin.Blosc.SHUFFLE))
    raise ValueError(f"unknown compression {compression!r}")


def write_dsec_events(
    path: Path,
    events: EventChunk,
    *,
    t_offset: int | None = None,
    compression: str = "none",
    t_dtype: str = "<u4",
    chunk: int = 1 << 16,
) -> Path:
    """``/events/{x,y,t,p}``, ``/t_offset`` (int64 scalar) and ``/ms_to_idx`` (uint64) as in DSEC.

    ``t`` is stored relative to ``t_offset`` (default: the first event), uint32 as in the released files.
    """
    t0 = int(events.t[0]) if t_offset is None else int(t_offset)
    t_rel = events.t - t0
    kw = {"chunks": (min(chunk, max(1, len(events))),), **_filters(compression)}
    with h5py.File(path, "w") as h5:
        grp = h5.create_group("events")
        grp.create_dataset("x", data=events.x.astype("<u2"), **kw)
        grp.create_dataset("y", data=events.y.astype("<u2"), **kw)
        grp.create_dataset("t", data=t_rel.astype(t_dtype), **kw)
        grp.create_dataset("p", data=events.p.astype("u1"), **kw)
        h5.create_dataset("t_offset", data=np.int64(t0))
        h5.create_dataset("ms_to_idx", data=ms_to_idx(t_rel))
    return path


def write_v2e_h5(
    path: Path,
    events: EventChunk,
    *,
    name: str = "events",
    frames: Sequence[tuple[int, np.ndarray]] = (),
) -> Path:
    """v2e's ``--dvs_h5`` file: ``events`` (old name ``event``) (N, 4) uint32 ``[t_us, x, y, p]``, gzip, resizable.

    ``events.t`` are µs since the start of the converted input (v2e has no absolute time). With
    ``frames`` also ``frame`` (n, H, W) uint8, ``frame_ts`` (n,) uint32 µs and ``frame_idx`` (n,) uint64
    (events written before each frame), as v2e's ``--ddd_output`` does.
    """
    block = np.column_stack([events.t, events.x, events.y, events.p]).astype(np.uint32)
    with h5py.File(path, "w") as h5:
        ds = h5.create_dataset(name, shape=(0, 4), maxshape=(None, 4), dtype=np.uint32, compression="gzip")
        ds.resize((len(block), 4))
        ds[:] = block
        if frames:
            images = np.stack([f[1] for f in frames]).astype(np.uint8)
            ts = np.array([f[0] for f in frames], np.uint32)
            h5.create_dataset("frame", data=images, compression="gzip", maxshape=(None, *images.shape[1:]))
            h5.create_dataset("frame_ts", data=ts, maxshape=(None,))
            h5.create_dataset("frame_idx", data=np.searchsorted(events.t, ts).astype(np.uint64), maxshape=(None,))
    return path
