"""ROS1 message types used by the bag readers and writers (rosbags typestore with dvs_msgs registered).

The dvs_msgs definitions are those of uzh-rpg/rpg_dvs_ros, which MVSEC and Brisbane-Event-VPR use; their
ROS md5 sums are fixed facts (specs/formats.md §1.3) and checked in the tests.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

EVENT_MSG = """\
uint16 x
uint16 y
time ts
bool polarity
"""

EVENT_ARRAY_MSG = """\
Header header
uint32 height
uint32 width
Event[] events
"""

#: event_camera_msgs/EventPacket (ros-event-camera/event_camera_msgs), for writing test bags.
EVENT_PACKET_MSG = """\
std_msgs/Header header
uint32 height
uint32 width
uint64 seq
uint64 time_base
string encoding
bool is_bigendian
uint8[] events
"""

EVENT_ARRAY = "dvs_msgs/msg/EventArray"
EVENT_PACKET = "event_camera_msgs/msg/EventPacket"
EVENT_ARRAY_MD5 = "5e8beee5a6c107e504c2e78903c224b8"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
IMAGE = "sensor_msgs/msg/Image"


def _with_event_types(store_name: str) -> Any:
    """rosbags' typestore ``store_name`` with ``dvs_msgs/Event``, ``dvs_msgs/EventArray`` and EventPacket added."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores[store_name])
    types = {}
    types.update(get_types_from_msg(EVENT_MSG, "dvs_msgs/msg/Event"))
    types.update(get_types_from_msg(EVENT_ARRAY_MSG, "dvs_msgs/msg/EventArray"))
    types.update(get_types_from_msg(EVENT_PACKET_MSG, EVENT_PACKET))
    store.register(types)
    return store


@lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS1 Noetic typestore (its Header has ``seq``) plus ``dvs_msgs`` and ``event_camera_msgs/EventPacket``."""
    return _with_event_types("ROS1_NOETIC")


@lru_cache(maxsize=1)
def ros2_typestore() -> Any:
    """The ROS2 Humble typestore plus ``dvs_msgs`` (``time`` is ``builtin_interfaces/Time``) and EventPacket."""
    return _with_event_types("ROS2_HUMBLE")


def ros1_name(msgtype: str) -> str:
    """``pkg/msg/Type`` (rosbags) → ``pkg/Type`` (how ROS1 and users write it)."""
    return msgtype.replace("/msg/", "/")
