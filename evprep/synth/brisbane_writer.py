"""Writers of Brisbane-Event-VPR-layout files (specs/formats.md §8), for tests and samples.

* parquet with columns ``t, x, y, p`` (``t`` absolute Unix µs), written row group by row group;
* the ROS bag: ``/dvs/events`` (``dvs_msgs/EventArray``) and ``/dvs/image_raw`` (mono8), built with the
  MVSEC writer's message packers;
* the consumer camera's ``.nmea``: RMC + GGA per fix (plus GSV/VTG/GSA noise), valid checksums, void
  fixes before the first lock.
"""

from __future__ import annotations

import datetime as dt
import functools
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from evprep.events import EventChunk
from evprep.sources.rosmsgs import EVENT_ARRAY, IMAGE, typestore
from evprep.synth.mvsec_writer import image_message, pack_event_array, split_messages


def write_brisbane_parquet(
    path: Path,
    events: EventChunk | Iterable[EventChunk],
    *,
    row_group_size: int = 100_000,
    p_type: str = "uint8",
    columns: Sequence[str] = ("t", "x", "y", "p"),
) -> Path:
    """Events as parquet; ``columns`` lets tests leave one out; ``p_type`` 'bool' or an integer type."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    chunks = [events] if isinstance(events, EventChunk) else events
    types = {"t": pa.int64(), "x": pa.uint16(), "y": pa.uint16(), "p": pa.bool_() if p_type == "bool" else
             pa.from_numpy_dtype(np.dtype(p_type))}
    schema = pa.schema([(c, types[c]) for c in columns])
    with pq.ParquetWriter(path, schema) as writer:
        for chunk in chunks:
            for lo in range(0, len(chunk), row_group_size):
                part = chunk[lo : lo + row_group_size]
                arrays = {"t": part.t, "x": part.x, "y": part.y,
                          "p": part.p.astype(bool) if p_type == "bool" else part.p.astype(p_type)}
                writer.write_table(pa.table({c: arrays[c] for c in columns}, schema=schema))
    return path


def write_brisbane_bag(
    path: Path,
    events: EventChunk | Iterable[EventChunk],
    frames: Iterable[tuple[int, np.ndarray]] = (),
    *,
    message_us: int = 1000,
) -> Path:
    """A ``dvs_vpr_<date>.bag``: EventArray messages on ``/dvs/events`` and mono8 frames on ``/dvs/image_raw``."""
    from rosbags.rosbag1 import Writer

    ts = typestore()
    path.unlink(missing_ok=True)
    chunks = [events] if isinstance(events, EventChunk) else events
    pending = sorted(frames, key=lambda f: f[0])
    with Writer(path) as writer:
        ev_conn = writer.add_connection("/dvs/events", EVENT_ARRAY, typestore=ts)
        img_conn = writer.add_connection("/dvs/image_raw", IMAGE, typestore=ts)
        fi = seq = 0
        for chunk in chunks:
            for msg_events in split_messages(chunk, message_us):
                t_msg = int(msg_events.t[-1])
                while fi < len(pending) and pending[fi][0] <= t_msg:
                    t_f, img = pending[fi]
                    writer.write(img_conn, t_f * 1000, image_message(fi, t_f, img, "dvs"))
                    fi += 1
                writer.write(ev_conn, t_msg * 1000, pack_event_array(seq, t_msg, msg_events, "dvs"))
                seq += 1
        for t_f, img in pending[fi:]:
            writer.write(img_conn, t_f * 1000, image_message(fi, t_f, img, "dvs"))
            fi += 1
    return path


def nmea_sentence(body: str) -> str:
    """``$body*hh`` with the NMEA checksum (XOR of the characters between ``$`` and ``*``)."""
    check = functools.reduce(lambda acc, ch: acc ^ ord(ch), body, 0)
    return f"${body}*{check:02X}"


def _angle(value: float, degree_digits: int) -> tuple[str, bool]:
    a = abs(value)
    deg = int(a)
    minutes = (a - deg) * 60.0
    return f"{deg:0{degree_digits}d}{minutes:08.5f}", value < 0


def _utc(t_us: int) -> dt.datetime:
    return dt.datetime.fromtimestamp(t_us / 1e6, tz=dt.UTC)


def write_nmea(
    path: Path,
    t_us: np.ndarray,
    lat: np.ndarray,
    lon: np.ndarray,
    *,
    alt: float = 25.0,
    void_fixes: int = 3,
    noise_sentences: bool = True,
    gga: bool = True,
    first_fix_us: int | None = None,
) -> Path:
    """RMC (+ GGA) per fix at the given UTC times (10 ms resolution), after ``void_fixes`` seconds without lock.

    ``first_fix_us`` places the void fixes when ``t_us`` is empty (a file that never gets a fix).
    """
    lines: list[str] = []
    t_us = np.asarray(t_us, np.int64)
    first = int(t_us[0]) if len(t_us) else int(first_fix_us or 0)
    for k in range(void_fixes, 0, -1):
        when = _utc(first - k * 1_000_000)
        hms = when.strftime("%H%M%S") + f".{when.microsecond // 10_000:02d}"
        lines.append(nmea_sentence(f"GPRMC,{hms},V,,,,,,,{when.strftime('%d%m%y')},,,N"))
        if gga:
            lines.append(nmea_sentence(f"GPGGA,{hms},,,,,0,00,99.9,,M,,M,,"))
    for t, la, lo in zip(t_us, lat, lon, strict=True):
        when = _utc(int(t))
        hms = when.strftime("%H%M%S") + f".{when.microsecond // 10_000:02d}"
        lat_s, south = _angle(float(la), 2)
        lon_s, west = _angle(float(lo), 3)
        ns, ew = "S" if south else "N", "W" if west else "E"
        lines.append(nmea_sentence(f"GPRMC,{hms},A,{lat_s},{ns},{lon_s},{ew},21.5,87.3,{when.strftime('%d%m%y')},,,A"))
        if gga:
            lines.append(nmea_sentence(f"GPGGA,{hms},{lat_s},{ns},{lon_s},{ew},1,09,0.9,{alt:.1f},M,39.5,M,,"))
        if noise_sentences:
            lines.append(nmea_sentence("GPGSA,A,3,04,05,09,12,,,,,,,,,2.5,1.3,2.1"))
            lines.append(nmea_sentence("GPGSV,2,1,08,01,40,083,46,02,17,308,41,12,07,344,39,14,22,228,45"))
            lines.append(nmea_sentence("GPVTG,87.3,T,,M,21.5,N,39.8,K,A"))
    path.write_text("\r\n".join(lines) + "\r\n", encoding="ascii")
    return path
