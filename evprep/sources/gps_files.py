"""GPS logs from anywhere: NMEA, GPX, ROS1 bags with ``sensor_msgs/NavSatFix``, and CSV.

:func:`read_gps_file` recognises the kind from the bytes and returns the fixes as a UTM
:class:`~evprep.geo.PoseTrack` on the GPS's own clock; :func:`align_gps` puts them on the events' clock
and :func:`aligned_gps_track` does both (the entry point of ``--gps`` and ``--gps-bag``).

* **NMEA** — the Brisbane reader (:func:`evprep.sources.brisbane.read_nmea`: RMC/GGA from any talker,
  ``$GP``/``$GN``/…; proprietary and vendor lines counted and skipped);
* **GPX** — gpxpy; track points, else route points, else waypoints; points without ``<time>`` are skipped
  and counted, a file with none is refused;
* **NavSatFix bag** — ROS1 ``.bag`` or a ROS2 bag folder (sqlite3 or mcap, rosbags): every topic of type
  ``sensor_msgs/NavSatFix`` (``--gps-topic`` picks one when there are several), through the MVSEC reader's
  NavSatFix code;
* **CSV** — a header naming a time column (``time``/``timestamp``/``utc``: ISO 8601 or Unix seconds;
  ``timestamp_us``/``time_us``/``t_us``: µs; ``timestamp_ns``: ns), ``lat``/``latitude`` and
  ``lon``/``lng``/``longitude``, optionally ``alt``/``altitude``/``ele``/``elevation``.

Time alignment (:func:`align_gps`): GPS times are absolute UTC for NMEA, GPX and bags, and for CSV times
after 2001-09-09 (10⁹ s); event times are absolute when the camera file carries them (AEDAT4) or when
the user shifted them. Both absolute: used as they are. Otherwise the user must give ``--gps-offset``
(seconds added to the GPS times): evprep never guesses a clock offset.
"""

from __future__ import annotations

import csv
import datetime as dt
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from evprep.errors import FormatError, SourceError
from evprep.geo import PoseTrack, sort_unique_times, track_from_wgs84

GPS_KINDS = ("nmea", "gpx", "bag", "bag2", "csv")
ABSOLUTE_AFTER_US = 1_000_000_000 * 1_000_000  # 2001-09-09: earlier numeric CSV times count as relative
CSV_TIME_COLUMNS = {
    "time": 1.0, "timestamp": 1.0, "utc": 1.0, "t": 1.0, "time_s": 1.0, "timestamp_s": 1.0,
    "timestamp_us": 1e-6, "time_us": 1e-6, "t_us": 1e-6, "timestamp_ns": 1e-9, "time_ns": 1e-9,
}
CSV_LAT = ("lat", "latitude")
CSV_LON = ("lon", "lng", "long", "longitude")
CSV_ALT = ("alt", "altitude", "ele", "elevation")


@dataclass(frozen=True)
class GpsFile:
    """Fixes of one GPS file on its own clock."""

    path: Path
    kind: str
    track: PoseTrack
    absolute: bool
    counts: dict[str, int] = field(default_factory=dict)
    topic: str | None = None


@dataclass(frozen=True)
class AlignedGps:
    track: PoseTrack
    offset_us: int
    reason: str


def detect_gps_kind(path: Path) -> str:
    """'nmea', 'gpx', 'bag' or 'csv' from the first bytes; a clear error for anything else."""
    if not path.exists():
        raise SourceError("no such file", path=path)
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return "bag2"
        raise SourceError("is a folder without metadata.yaml, expected a GPS file (NMEA, GPX, NavSatFix bag or "
                          "CSV) or a ROS2 bag folder", path=path)
    with path.open("rb") as fh:
        head = fh.read(4096)
    if head.startswith(b"#ROSBAG"):
        return "bag"
    if head.startswith((b"SQLite format 3\0", b"\x89MCAP")):
        return "bag2"  # a ROS2 storage file (.db3, .mcap) given without its folder
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if text.startswith(b"<") and b"<gpx" in head:
        return "gpx"
    if text.startswith((b"$", b"!")):
        return "nmea"
    if text and b"," in text.split(b"\n", 1)[0] and not any(ch < 9 for ch in text[:512]):
        return "csv"
    raise FormatError(
        f"not a GPS file (starts with {head[:12]!r}); expected NMEA ('$GPRMC…' sentences), GPX ('<gpx>'), a ROS1 "
        "bag with sensor_msgs/NavSatFix, or CSV with time,lat,lon columns",
        path=path,
    )


def read_gps_file(path: Path, *, topic: str | None = None) -> GpsFile:
    """The fixes of a GPS file of any supported kind (detected from its bytes)."""
    path = Path(path)
    kind = detect_gps_kind(path)
    if topic is not None and kind not in ("bag", "bag2"):
        raise SourceError(f"a GPS topic was given, but this is a {kind.upper()} file", path=path,
                          fix="gps_topic_bags_only")
    if kind == "nmea":
        return _read_nmea(path)
    if kind == "gpx":
        return _read_gpx(path)
    if kind in ("bag", "bag2"):
        return _read_navsatfix_bag(path, topic)
    return _read_csv(path)


def _read_nmea(path: Path) -> GpsFile:
    from evprep.sources.brisbane import read_nmea

    fixes = read_nmea(path)
    track, repeated = sort_unique_times(track_from_wgs84(fixes.t_us, fixes.lat, fixes.lon, fixes.alt))
    # RMC and GGA report the same fix: the second of each pair is a repeat, not damage.
    counts = {**fixes.counts, "nmea_repeated_fixes": repeated}
    return GpsFile(path, "nmea", track, True, counts)


def _read_gpx(path: Path) -> GpsFile:
    import gpxpy
    import gpxpy.gpx

    try:
        with path.open(encoding="utf-8", errors="replace") as fh:
            gpx = gpxpy.parse(fh)
    except (gpxpy.gpx.GPXException, ValueError) as err:
        raise FormatError(f"not a readable GPX file ({err})", path=path) from err
    points = [p for trk in gpx.tracks for seg in trk.segments for p in seg.points]
    where = "track points"
    if not points:
        points, where = [p for rte in gpx.routes for p in rte.points], "route points"
    if not points:
        points, where = list(gpx.waypoints), "waypoints"
    if not points:
        raise SourceError("the GPX file has no track points, route points or waypoints", path=path)
    timed = [p for p in points if p.time is not None]
    if not timed:
        raise SourceError(f"the GPX file has no timestamps: none of its {len(points)} {where} has a <time>; "
                          "positions cannot be placed on the events' clock", path=path)
    t = np.array([_utc_us(p.time) for p in timed], np.int64)  # type: ignore[arg-type]
    lat = np.array([p.latitude for p in timed], float)
    lon = np.array([p.longitude for p in timed], float)
    alt = np.array([np.nan if p.elevation is None else p.elevation for p in timed], float)
    track, dup = sort_unique_times(track_from_wgs84(t, lat, lon, alt))
    counts = {"gpx_points_without_time": len(points) - len(timed), "gpx_points_duplicate_time": dup}
    return GpsFile(path, "gpx", _at_least_two(track, path), True, counts)


def _utc_us(stamp: dt.datetime) -> int:
    if stamp.tzinfo is None:  # GPX times are UTC by the schema; a naive time means UTC
        stamp = stamp.replace(tzinfo=dt.UTC)
    return int(stamp.timestamp()) * 1_000_000 + stamp.microsecond


def _read_navsatfix_bag(path: Path, topic: str | None) -> GpsFile:
    from evprep.sources.eventbag import bag_read_errors, open_any_bag
    from evprep.sources.rosbag import available_topics, navsatfix_track
    from evprep.sources.rosmsgs import NAVSATFIX, ros1_name

    reader, ros2 = open_any_bag(path)
    try:
        topics = sorted({c.topic for c in reader.connections if c.msgtype == NAVSATFIX})
        if topic is None:
            if not topics:
                raise SourceError(f"no {ros1_name(NAVSATFIX)} topic; the bag has: {available_topics(reader)}",
                                  path=path)
            if len(topics) > 1:
                raise SourceError(f"several {ros1_name(NAVSATFIX)} topics ({', '.join(topics)})", path=path,
                                  fix="choose_topic", fix_args={"option": "gps"})
            topic = topics[0]
        elif topic not in topics:
            raise SourceError(f"no {ros1_name(NAVSATFIX)} topic {topic}; the bag has: {available_topics(reader)}",
                              path=path)
        conns = [c for c in reader.connections if c.topic == topic]
        counts: dict[str, int] = {}
        with bag_read_errors(path):
            track = navsatfix_track(reader, conns, path, topic, counts, ros2=ros2)
    finally:
        reader.close()
    return GpsFile(path, "bag2" if ros2 else "bag", track, True, counts, topic=topic)


def _read_csv(path: Path) -> GpsFile:
    with path.open(newline="", encoding="utf-8", errors="replace") as fh:
        rows = csv.reader(fh)
        header = [h.strip().lower() for h in next(rows, [])]
        t_col = next((c for c in header if c in CSV_TIME_COLUMNS), None)
        lat_col = next((c for c in header if c in CSV_LAT), None)
        lon_col = next((c for c in header if c in CSV_LON), None)
        if t_col is None or lat_col is None or lon_col is None:
            raise FormatError(f"GPS CSV header is {','.join(header) or 'empty'}; expected a time column (time, "
                              "timestamp, timestamp_us, …), lat or latitude, lon or longitude", path=path)
        alt_col = next((c for c in header if c in CSV_ALT), None)
        idx = [header.index(c) for c in (t_col, lat_col, lon_col)]
        alt_idx = header.index(alt_col) if alt_col else None
        scale = CSV_TIME_COLUMNS[t_col]
        t, lat, lon, alt = [], [], [], []
        iso = False
        for lineno, row in enumerate(rows, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            try:
                stamp, is_iso = _csv_time_us(row[idx[0]].strip(), scale)
                t.append(stamp)
                iso |= is_iso
                lat.append(float(row[idx[1]]))
                lon.append(float(row[idx[2]]))
                alt.append(float(row[alt_idx]) if alt_idx is not None and row[alt_idx].strip() else np.nan)
            except (ValueError, IndexError) as err:
                raise FormatError(f"line {lineno}: expected {t_col}, {lat_col}, {lon_col} as a time and two "
                                  f"numbers, got {','.join(row)!r}", path=path) from err
    if len(t) < 2:
        raise SourceError(f"only {len(t)} GPS rows; at least two are needed", path=path)
    t_a = np.array(t, np.int64)
    track, dup = sort_unique_times(track_from_wgs84(t_a, np.array(lat), np.array(lon), np.array(alt)))
    absolute = iso or bool(t_a.min() >= ABSOLUTE_AFTER_US)
    return GpsFile(path, "csv", track, absolute, {"gps_rows_duplicate_time": dup})


def _csv_time_us(text: str, scale: float) -> tuple[int, bool]:
    try:
        return int(round(float(text) * scale * 1e6)), False
    except ValueError:
        stamp = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
        return _utc_us(stamp), True


def _at_least_two(track: PoseTrack, path: Path) -> PoseTrack:
    if len(track) < 2:
        raise SourceError(f"only {len(track)} timestamped GPS fix; at least two are needed", path=path)
    return track


# -- alignment -----------------------------------------------------------------------------------------
def align_gps(gps: GpsFile, *, events_absolute: bool, events_clock: str, offset_s: float | None) -> AlignedGps:
    """The GPS track on the events' clock, by the rule of the module docstring.

    ``events_clock`` words the refusal, e.g. "Prophesee RAW EVT 2.0 times are relative to the camera's start".
    """
    if offset_s is not None:
        offset = int(round(offset_s * 1e6))
        reason = f"--gps-offset {offset_s:+.6f} s"
    elif events_absolute and gps.absolute:
        offset, reason = 0, "both clocks absolute (UTC)"
    else:
        gps_clock = "absolute UTC" if gps.absolute else "relative"
        raise SourceError(
            f"cannot align the GPS ({gps_clock} times) with the events ({events_clock})", path=gps.path,
            fix="gps_offset_to_align",
        )
    tr = gps.track
    shifted = PoseTrack(t=tr.t + offset, easting=tr.easting, northing=tr.northing, lat=tr.lat, lon=tr.lon,
                        alt=tr.alt, crs=tr.crs)
    return AlignedGps(shifted, offset, reason)


def aligned_gps_track(
    path: Path,
    *,
    events_absolute: bool,
    events_clock: str = "relative times",
    offset_s: float | None = None,
    topic: str | None = None,
    on_read: Callable[[GpsFile, AlignedGps], None] | None = None,
) -> PoseTrack:
    """Read a GPS file of any kind and put its fixes on the events' clock (for ``--gps`` / ``--gps-bag``).

    ``on_read`` receives the file and the alignment (counts, offset, reason) for provenance.
    """
    gps = read_gps_file(path, topic=topic)
    aligned = align_gps(gps, events_absolute=events_absolute, events_clock=events_clock, offset_s=offset_s)
    if on_read is not None:
        on_read(gps, aligned)
    return aligned.track
