"""Brisbane-Event-VPR (Fischer & Milford, RA-L 2020) traverses (specs/formats.md §8).

Events come either from the denoised parquet files (columns ``t, x, y, p``; ``t`` absolute Unix µs),
read one row group batch at a time with pyarrow, or from the original ROS bags (``/dvs/events``,
``dvs_msgs/EventArray``) through the MVSEC bag machinery in :mod:`evprep.sources.rosbag`.

GPS comes from the consumer camera's ``.nmea`` file (RMC and GGA sentences, parsed with pynmea2; GSV,
VTG and GSA carry no position and are ignored). Its times are the camera's, not the event clock: the
dataset's own tools put a fix at ``video_beginning + (t_fix − t_first_sentence)``, ``video_beginning``
being the event-clock time of the first video frame, published per traverse. So the offset added to
the NMEA times is ``video_beginning − t_first_sentence`` for a known traverse, or ``--gps-offset``
seconds given by the user; when neither is known the times are used as they are, with a warning.
"""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evprep.errors import FormatError, Notice, SourceError
from evprep.events import EventChunk, checked_chunk
from evprep.geo import PoseTrack, sort_unique_times, track_from_wgs84
from evprep.sources.base import Frame, SourceBase, sniff_format
from evprep.sources.rosbag import (
    EventArrayStream,
    image_frames,
    open_bag,
)

SENSOR_SIZE = (346, 260)  # DAVIS346 colour
EVENTS_TOPIC = "/dvs/events"
IMAGE_TOPIC = "/dvs/image_raw"
PARQUET_COLUMNS = ("t", "x", "y", "p")

#: Traverse name → (event recording id, ``video_beginning`` in Unix s) as published with
#: Tobias-Fischer/ensemble-event-vpr (the values of formats.md §8; sparse-event-vpr lists other
#: values for some traverses — see docs/sources.md).
TRAVERSES: dict[str, tuple[str, float]] = {
    "sunset1": ("dvs_vpr_2020-04-21-17-03-03", 1587452582.35),
    "sunset2": ("dvs_vpr_2020-04-22-17-24-21", 1587540271.65),
    "daytime": ("dvs_vpr_2020-04-24-15-12-03", 1587705130.80),
    "night": ("dvs_vpr_2020-04-27-18-13-29", 1587975221.10),
    "morning": ("dvs_vpr_2020-04-28-09-14-11", 1588029265.73),
    "sunrise": ("dvs_vpr_2020-04-29-06-20-23", 1588105232.91),
}
IGNORED_SENTENCES = frozenset({"GSV", "VTG", "GSA"})


def sniff_events(path: Path) -> str:
    """'parquet' or 'bag' from the first bytes."""
    return sniff_format(path, ("parquet", "bag"), "a parquet file or a ROS bag", ".parquet or .bag")


def detect_traverse(*paths: Path) -> str | None:
    """The traverse named by a file name: its event recording id or its name (``…-sunset1_concat.nmea``)."""
    for path in paths:
        stem = path.name.lower()
        for name, (rec_id, _) in TRAVERSES.items():
            if rec_id in stem or re.search(rf"(^|[^a-z]){name}([^a-z0-9]|$)", stem):
                return name
    return None


# -- NMEA -----------------------------------------------------------------------------------------------
@dataclass
class NmeaFixes:
    """Valid fixes of one NMEA file on the camera's UTC clock."""

    t_us: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    first_time_us: int  # the first timestamped sentence, with or without a fix
    counts: dict[str, int] = field(default_factory=dict)


def _utc_us(date: dt.date, tod: dt.time) -> int:
    stamp = dt.datetime.combine(date, tod.replace(tzinfo=None), tzinfo=dt.UTC)
    return int(stamp.timestamp()) * 1_000_000 + stamp.microsecond


def read_nmea(path: Path) -> NmeaFixes:
    """Parse RMC/GGA fixes; damaged sentences, sentences without fix and zero fixes are skipped and counted."""
    import pynmea2

    if not path.exists():
        raise SourceError("no such file", path=path)
    counts = {"nmea_bad_checksum": 0, "nmea_unparsable": 0, "nmea_no_fix": 0, "nmea_zero_fix": 0,
              "nmea_sentences_ignored": 0, "nmea_proprietary": 0}
    # (line, date or None, time of day, lat, lon, alt, has_fix); dates come from RMC sentences only.
    records: list[tuple[int, dt.date | None, dt.time, float, float, float, bool]] = []
    with path.open("r", encoding="ascii", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            line = line.strip()
            if not line:
                continue
            if not line.startswith("$"):
                counts["nmea_unparsable"] += 1
                continue
            if _is_proprietary(line):
                counts["nmea_proprietary"] += 1
                continue
            try:
                msg = pynmea2.parse(line)
            except pynmea2.ChecksumError:
                counts["nmea_bad_checksum"] += 1
                continue
            except (pynmea2.ParseError, ValueError, TypeError):
                counts["nmea_unparsable"] += 1
                continue
            kind = getattr(msg, "sentence_type", "")
            if kind not in ("RMC", "GGA"):
                counts["nmea_sentences_ignored"] += 1
                continue
            try:
                tod = msg.timestamp
                if kind == "RMC":
                    date = msg.datestamp
                    has_fix = msg.status == "A"
                    alt = float("nan")
                else:
                    date = None
                    has_fix = int(msg.gps_qual or 0) > 0
                    alt = float(msg.altitude) if msg.altitude is not None else float("nan")
                lat, lon = (float(msg.latitude), float(msg.longitude)) if has_fix else (0.0, 0.0)
            except (ValueError, TypeError, AttributeError):
                counts["nmea_unparsable"] += 1
                continue
            if not isinstance(tod, dt.time):
                counts["nmea_unparsable"] += 1
                continue
            records.append((lineno, date, tod, lat, lon, alt, has_fix))
    has_fix = np.array([r[6] for r in records], bool)
    lat = np.array([r[3] for r in records], np.float64)
    lon = np.array([r[4] for r in records], np.float64)
    alt = np.array([r[5] for r in records], np.float64)
    counts["nmea_no_fix"] += int((~has_fix).sum())
    zero = has_fix & (lat == 0) & (lon == 0)
    counts["nmea_zero_fix"] += int(zero.sum())
    ok = has_fix & ~zero
    if ok.sum() < 2:
        damaged = ", ".join(f"{k.removeprefix('nmea_').replace('_', ' ')} {v}" for k, v in counts.items()
                            if v and k not in ("nmea_sentences_ignored", "nmea_proprietary"))
        raise SourceError(
            f"only {int(ok.sum())} valid RMC/GGA fixes in {len(records)} timestamped sentences"
            + (f" (skipped: {damaged})" if damaged else ""),
            path=path,
        )
    t_all = _sentence_times(records, path)
    return NmeaFixes(t_all[ok], lat[ok], lon[ok], alt[ok], first_time_us=int(t_all[0]), counts=counts)


def _is_proprietary(line: str) -> bool:
    """A vendor sentence: ``$P…`` (NMEA 0183's proprietary prefix) or an address that is not a 2-letter
    talker + 3-letter type, such as a dashcam's ``$GSENSORD,x,y,z`` accelerometer line."""
    address = line[1:].split(",", 1)[0]
    return address.startswith("P") or len(address) != 5 or not address.isalpha()


def _sentence_times(records: list[tuple[int, dt.date | None, dt.time, float, float, float, bool]],
                    path: Path) -> np.ndarray:
    """UTC µs of each sentence; GGA sentences (time of day only) take the date of the nearest RMC before
    them (after them at the start of the file), corrected across midnight."""
    ref = next((i for i, r in enumerate(records) if r[1] is not None), None)
    if ref is None:
        raise SourceError("no RMC sentence with a date: the fixes cannot be placed in time", path=path)
    t_all = np.empty(len(records), np.int64)
    cur_date, cur_tod = records[ref][1], records[ref][2]
    for i, (_line, date, tod, *_rest) in enumerate(records):
        if date is not None:
            cur_date, cur_tod = date, tod
            t_all[i] = _utc_us(date, tod)
            continue
        t = _utc_us(cur_date, tod)  # type: ignore[arg-type]
        delta = t - _utc_us(cur_date, cur_tod)  # type: ignore[arg-type]
        if delta < -43_200_000_000:
            t += 86_400_000_000
        elif delta > 43_200_000_000:
            t -= 86_400_000_000
        t_all[i] = t
    return t_all


# -- the source -----------------------------------------------------------------------------------------
class BrisbaneSource(SourceBase):
    """One Brisbane-Event-VPR traverse: events (parquet or bag) + the camera's NMEA file."""

    name = "brisbane"
    sensor_size = SENSOR_SIZE

    def __init__(
        self,
        events_path: Path,
        nmea_path: Path,
        *,
        gps_offset_s: float | None = None,
        traverse: str | None = None,
        events_topic: str = EVENTS_TOPIC,
        image_topic: str = IMAGE_TOPIC,
    ) -> None:
        self.events_path = Path(events_path)
        self.nmea_path = Path(nmea_path)
        if traverse is not None and traverse not in TRAVERSES:
            raise SourceError(f"unknown traverse {traverse!r}; known: {', '.join(TRAVERSES)}")
        self.kind = sniff_events(self.events_path)
        if not self.nmea_path.exists():
            raise SourceError("no such file", path=self.nmea_path)
        self.traverse = traverse or detect_traverse(self.events_path, self.nmea_path)
        self.gps_offset_s = gps_offset_s
        self.events_topic = events_topic
        self.image_topic = image_topic
        self.warnings: list[Notice] = []
        self._counts: dict[str, int] = {}
        self._offset_us = 0
        self._offset_reason = ""
        self._bag: Any = None
        self._stream: EventArrayStream | None = None
        self._parquet: Any = None
        if self.kind == "bag":
            self._bag = open_bag(self.events_path)
            try:
                self._stream = EventArrayStream(self.events_path, self._bag, events_topic, SENSOR_SIZE)
            except Exception:
                self._bag.close()
                raise
        else:
            self._parquet = _open_parquet(self.events_path)

    # -- events -------------------------------------------------------------------------------------
    def events(self, chunk: int = 1_000_000) -> Iterator[EventChunk]:
        if self._stream is not None:
            return self._stream.chunks(chunk)
        return self._parquet_chunks(chunk)

    def _parquet_chunks(self, chunk: int) -> Iterator[EventChunk]:
        nulls = 0
        checks: dict[str, int] = {"events_out_of_bounds": 0}
        for batch in self._parquet.iter_batches(batch_size=chunk, columns=list(PARQUET_COLUMNS)):
            cols = [batch.column(i) for i in range(4)]
            if any(c.null_count for c in cols):
                import pyarrow.compute as pc

                keep = pc.and_(pc.and_(pc.is_valid(cols[0]), pc.is_valid(cols[1])),
                               pc.and_(pc.is_valid(cols[2]), pc.is_valid(cols[3])))
                before = len(batch)
                batch = batch.filter(keep)
                nulls += before - len(batch)
                cols = [batch.column(i) for i in range(4)]
            t, x, y, p = (c.to_numpy(zero_copy_only=False) for c in cols)
            yield checked_chunk(x, y, t, p, SENSOR_SIZE, checks)
        self._counts["events_null"] = nulls
        self._counts.update(checks)

    def event_time_range(self) -> tuple[int, int]:
        """First and last event time (µs), from parquet statistics or the bag's index, without a decode."""
        if self._stream is not None:
            span = self._stream.record_time_range()  # the event topic's record times, from the bag index
            if span is not None:
                return span
            return int(self._bag.start_time) // 1000, int(self._bag.end_time) // 1000
        return _parquet_t_range(self._parquet, self.events_path)

    # -- poses --------------------------------------------------------------------------------------
    def _resolve_offset(self, fixes: NmeaFixes) -> None:
        if self.gps_offset_s is not None:
            self._offset_us = int(round(self.gps_offset_s * 1e6))
            self._offset_reason = "--gps-offset"
        elif self.traverse is not None:
            video_beginning = TRAVERSES[self.traverse][1]
            self._offset_us = int(round(video_beginning * 1e6)) - fixes.first_time_us
            self._offset_reason = f"published video_beginning of {self.traverse} ({video_beginning:.2f} s)"
        else:
            self._offset_us = 0
            self._offset_reason = "none known"
            self.warnings.append(Notice(
                "no published GPS offset for this traverse (not recognised from the file names): the NMEA "
                "times are used as they are", fix="gps_offset_or_traverse"))

    def poses(self) -> PoseTrack:
        fixes = read_nmea(self.nmea_path)
        self._counts.update(fixes.counts)
        self._resolve_offset(fixes)
        t = fixes.t_us + self._offset_us
        ev0, ev1 = self.event_time_range()
        if t[-1] < ev0 or t[0] > ev1:
            raise SourceError(
                f"the GPS fixes shifted by {self._offset_us / 1e6:+.2f} s ({self._offset_reason}) span "
                f"{t[0] / 1e6:.2f}–{t[-1] / 1e6:.2f} s and do not overlap the events "
                f"({ev0 / 1e6:.2f}–{ev1 / 1e6:.2f} s)",
                path=self.nmea_path, fix="gps_offset",
            )
        track, dup = sort_unique_times(track_from_wgs84(t, fixes.lat, fixes.lon, fixes.alt))
        # RMC and GGA report the same fix: the second of each pair is a repeat, not damage.
        self._counts["nmea_repeated_fixes"] = dup
        return track

    # -- frames -------------------------------------------------------------------------------------
    def frames(self) -> Iterator[Frame]:
        """APS frames of the bag's ``/dvs/image_raw`` (parquet files carry none)."""
        if self._bag is None:
            return
        yield from image_frames(self._bag, self.events_path, self.image_topic, SENSOR_SIZE, self._counts)

    # -- provenance ---------------------------------------------------------------------------------
    def counts(self) -> dict[str, int]:
        out = dict(self._counts)
        if self._stream is not None:
            out.update(self._stream.counts())
        return out

    def describe(self) -> dict[str, Any]:
        info: dict[str, Any] = {
            "format": f"brisbane-{self.kind}",
            "events": self.events_path.name,
            "nmea": self.nmea_path.name,
            "traverse": self.traverse,
            "gps_offset_us": self._offset_us,
            "gps_offset_source": self._offset_reason,
        }
        if self._stream is not None:
            info.update(events_topic=self.events_topic, image_topic=self.image_topic,
                        event_messages=self._stream.messages)
        return info

    def close(self) -> None:
        if self._bag is not None:
            self._bag.close()


def _open_parquet(path: Path) -> Any:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as err:
        raise FormatError(f"not a readable parquet file ({err})", path=path) from err
    names = pf.schema_arrow.names
    missing = [c for c in PARQUET_COLUMNS if c not in names]
    if missing:
        raise FormatError(
            f"missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)}; expected t, x, y, p "
            f"(found {', '.join(names) or 'no columns'})",
            path=path,
        )
    for name in PARQUET_COLUMNS:
        typ = pf.schema_arrow.field(name).type
        if not (pa.types.is_integer(typ) or pa.types.is_floating(typ) or pa.types.is_boolean(typ)):
            raise FormatError(f"column {name} has type {typ}, expected numbers", path=path)
    if pf.metadata.num_rows == 0:
        raise SourceError("the parquet file has no events", path=path)
    return pf


def _parquet_t_range(pf: Any, path: Path) -> tuple[int, int]:
    t_index = pf.schema_arrow.names.index("t")
    lo, hi = None, None
    for g in range(pf.metadata.num_row_groups):
        stats = pf.metadata.row_group(g).column(t_index).statistics
        if stats is None or not stats.has_min_max:
            lo = hi = None
            break
        lo = stats.min if lo is None else min(lo, stats.min)
        hi = stats.max if hi is None else max(hi, stats.max)
    if lo is None or hi is None:  # no statistics: the first and last row groups bound a sorted file
        first = pf.read_row_group(0, columns=["t"]).column(0).to_numpy()
        last = pf.read_row_group(pf.metadata.num_row_groups - 1, columns=["t"]).column(0).to_numpy()
        lo, hi = first.min(), last.max()
    return int(lo), int(hi)
