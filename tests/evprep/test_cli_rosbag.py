"""CLI behaviour of convert rosbag on the real bags: exact lines, exit codes, nothing under the output name."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from evprep.recording import Recording
from evprep.sources.evt3 import decode_per_word
from evprep.synth.eventbag_writer import Packet, packet_topic, write_bag
from tests.cli import evprep as run
from tests.evprep.realdata import real_file
from tests.evprep.sources.test_eventbag import EVT3_OFFSET_S, LIBCAER_OFFSET_S, read_packets

EVT3_BAG = real_file("event_camera_py/test_events_1.bag")
LIBCAER_BAG = real_file("event_camera_codecs/test_data_libcaer_rollover")
GPS_BAG = real_file("rosbags/rl_test1.bag")


@pytest.fixture
def here(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def convert(bag: object, *extra: object) -> tuple[int, str]:
    return run("convert", "rosbag", bag, "-o", "out.h5", "--quiet", *extra)


def test_real_evt3_bag_with_the_real_gps_shifted_onto_it(here):
    code, out = convert(EVT3_BAG, "--gps-bag", GPS_BAG, "--gps-offset", EVT3_OFFSET_S)
    assert code == 0, out
    lines = out.splitlines()
    assert lines[0] == "wrote out.h5"
    assert lines[1] == "  events 343,474 over 2.1 s, frames 0, poses 989 (EPSG:32619, 395 m)"
    assert lines[3] == "  skipped or repaired: evt3_words_before_time 2"
    assert lines[4] == "  /event_camera/events (event_camera_msgs/EventPacket, evt3), sensor 640x480, 517 messages"
    assert lines[5].startswith("  GPS /fix of rl_test1.bag, offset +243720952.000 s; clock: ROS = sensor + ")
    with Recording(here / "out.h5") as rec:
        assert rec.n_events == 343_474 and rec.sensor_size == (640, 480)


def test_real_libcaer_bag(here):
    code, out = convert(LIBCAER_BAG, "--gps-bag", GPS_BAG, "--gps-offset", LIBCAER_OFFSET_S)
    assert code == 0, out
    assert out.splitlines()[1] == "  events 334,331 over 2.0 s, frames 0, poses 989 (EPSG:32619, 395 m)"
    assert out.splitlines()[3] == ("  /event_camera/events (event_camera_msgs/EventPacket, libcaer), sensor 640x480, "
                                   "201 messages")


def test_gps_that_does_not_overlap_the_events(here):
    assert convert(EVT3_BAG, "--gps-bag", GPS_BAG) == (1, (
        f"Error: {GPS_BAG}: topic /fix: the GPS fixes (2015-05-21 19:11:38 to 2015-05-21 19:18:13 UTC) do not "
        "overlap the events of test_events_1.bag (2023-02-09 15:29:10 to 2023-02-09 15:29:12 UTC); align the "
        "clocks with --gps-offset SECONDS\n"))
    assert convert(EVT3_BAG, "--gps-bag", GPS_BAG, "--gps-offset", EVT3_OFFSET_S + 500)[1].startswith(
        f"Error: {GPS_BAG}: topic /fix: the shifted GPS fixes (2023-02-09 15:35:50 to")
    assert not (here / "out.h5").exists()


def test_bag_with_no_event_topic_lists_its_topics(here):
    assert convert(GPS_BAG) == (1, (
        f"Error: {GPS_BAG}: no event topic (dvs_msgs/EventArray or event_camera_msgs/EventPacket); the bag has: "
        "/fix (sensor_msgs/NavSatFix), /husky_velocity_controller/odom (nav_msgs/Odometry), "
        "/imu/data (sensor_msgs/Imu)\n"))


def test_event_bag_without_gps(here):
    assert convert(EVT3_BAG) == (1, (
        f"Error: {EVT3_BAG}: no GPS topic (sensor_msgs/NavSatFix); the bag has: /event_camera/events "
        "(event_camera_msgs/EventPacket)\n"))


def rewritten(path: Path, encoding: str | None = None, damage: bool = False) -> Path:
    """The real EVT3 messages written again by rosbags, with another encoding or damaged payloads."""
    packets = []
    for k, m in enumerate(read_packets(EVT3_BAG)):
        payload = bytes(m.payload)
        if damage and k % 50 == 7:
            payload = payload[:-1]  # a cut word
        if damage and k % 50 == 20:
            payload = payload[:10] + b"\x00\xd0" + payload[12:]  # an undefined code (13) replaces a word
        packets.append(Packet(m.stamp_ns, payload, encoding or m.encoding, m.time_base, m.width, m.height, m.seq))
    return write_bag(path, False, [packet_topic(packets, False)])


def test_unsupported_encoding_names_the_supported_ones(here):
    rewritten(here / "evt21.bag", encoding="evt21")
    assert convert("evt21.bag", "--gps-bag", GPS_BAG) == (1, (
        "Error: evt21.bag: topic /event_camera/events: encoding 'evt21' is not supported "
        "(supported: evt3, libcaer, mono)\n"))


def test_damaged_evt3_payloads_are_skipped_and_counted(here):
    bag = rewritten(here / "damaged.bag", damage=True)
    code, out = convert(bag, "--gps-bag", GPS_BAG, "--gps-offset", EVT3_OFFSET_S)
    assert code == 0, out
    words = np.concatenate([m.payload[: len(m.payload) // 2 * 2] for m in read_packets(bag)]).view("<u2")
    expected = len(decode_per_word(words, 640, 480))
    assert expected < 343_474
    assert out.splitlines()[1].startswith(f"  events {expected:,} over 2.1 s")
    assert out.splitlines()[3] == ("  skipped or repaired: evt3_partial_words 11, evt3_words_before_time 2, "
                                   "evt3_words_undefined 10")


def test_truncated_bags(here):
    cut = here / "cut.bag"
    cut.write_bytes(EVT3_BAG.read_bytes()[:1_500_000])
    assert convert("cut.bag", "--gps-bag", GPS_BAG) == (1, (
        "Error: cut.bag: truncated ROS bag: the header puts the index at byte 2,315,444 but the file ends at byte "
        "1,500,000; an interrupted recording can be repaired with 'rosbag reindex'\n"))
    folder = here / "cut2"
    shutil.copytree(LIBCAER_BAG, folder)
    db3 = folder / "libcaer_rollover_0.db3"
    db3.chmod(0o644)
    db3.write_bytes(db3.read_bytes()[:1_000_000])
    assert convert("cut2", "--gps-bag", GPS_BAG) == (1, (
        "Error: cut2: unreadable ROS2 bag (Cannot open database cut2/libcaer_rollover_0.db3: database disk image "
        "is malformed)\n"))
    assert not (here / "out.h5").exists()


def test_option_and_path_errors(here):
    assert convert(EVT3_BAG, "--width", 640) == (1, (
        "Error: give both --width and --height, or neither (then the messages give the size)\n"))
    assert convert("missing.bag") == (1, "Error: missing.bag: no such file or folder\n")
    (here / "notes.bag").write_text("hello world, this is text")
    assert convert("notes.bag") == (1, (
        "Error: notes.bag: not a ROS bag (.bag, .db3, .mcap or a ROS2 bag folder; starts with b'hello wo')\n"))
    assert convert(EVT3_BAG, "--events-topic", "/dvs/events") == (1, (
        f"Error: {EVT3_BAG}: no topic /dvs/events; the bag has: /event_camera/events "
        "(event_camera_msgs/EventPacket)\n"))
    assert convert(EVT3_BAG, "--gps-bag", GPS_BAG, "--gps-topic", "/imu/data") == (1, (
        f"Error: {GPS_BAG}: topic /imu/data has type sensor_msgs/Imu, expected sensor_msgs/NavSatFix\n"))


def test_convert_mvsec_points_other_event_bags_to_convert_rosbag(here):
    assert run("convert", "mvsec", EVT3_BAG, "-o", "out.h5", "--quiet") == (1, (
        f"Error: {EVT3_BAG}: no topic /davis/left/events; the bag has: /event_camera/events "
        "(event_camera_msgs/EventPacket); this is not an MVSEC bag: convert it with 'evprep convert rosbag'\n"))


def test_ros1_dvs_bag_of_the_mvsec_layout(here):
    from tests.evprep.mvsec_fixtures import make_case, write_case

    case = make_case()
    write_case(here, case)
    code, out = convert("seq_data.bag", "--gps-bag", "seq_gt.bag")
    assert code == 0, out
    assert out.splitlines()[1] == "  events 20,000 over 2.0 s, frames 0, poses 15 (EPSG:32618, 61 m)"
    assert out.splitlines()[3] == "  /davis/left/events (dvs_msgs/EventArray, dvs), sensor 346x260, 60 messages"
    with Recording(here / "out.h5") as rec:
        ev = rec.events_at(0, rec.n_events)
    for name in "xytp":
        assert np.array_equal(getattr(ev, name), getattr(case.events, name)), name


def test_convert_mvsec_points_a_ros2_bag_folder_to_convert_rosbag(here):
    shutil.copytree(LIBCAER_BAG, here / "ros2bag")
    assert run("convert", "mvsec", "ros2bag", "-o", "out.h5", "--quiet") == (1, (
        "Error: ros2bag: is a ROS2 bag folder, not an MVSEC bag: convert it with 'evprep convert rosbag'\n"))
