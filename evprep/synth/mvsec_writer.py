"""Writers of MVSEC-layout files (data + gt bags, data + gt HDF5) from arrays, for tests and samples.

Bags are written with rosbags' ``Writer`` and the registered ``dvs_msgs`` types, so connections carry
the real md5 sums and message definitions. EventArray payloads are packed with numpy (the exact ROS1
serialisation, checked against rosbags' ``serialize_ros1`` in the tests) because building one Python
object per event would make sample generation slower than the conversion it feeds.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from evprep.events import EventChunk
from evprep.sources.rosbag import RAW_EVENT_DTYPE
from evprep.sources.rosmsgs import EVENT_ARRAY, IMAGE, NAVSATFIX, POSE_STAMPED, typestore

SENSOR_W, SENSOR_H = 346, 260


@dataclass(frozen=True)
class GpsFixes:
    t: np.ndarray  # absolute µs
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    status: np.ndarray  # NavSatStatus.status: -1 no fix, 0 fix, 1 SBAS, 2 GBAS


@dataclass(frozen=True)
class LocalPoses:
    t: np.ndarray  # absolute µs
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray


def pack_header(seq: int, t_us: int, frame_id: str) -> bytes:
    fid = frame_id.encode()
    return struct.pack("<IIII", seq, t_us // 1_000_000, (t_us % 1_000_000) * 1000, len(fid)) + fid


def pack_event_array(seq: int, t_us: int, events: EventChunk, frame_id: str = "") -> bytes:
    """The ROS1 serialisation of a ``dvs_msgs/EventArray`` holding ``events``."""
    packed = np.empty(len(events), dtype=RAW_EVENT_DTYPE)
    packed["x"], packed["y"] = events.x, events.y
    packed["s"] = events.t // 1_000_000
    packed["ns"] = (events.t % 1_000_000) * 1000
    packed["p"] = events.p
    return pack_header(seq, t_us, frame_id) + struct.pack("<III", SENSOR_H, SENSOR_W, len(events)) + packed.tobytes()


def split_messages(events: EventChunk, message_us: int) -> Iterable[EventChunk]:
    """Cut events into messages of ``message_us`` (the DAVIS driver publishes at a fixed rate)."""
    if len(events) == 0:
        return
    t0 = int(events.t[0])
    bucket = (events.t - t0) // message_us
    bounds = np.flatnonzero(np.diff(bucket)) + 1
    start = 0
    for stop in [*bounds.tolist(), len(events)]:
        yield events[start:stop]
        start = stop


def _time(ts, t_us: int):  # type: ignore[no-untyped-def]
    return ts.types["builtin_interfaces/msg/Time"](sec=t_us // 1_000_000, nanosec=(t_us % 1_000_000) * 1000)


def _header(ts, seq: int, t_us: int, frame_id: str):  # type: ignore[no-untyped-def]
    return ts.types["std_msgs/msg/Header"](seq=seq, stamp=_time(ts, t_us), frame_id=frame_id)


def image_message(seq: int, t_us: int, image: np.ndarray, frame_id: str = "davis_left") -> bytes:
    ts = typestore()
    h, w = image.shape
    msg = ts.types[IMAGE](
        header=_header(ts, seq, t_us, frame_id), height=h, width=w, encoding="mono8", is_bigendian=0,
        step=w, data=np.ascontiguousarray(image, dtype=np.uint8).reshape(-1),
    )
    return bytes(ts.serialize_ros1(msg, IMAGE))


def navsatfix_message(seq: int, t_us: int, lat: float, lon: float, alt: float, status: int) -> bytes:
    ts = typestore()
    msg = ts.types[NAVSATFIX](
        header=_header(ts, seq, t_us, "gps"),
        status=ts.types["sensor_msgs/msg/NavSatStatus"](status=int(status), service=1),
        latitude=float(lat), longitude=float(lon), altitude=float(alt),
        position_covariance=np.zeros(9, dtype=np.float64), position_covariance_type=0,
    )
    return bytes(ts.serialize_ros1(msg, NAVSATFIX))


def pose_message(seq: int, t_us: int, x: float, y: float, z: float) -> bytes:
    ts = typestore()
    geo = "geometry_msgs/msg/"
    msg = ts.types[POSE_STAMPED](
        header=_header(ts, seq, t_us, "map"),
        pose=ts.types[geo + "Pose"](
            position=ts.types[geo + "Point"](x=float(x), y=float(y), z=float(z)),
            orientation=ts.types[geo + "Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        ),
    )
    return bytes(ts.serialize_ros1(msg, POSE_STAMPED))


def write_mvsec_data_bag(
    path: Path,
    events: Iterable[EventChunk] | EventChunk,
    frames: Iterable[tuple[int, np.ndarray]] = (),
    *,
    camera: str = "left",
    message_us: int = 33_333,
) -> Path:
    """A ``<seq>_data.bag``: EventArray messages (one per ``message_us``) and mono8 frames.

    The default of 30 messages per second is the DAVIS ROS driver's default streaming rate (an
    assumption about MVSEC's bags: the dataset pages do not state the rate).
    """
    from rosbags.rosbag1 import Writer

    ts = typestore()
    path.unlink(missing_ok=True)
    chunks = [events] if isinstance(events, EventChunk) else events
    with Writer(path) as writer:
        ev_conn = writer.add_connection(f"/davis/{camera}/events", EVENT_ARRAY, typestore=ts)
        img_conn = writer.add_connection(f"/davis/{camera}/image_raw", IMAGE, typestore=ts)
        pending = sorted(frames, key=lambda f: f[0])
        fi = 0
        seq = 0
        for chunk in chunks:
            for msg_events in split_messages(chunk, message_us):
                t_msg = int(msg_events.t[-1])
                while fi < len(pending) and pending[fi][0] <= t_msg:
                    t_f, img = pending[fi]
                    writer.write(img_conn, t_f * 1000, image_message(fi, t_f, img, f"davis_{camera}"))
                    fi += 1
                writer.write(ev_conn, t_msg * 1000, pack_event_array(seq, t_msg, msg_events))
                seq += 1
        for t_f, img in pending[fi:]:
            writer.write(img_conn, t_f * 1000, image_message(fi, t_f, img, f"davis_{camera}"))
            fi += 1
    return path


def write_mvsec_gt_bag(path: Path, gps: GpsFixes | None = None, poses: LocalPoses | None = None) -> Path:
    """A ``<seq>_gt.bag`` with ``/gps/fix`` and/or ``/davis/left/pose``."""
    from rosbags.rosbag1 import Writer

    ts = typestore()
    path.unlink(missing_ok=True)
    records: list[tuple[int, int, bytes]] = []  # (t_us, connection slot, raw)
    if gps is not None:
        for i in range(len(gps.t)):
            raw = navsatfix_message(i, int(gps.t[i]), gps.lat[i], gps.lon[i], gps.alt[i], int(gps.status[i]))
            records.append((int(gps.t[i]), 0, raw))
    if poses is not None:
        for i in range(len(poses.t)):
            records.append((int(poses.t[i]), 1, pose_message(i, int(poses.t[i]), poses.x[i], poses.y[i], poses.z[i])))
    records.sort(key=lambda r: r[0])
    with Writer(path) as writer:
        conns = {}
        if gps is not None:
            conns[0] = writer.add_connection("/gps/fix", NAVSATFIX, typestore=ts)
        if poses is not None:
            conns[1] = writer.add_connection("/davis/left/pose", POSE_STAMPED, typestore=ts)
        for t_us, slot, raw in records:
            writer.write(conns[slot], t_us * 1000, raw)
    return path


def write_mvsec_hdf5(
    data_path: Path,
    gt_path: Path,
    events: EventChunk,
    poses: LocalPoses,
    frames: list[tuple[int, np.ndarray]] | None = None,
    *,
    camera: str = "left",
) -> tuple[Path, Path]:
    """``<seq>_data.hdf5`` and ``<seq>_gt.hdf5`` in the layout of MVSEC's converter (formats.md §1.4)."""
    with h5py.File(data_path, "w") as h5:
        block = np.column_stack([events.x, events.y, events.t / 1e6, events.p.astype(np.float64) * 2 - 1])
        h5.create_dataset(f"davis/{camera}/events", data=block.astype(np.float64))
        if frames:
            imgs = np.stack([f[1] for f in frames]).astype(np.uint8)
            ts_s = np.array([f[0] for f in frames], dtype=np.float64) / 1e6
            h5.create_dataset(f"davis/{camera}/image_raw", data=imgs, compression="lzf",
                              chunks=(1, *imgs.shape[1:]))
            h5.create_dataset(f"davis/{camera}/image_raw_ts", data=ts_s)
            inds = np.searchsorted(events.t / 1e6, ts_s) - 1
            h5.create_dataset(f"davis/{camera}/image_raw_event_inds", data=inds.astype(np.int64))
    with h5py.File(gt_path, "w") as h5:
        mats = np.tile(np.eye(4), (len(poses.t), 1, 1))
        mats[:, 0, 3], mats[:, 1, 3], mats[:, 2, 3] = poses.x, poses.y, poses.z
        h5.create_dataset("davis/left/pose", data=mats)
        h5.create_dataset("davis/left/pose_ts", data=np.asarray(poses.t, np.float64) / 1e6)
    return data_path, gt_path
