"""Writers of ROS1/ROS2 event bags (``event_camera_msgs/EventPacket``, ROS2 ``dvs_msgs/EventArray``) for tests.

Messages are built as rosbags message objects and serialised by rosbags (ROS1 or CDR), so the bytes the
readers parse by hand come from an independent serialiser.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evprep.events import EventChunk
from evprep.sources.rosmsgs import EVENT_ARRAY, EVENT_PACKET, NAVSATFIX, ros2_typestore, typestore


@dataclass(frozen=True)
class Packet:
    """The fields of one EventPacket message (``stamp_ns`` for the header and the record time)."""

    stamp_ns: int
    payload: bytes
    encoding: str
    time_base: int = 0
    width: int = 640
    height: int = 480
    seq: int = 0
    big_endian: bool = False


def _store(ros2: bool) -> Any:
    return ros2_typestore() if ros2 else typestore()


def _time(store: Any, stamp_ns: int) -> Any:
    time_type = store.types["builtin_interfaces/msg/Time"]
    return time_type(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)


def _header(store: Any, stamp_ns: int, ros2: bool, frame_id: str = "camera") -> Any:
    header = store.types["std_msgs/msg/Header"]
    stamp = _time(store, stamp_ns)
    return header(stamp=stamp, frame_id=frame_id) if ros2 else header(seq=0, stamp=stamp, frame_id=frame_id)


def serialize(store: Any, msg: Any, msgtype: str, ros2: bool) -> bytes:
    return bytes(store.serialize_cdr(msg, msgtype) if ros2 else store.serialize_ros1(msg, msgtype))


def event_packet(packet: Packet, ros2: bool) -> bytes:
    store = _store(ros2)
    msg = store.types[EVENT_PACKET](
        header=_header(store, packet.stamp_ns, ros2), height=packet.height, width=packet.width, seq=packet.seq,
        time_base=packet.time_base, encoding=packet.encoding, is_bigendian=packet.big_endian,
        events=np.frombuffer(packet.payload, np.uint8),
    )
    return serialize(store, msg, EVENT_PACKET, ros2)


def navsatfix(stamp_ns: int, lat: float, lon: float, alt: float, ros2: bool, status: int = 0) -> bytes:
    store = _store(ros2)
    status_type = store.types["sensor_msgs/msg/NavSatStatus"]
    msg = store.types[NAVSATFIX](
        header=_header(store, stamp_ns, ros2, "gps"), status=status_type(status=status, service=1),
        latitude=lat, longitude=lon, altitude=alt, position_covariance=np.zeros(9),
        position_covariance_type=0,
    )
    return serialize(store, msg, NAVSATFIX, ros2)


def dvs_event_array(stamp_ns: int, events: EventChunk, width: int, height: int, ros2: bool) -> bytes:
    store = _store(ros2)
    event_type = store.types["dvs_msgs/msg/Event"]
    items = [event_type(x=int(x), y=int(y), ts=_time(store, int(t) * 1000), polarity=bool(p))
             for x, y, t, p in zip(events.x, events.y, events.t, events.p, strict=True)]
    msg = store.types[EVENT_ARRAY](header=_header(store, stamp_ns, ros2), height=height, width=width,
                                   events=items)
    return serialize(store, msg, EVENT_ARRAY, ros2)


@dataclass(frozen=True)
class Fixes:
    t_ns: np.ndarray
    lat: np.ndarray
    lon: np.ndarray


def write_bag(path: Path, ros2: bool, topics: Sequence[tuple[str, str, Iterable[tuple[int, bytes]]]], *,
              storage: str = "sqlite3") -> Path:
    """A bag with ``(topic, msgtype, [(record_ns, raw message)])`` entries; ``storage`` sqlite3 or mcap (ROS2)."""
    store = _store(ros2)
    if ros2:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=8, storage_plugin=plugin)
    else:
        from rosbags.rosbag1 import Writer as Writer1

        writer = Writer1(path)
    with writer:
        conns = [(writer.add_connection(topic, msgtype, typestore=store), messages)
                 for topic, msgtype, messages in topics]
        entries = sorted((t, k, raw) for k, (_conn, messages) in enumerate(conns) for t, raw in messages)
        for t, k, raw in entries:
            writer.write(conns[k][0], t, raw)
    return path


def gps_topic(fixes: Fixes, ros2: bool, topic: str = "/fix") -> tuple[str, str, list[tuple[int, bytes]]]:
    return topic, NAVSATFIX, [(int(t), navsatfix(int(t), float(a), float(o), 10.0, ros2))
                              for t, a, o in zip(fixes.t_ns, fixes.lat, fixes.lon, strict=True)]


def packet_topic(packets: Sequence[Packet], ros2: bool, topic: str = "/event_camera/events"
                 ) -> tuple[str, str, list[tuple[int, bytes]]]:
    return topic, EVENT_PACKET, [(p.stamp_ns, event_packet(p, ros2)) for p in packets]
