"""Writer of DDD17/DDD20-layout recordings (specs/formats.md §2.2–2.8), for tests, samples and benchmarks.

Faithful to the recorder: every channel group exists from the start with ``data`` + ``timestamp``,
chunks of 128 rows, no compression; datasets start at 2048 rows and grow by 2048; rows are written
only in complete blocks of 128, so the last < 128 rows of each channel are lost and the tail is zero
(timestamp 0, empty vlen rows). ``dvs/data`` rows are ``[ASCII host µs, 28-byte libcaer header, body]``.

:func:`write_ddd17` turns events and frames on a "true" host clock into device-clock packets through
one or more device-clock epochs (a TIMESTAMP_RESET starts a new one) and returns what was actually
stored, so tests can compare a conversion with exactly the data that survived the block rule.
"""

from __future__ import annotations

import itertools
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from evprep.events import EventChunk
from evprep.sources.ddd17 import (
    FRAME,
    FRAME_HEADER_BYTES,
    IMU6,
    POLARITY,
    SENSOR_SIZE,
    SPECIAL,
    SPECIAL_TIMESTAMP_RESET,
    SPECIAL_TIMESTAMP_WRAP,
    TS_OVERFLOW_SHIFT,
)

BLOCK_ROWS = 128
SIZE_INC = 2048
TS_MASK = (1 << TS_OVERFLOW_SHIFT) - 1

#: The recorder's vehicle channels (OpenXC names); all are created, a few are filled.
VEHICLE_CHANNELS = (
    "accelerator_pedal_position", "brake_pedal_status", "engine_speed", "fine_odometer_since_restart",
    "fuel_consumed_since_restart", "fuel_level", "headlamp_status", "high_beam_status", "ignition_status",
    "lateral_acceleration", "latitude", "longitude", "longitudinal_acceleration", "odometer",
    "parking_brake_status", "steering_wheel_angle", "torque_at_transmission", "transmission_gear_position",
    "gear_lever_position", "vehicle_speed", "windshield_wiper_status",
)


def packet_header(etype: int, size: int, overflow: int, capacity: int, number: int, valid: int,
                  source: int = 1, ts_offset: int = 4) -> bytes:
    return struct.pack("<hhiiiiii", etype, source, size, ts_offset, overflow, capacity, number, valid)


def polarity_packet(x: np.ndarray, y: np.ndarray, p: np.ndarray, t_device: np.ndarray, *,
                    valid: np.ndarray | None = None, capacity: int | None = None) -> tuple[bytes, bytes]:
    """(header, body) of a polarity packet; every event must share one overflow period."""
    t_device = np.asarray(t_device, np.int64)
    overflow = int(t_device[0]) >> TS_OVERFLOW_SHIFT
    if int(t_device[-1]) >> TS_OVERFLOW_SHIFT != overflow:
        raise ValueError("a packet cannot span a timestamp overflow")
    n = len(t_device)
    cap = n if capacity is None else capacity
    mark = np.ones(n, np.uint32) if valid is None else np.asarray(valid, np.uint32)
    words = np.zeros((cap, 2), "<u4")
    words[:n, 0] = ((np.asarray(x, np.uint32) << 17) | (np.asarray(y, np.uint32) << 2)
                    | (np.asarray(p, np.uint32) << 1) | mark)
    words[:n, 1] = (t_device & TS_MASK).astype(np.uint32)
    n_valid = int(mark.sum())
    return packet_header(POLARITY, 8, overflow, cap, n, n_valid), words.tobytes()


def special_packet(kinds: Sequence[int], t_device: Sequence[int]) -> tuple[bytes, bytes]:
    overflow = int(t_device[0]) >> TS_OVERFLOW_SHIFT
    words = np.zeros((len(kinds), 2), "<u4")
    words[:, 0] = (np.asarray(kinds, np.uint32) << 1) | 1
    words[:, 1] = (np.asarray(t_device, np.int64) & TS_MASK).astype(np.uint32)
    return packet_header(SPECIAL, 8, overflow, len(kinds), len(kinds), len(kinds)), words.tobytes()


def frame_packet(image: np.ndarray, t_start_exposure: int, t_end_exposure: int, *,
                 readout_us: int = 200) -> tuple[bytes, bytes]:
    """A grey APS frame: pixels normalised to 16 bit as libcaer does (the 8-bit image in the high byte)."""
    height, width = image.shape
    overflow = int(t_end_exposure) >> TS_OVERFLOW_SHIFT  # the reader rebuilds the exposure from this period
    times = [t_start_exposure - readout_us, t_end_exposure + readout_us, t_start_exposure, t_end_exposure]
    sof, eof, soe, eoe = (int(t) & TS_MASK for t in times)
    head = struct.pack("<Iiiiiiiii", 1 | (1 << 1), sof, eof, soe, eoe, width, height, 0, 0)
    pixels = (np.asarray(image, np.uint16) << 8).astype("<u2").tobytes()
    size = FRAME_HEADER_BYTES + len(pixels)
    return packet_header(FRAME, size, overflow, 1, 1, 1), head + pixels


def imu6_packet(t_device: Sequence[int], rng: np.random.Generator) -> tuple[bytes, bytes]:
    overflow = int(t_device[0]) >> TS_OVERFLOW_SHIFT
    rec = np.dtype([("info", "<u4"), ("ts", "<u4"), ("values", "<f4", 7)])
    body = np.zeros(len(t_device), rec)
    body["info"] = 1
    body["ts"] = (np.asarray(t_device, np.int64) & TS_MASK).astype(np.uint32)
    body["values"] = rng.normal(0, 0.1, (len(t_device), 7))
    return packet_header(IMU6, 36, overflow, len(t_device), len(t_device), len(t_device)), body.tobytes()


class DddFileWriter:
    """Creates the recorder's groups and appends rows the way it does (128-row blocks, 2048-row growth)."""

    def __init__(self, path: Path, channels: Sequence[str] = VEHICLE_CHANNELS) -> None:
        self.path = Path(path)
        self._h5 = h5py.File(self.path, "w")
        vlen = h5py.vlen_dtype(np.uint8)
        self._pending: dict[str, list[tuple[int, object]]] = {}
        self.rows_written: dict[str, int] = {}
        self._create("dvs", vlen, 3)
        for name in channels:
            self._create(name, np.float64, 2)

    def _create(self, name: str, dtype: object, width: int) -> None:
        grp = self._h5.create_group(name)
        grp.create_dataset("data", shape=(SIZE_INC, width), maxshape=(None, width), chunks=(BLOCK_ROWS, width),
                           dtype=dtype)
        grp.create_dataset("timestamp", shape=(SIZE_INC,), maxshape=(None,), chunks=(BLOCK_ROWS,), dtype=np.int64)
        self._pending[name] = []
        self.rows_written[name] = 0

    def add_row(self, host_us: int, row0: bytes, header: bytes, body: bytes) -> None:
        """One dvs/data row (raw bytes, so tests can write damaged rows)."""
        row = np.empty(3, dtype=object)
        row[0], row[1], row[2] = (np.frombuffer(b, np.uint8) for b in (row0, header, body))
        self._append("dvs", host_us, row)

    def add_packet(self, host_us: int, packet: tuple[bytes, bytes]) -> None:
        self.add_row(host_us, str(int(host_us)).encode(), *packet)

    def add_value(self, channel: str, host_us: int, value: float) -> None:
        self._append(channel, host_us, np.array([float(host_us), float(value)]))

    def _append(self, name: str, host_us: int, row: object) -> None:
        pending = self._pending[name]
        pending.append((int(host_us), row))
        if len(pending) == BLOCK_ROWS:
            self._flush(name)

    def _flush(self, name: str) -> None:
        pending = self._pending[name]
        grp = self._h5[name]
        lo = self.rows_written[name]
        hi = lo + len(pending)
        size = grp["timestamp"].shape[0]
        if hi >= size:  # the recorder grows before a block would fill the dataset: the last row stays zero
            grp["data"].resize(size + SIZE_INC, axis=0)
            grp["timestamp"].resize((size + SIZE_INC,))
        if name == "dvs":
            block = np.empty((len(pending), 3), dtype=object)
            for i, (_t, row) in enumerate(pending):
                block[i] = row
        else:
            block = np.stack([row for _t, row in pending])  # type: ignore[misc]
        grp["data"][lo:hi] = block
        grp["timestamp"][lo:hi] = np.array([t for t, _row in pending], np.int64)
        self.rows_written[name] = hi
        pending.clear()

    def close(self) -> None:
        """Close; rows of an incomplete last block are lost, as in the real recorder."""
        for pending in self._pending.values():
            pending.clear()
        self._h5.close()

    def __enter__(self) -> DddFileWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Epoch:
    """A device-clock epoch: from ``host_start`` on, device time = host time − ``host_start`` + ``device_start``."""

    host_start: int
    device_start: int

    @property
    def offset(self) -> int:
        return self.host_start - self.device_start


@dataclass
class DddWritten:
    """What a :func:`write_ddd17` call stored (after the block rule dropped the tail)."""

    path: Path
    events: EventChunk  # on the true host clock
    frames: list[tuple[int, np.ndarray]]  # exposure midpoint (host clock), image
    gps_t: np.ndarray
    gps_lat: np.ndarray
    gps_lon: np.ndarray
    packets: int
    epochs: list[Epoch] = field(default_factory=list)


def _packets(events: EventChunk, starts: np.ndarray, offsets: np.ndarray, packet_us: int,
             max_packet_events: int) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """Each event's epoch and device time, and the packets' event ranges: a packet ends at a new epoch, a new
    overflow period, a new packet interval, or when it is full."""
    epoch_of = np.searchsorted(starts, events.t, side="right") - 1
    if (epoch_of < 0).any():
        raise ValueError("an event is before the first epoch")
    device = events.t - offsets[epoch_of]
    key = (epoch_of.astype(np.int64) << 40) | ((device >> TS_OVERFLOW_SHIFT) << 32) | (device // packet_us)
    cuts = np.flatnonzero(np.diff(key)) + 1
    bounds = [0]
    for stop in [*cuts.tolist(), len(events)]:
        while stop - bounds[-1] > max_packet_events:
            bounds.append(bounds[-1] + max_packet_events)
        bounds.append(stop)
    return epoch_of, device, list(itertools.pairwise(bounds))


def _write_values(writer: DddFileWriter, events: EventChunk, gps_t: np.ndarray, gps_lat: np.ndarray,
                  gps_lon: np.ndarray, gps_zero_fixes: int) -> None:
    """GPS (latitude and longitude are separate messages a few ms apart; zeros before the first fix), then
    vehicle speed and steering angle every 100 ms."""
    zero_t = [int(gps_t[0]) - 1_000_000 * (gps_zero_fixes - i) for i in range(gps_zero_fixes)]
    for t in zero_t:
        writer.add_value("latitude", t, 0.0)
        writer.add_value("longitude", t + 3000, 0.0)
    for t, la, lo_ in zip(gps_t, gps_lat, gps_lon, strict=True):
        writer.add_value("latitude", int(t), float(la))
        writer.add_value("longitude", int(t) + 3000, float(lo_))
    speed_t = np.arange(int(events.t[0]), int(events.t[-1]), 100_000)
    for t in speed_t:
        writer.add_value("vehicle_speed", int(t), 50.0 + 5 * np.sin(t / 1e6))
        writer.add_value("steering_wheel_angle", int(t) + 7000, 3.0 * np.cos(t / 3e6))


def _write_packets(writer: DddFileWriter, events: EventChunk, epochs: list[Epoch], epoch_of: np.ndarray,
                   device: np.ndarray, packets: list[tuple[int, int]], delays: np.ndarray,
                   frames: list[tuple[int, np.ndarray]], *, exposure_us: int, imu_every: int, capacity_slack: int,
                   rng: np.random.Generator) -> list[tuple[str, object]]:
    """The dvs rows in host-time order: polarity packets, frames, timestamp resets and wraps, IMU; returns
    each row's kind and payload (event range, frame) so the caller knows what a file holds."""
    starts = np.array([e.host_start for e in epochs], np.int64)
    offsets = np.array([e.offset for e in epochs], np.int64)
    fi = 0
    row_kinds: list[tuple[str, object]] = []

    def put(host: int, packet: tuple[bytes, bytes], kind: str, payload: object) -> None:
        writer.add_packet(host, packet)
        row_kinds.append((kind, payload))

    def frames_until(host: int) -> None:
        """Frame packets of the frames whose exposure ended by ``host``, in their epoch's device time."""
        nonlocal fi
        while fi < len(frames) and frames[fi][0] + exposure_us // 2 <= host:
            t_mid, img = frames[fi]
            fe = int(np.searchsorted(starts, t_mid, side="right")) - 1
            d_mid = t_mid - int(offsets[max(fe, 0)])
            pkt = frame_packet(img, d_mid - exposure_us // 2, d_mid + exposure_us // 2)
            put(t_mid + exposure_us // 2 + 1000, pkt, "frame", (t_mid, img))
            fi += 1

    last_epoch, last_overflow = 0, int(device[0]) >> TS_OVERFLOW_SHIFT
    for k, (lo, hi) in enumerate(packets):
        e = int(epoch_of[lo])
        d = device[lo:hi]
        host_last = int(events.t[hi - 1])
        if e != last_epoch:  # the old epoch's frames go before the reset, the new epoch's after it
            frames_until(epochs[e].host_start - 1)
            put(epochs[e].host_start, special_packet([SPECIAL_TIMESTAMP_RESET], [0]), "special", None)
            last_epoch, last_overflow = e, int(d[0]) >> TS_OVERFLOW_SHIFT
        frames_until(host_last)
        overflow = int(d[0]) >> TS_OVERFLOW_SHIFT
        if overflow != last_overflow:
            put(host_last, special_packet([SPECIAL_TIMESTAMP_WRAP], [overflow << TS_OVERFLOW_SHIFT]),
                "special", None)
            last_overflow = overflow
        cap = None if not capacity_slack else hi - lo + capacity_slack
        pkt = polarity_packet(events.x[lo:hi], events.y[lo:hi], events.p[lo:hi], d, capacity=cap)
        put(host_last + int(delays[k]), pkt, "polarity", (lo, hi))
        if imu_every and k % imu_every == imu_every - 1:
            put(host_last + 500, imu6_packet([int(d[-1]) - 500, int(d[-1])], rng), "imu", None)
    frames_until(int(frames[-1][0]) + exposure_us if frames else 0)
    return row_kinds


def write_ddd17(
    path: Path,
    events: EventChunk,
    *,
    gps_t: np.ndarray,
    gps_lat: np.ndarray,
    gps_lon: np.ndarray,
    frames: Sequence[tuple[int, np.ndarray]] = (),
    epochs: Sequence[Epoch] | None = None,
    packet_us: int = 10_000,
    max_packet_events: int = 8192,
    host_delay_us: np.ndarray | None = None,
    imu_every: int = 4,
    gps_zero_fixes: int = 3,
    exposure_us: int = 4000,
    capacity_slack: int = 0,
    seed: int = 0,
) -> DddWritten:
    """A DDD17-layout recording of ``events`` (true host clock, time-ordered) with GPS and frames.

    Each packet holds the events of ``packet_us`` (at most ``max_packet_events``) inside one epoch and
    one overflow period; its host stamp is its last event on the host clock plus ``host_delay_us[k]``
    (USB latency; default 0; give at least one value per packet). Default epochs: one, starting 3 s
    before the first event with the device clock 4 s before its 2^31 µs wrap, so every default file
    exercises the overflow counter about a second into the drive.
    """
    rng = np.random.default_rng(seed)
    if epochs is None:
        t_first = int(events.t[0])
        epochs = [Epoch(t_first - 3_000_000, (1 << TS_OVERFLOW_SHIFT) - 4_000_000)]
    epochs = sorted(epochs, key=lambda e: e.host_start)
    starts = np.array([e.host_start for e in epochs], np.int64)
    offsets = np.array([e.offset for e in epochs], np.int64)
    epoch_of, device, packets = _packets(events, starts, offsets, packet_us, max_packet_events)
    delays = np.zeros(len(packets), np.int64) if host_delay_us is None else np.asarray(host_delay_us, np.int64)
    if len(delays) < len(packets):
        raise ValueError(f"host_delay_us has {len(delays)} values for {len(packets)} packets")

    with DddFileWriter(path) as writer:
        row_kinds = _write_packets(writer, events, epochs, epoch_of, device, packets, delays,
                                   sorted(frames, key=lambda f: f[0]), exposure_us=exposure_us, imu_every=imu_every,
                                   capacity_slack=capacity_slack, rng=rng)
        gps_t = np.asarray(gps_t, np.int64)
        _write_values(writer, events, gps_t, gps_lat, gps_lon, gps_zero_fixes)
        n_dvs = writer.rows_written["dvs"]
        n_lat, n_lon = writer.rows_written["latitude"], writer.rows_written["longitude"]

    kept = row_kinds[:n_dvs]
    ranges = [payload for kind, payload in kept if kind == "polarity"]
    idx = np.concatenate([np.arange(lo, hi) for lo, hi in ranges]) if ranges else np.empty(0, np.int64)  # type: ignore[misc]
    stored = events[idx]
    stored_frames = [payload for kind, payload in kept if kind == "frame"]
    n_pairs = min(n_lat, n_lon) - gps_zero_fixes
    n_pairs = max(n_pairs, 0)
    return DddWritten(
        path=Path(path), events=stored, frames=stored_frames,  # type: ignore[arg-type]
        gps_t=gps_t[:n_pairs], gps_lat=np.asarray(gps_lat)[:n_pairs], gps_lon=np.asarray(gps_lon)[:n_pairs],
        packets=n_dvs, epochs=list(epochs),
    )


__all__ = [
    "SENSOR_SIZE",
    "VEHICLE_CHANNELS",
    "DddFileWriter",
    "DddWritten",
    "Epoch",
    "frame_packet",
    "imu6_packet",
    "packet_header",
    "polarity_packet",
    "special_packet",
    "write_ddd17",
]
