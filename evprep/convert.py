"""Source → recording file: the format-independent part of ``evprep convert``."""

from __future__ import annotations

import datetime as dt
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from evprep.codecs import DEFAULT_CODEC
from evprep.errors import SourceError
from evprep.events import MonotonicGuard
from evprep.geo import path_length
from evprep.recording import RecordingWriter
from evprep.sources.base import Source
from evprep.summary import written_lines

FRAME_BATCH = 32
HINT_MARGIN_US = 60_000_000


@dataclass
class ConvertSummary:
    output: Path
    events: int
    frames: int
    poses: int
    duration_s: float
    distance_m: float
    crs: str
    counts: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0
    event_span: tuple[int, int] | None = None  # absolute µs of the first and last event
    pose_span: tuple[int, int] | None = None  # absolute µs of the first and last position
    report_overlap: bool = False  # print how much of the events the positions cover (GPS from a separate file)

    @property
    def overlap_s(self) -> float:
        """Seconds of the events' time range that the positions cover."""
        if self.event_span is None or self.pose_span is None:
            return 0.0
        lo, hi = max(self.event_span[0], self.pose_span[0]), min(self.event_span[1], self.pose_span[1])
        return max(0, hi - lo) / 1e6

    def lines(self) -> list[str]:
        rate = self.events / self.seconds / 1e6 if self.seconds > 0 else float("nan")
        details = [
            f"  events {self.events:,} over {self.duration_s:.1f} s, frames {self.frames:,}, poses {self.poses:,}"
            f" ({self.crs}, {self.distance_m:,.0f} m)",
            f"  converted in {self.seconds:.1f} s ({rate:.1f} M events/s)",
        ]
        if self.report_overlap and self.event_span is not None and self.pose_span is not None:
            share = 100.0 * self.overlap_s / self.duration_s if self.duration_s > 0 else 100.0
            details.append(f"  positions {_fmt_range(*self.pose_span)} cover {self.overlap_s:,.3f} s of the events' "
                           f"{self.duration_s:,.3f} s ({share:.1f} %)")
        return written_lines(self.output, details, self.counts)


def convert(
    source: Source,
    output: str | Path,
    *,
    frames: bool = True,
    codec: str = DEFAULT_CODEC,
    overwrite: bool = False,
    progress: bool = True,
    source_files: list[Path] | None = None,
    extra_attrs: dict[str, Any] | None = None,
    report_overlap: bool = False,
) -> ConvertSummary:
    """Stream ``source`` into a recording file at ``output`` (published atomically)."""
    started = time.perf_counter()
    output = Path(output)
    # Poses first: they are small, and a source without usable positions should fail before the
    # expensive event pass.
    track = source.poses()
    if len(track) < 2:
        raise SourceError("fewer than two valid position fixes; nothing to align the events with",
                          path=source_files[0] if source_files else None)
    where = source_files[0] if source_files else None
    hint = getattr(source, "time_range_hint", None)
    if hint is not None and (span_hint := hint()) is not None:
        # Refuse before the expensive pass when the source's index already shows the fixes miss the events
        # (with a margin, since index times are record times rather than event stamps).
        _check_overlap(track.t, span_hint, where, margin_us=HINT_MARGIN_US, advice=_overlap_advice(source))
    guard = MonotonicGuard()
    with RecordingWriter(
        output, sensor_size=source.sensor_size, source_format=source.name, source_files=source_files,
        codec=codec, overwrite=overwrite,
    ) as writer:
        bar = tqdm(desc=f"events {output.name}", unit="ev", unit_scale=True, disable=not progress, leave=False)
        for chunk in source.events():
            chunk = guard.apply(chunk)
            writer.add_events(chunk)
            bar.update(len(chunk))
        bar.close()
        span = writer.time_range
        if span is None:
            raise SourceError("the recording has no events", path=source_files[0] if source_files else None)
        _check_overlap(track.t, span, where, advice=_overlap_advice(source))
        n_frames = 0
        if frames:
            fbar = tqdm(desc=f"frames {output.name}", unit="frame", disable=not progress, leave=False)
            batch_t: list[int] = []
            batch_img: list[np.ndarray] = []
            for frame in source.frames():
                batch_t.append(frame.t)
                batch_img.append(frame.image)
                if len(batch_t) == FRAME_BATCH:
                    writer.add_frames(np.array(batch_t), np.stack(batch_img))
                    n_frames += len(batch_t)
                    fbar.update(len(batch_t))
                    batch_t, batch_img = [], []
            if batch_t:
                writer.add_frames(np.array(batch_t), np.stack(batch_img))
                n_frames += len(batch_t)
                fbar.update(len(batch_t))
            fbar.close()
        writer.set_poses(track)
        counts = dict(source.counts())
        for key, value in guard.counts().items():
            counts[key] = counts.get(key, 0) + value
        writer.add_counts(counts)
        writer.set_attr("source", source.describe())
        for key, value in (extra_attrs or {}).items():
            writer.set_attr(key, value)
        n_events = writer.n_events
        writer.commit()
    return ConvertSummary(
        output=output, events=n_events, frames=n_frames, poses=len(track),
        duration_s=(span[1] - span[0]) / 1e6, distance_m=path_length(track), crs=track.crs,
        counts=counts, seconds=time.perf_counter() - started, event_span=span,
        pose_span=(int(track.t[0]), int(track.t[-1])), report_overlap=report_overlap,
    )


def _overlap_advice(source: Source) -> str:
    """What to do about fixes that miss the events: the source's own words where it has options for it."""
    return str(getattr(source, "overlap_advice", None) or "check the clocks or the position file")


def _check_overlap(pose_t: np.ndarray, span: tuple[int, int], where: Path | None, margin_us: int = 0,
                   advice: str = "check the clocks or the position file") -> None:
    if pose_t[-1] + margin_us < span[0] or pose_t[0] - margin_us > span[1]:
        raise SourceError(
            f"position fixes ({_fmt_range(pose_t[0], pose_t[-1])}) do not overlap the events "
            f"({_fmt_range(*span)}); {advice}",
            path=where,
        )


def _fmt_range(t0: int, t1: int) -> str:
    fmt = "%Y-%m-%d %H:%M:%S.%f"
    a = dt.datetime.fromtimestamp(int(t0) / 1e6, tz=dt.UTC).strftime(fmt)[:-3]
    b = dt.datetime.fromtimestamp(int(t1) / 1e6, tz=dt.UTC).strftime(fmt)[:-3]
    return f"{a} to {b} UTC"
