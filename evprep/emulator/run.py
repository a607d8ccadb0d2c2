"""Frames → events → a file: the library side of ``evprep emulate`` (recording, v2e HDF5 or v2e text)."""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from evprep.codecs import DEFAULT_CODEC
from evprep.emulator.interpolate import InterpolationConfig
from evprep.emulator.params import DvsParams
from evprep.emulator.pipeline import Emulation, prepare_frame
from evprep.emulator.pixel import resolve_backend
from evprep.emulator.v2e_h5 import V2eH5Writer
from evprep.emulator.v2e_text import V2eTextWriter
from evprep.errors import ConfigError, SourceError
from evprep.events import EventChunk
from evprep.geo import PoseTrack
from evprep.recording import RecordingWriter
from evprep.summary import written_lines

OUTPUT_FORMATS = ("recording", "v2e", "v2e-text")
#: Events are buffered up to this many before an HDF5 append (one append per frame is slow).
WRITE_BATCH_EVENTS = 1 << 20
FRAME_BATCH = 32


@dataclass
class EmulateSummary:
    output: Path
    source_frames: int
    emulated_frames: int
    events: int
    on: int
    off: int
    noise: int
    seconds: float
    counts: dict[str, int] = field(default_factory=dict)

    def lines(self) -> list[str]:
        fps = self.emulated_frames / self.seconds if self.seconds > 0 else float("nan")
        return written_lines(self.output, [
            f"  frames {self.source_frames:,} (emulated {self.emulated_frames:,}), events {self.events:,} "
            f"(ON {self.on:,}, OFF {self.off:,}, of which shot noise {self.noise:,})",
            f"  emulated in {self.seconds:.1f} s ({fps:,.0f} frames/s)",
        ], self.counts)


class _EventBuffer:
    def __init__(self, sink: Any) -> None:
        self.sink = sink
        self.parts: list[EventChunk] = []
        self.n = 0

    def add(self, chunk: EventChunk) -> None:
        self.parts.append(chunk)
        self.n += len(chunk)
        if self.n >= WRITE_BATCH_EVENTS:
            self.flush()

    def flush(self) -> None:
        if self.parts:
            self.sink.add_events(EventChunk.concatenate(self.parts))
        self.parts, self.n = [], 0


def emulate_to_file(
    frames: Iterable[tuple[int, np.ndarray]],
    output: Path,
    *,
    params: DvsParams,
    width: int | None = None,
    height: int | None = None,
    seed: int = 0,
    interpolation: InterpolationConfig | None = None,
    output_format: str = "recording",
    store_frames: bool = True,
    codec: str = DEFAULT_CODEC,
    overwrite: bool = False,
    progress: bool = True,
    source_format: str = "frames",
    source_files: list[Path] | None = None,
    input_counts: dict[str, int] | None = None,
    extra_attrs: dict[str, Any] | None = None,
    input_path: Path | None = None,
) -> EmulateSummary:
    """Emulate ``frames`` (absolute µs, grey or BGR images of any size) and write ``output`` atomically."""
    if output_format not in OUTPUT_FORMATS:
        raise ConfigError(f"unknown output format {output_format!r}; choose one of {', '.join(OUTPUT_FORMATS)}")
    started = time.perf_counter()
    iterator = iter(frames)
    first = next(iterator, None)
    if first is None:
        raise SourceError("no readable frames", path=input_path)
    if width is None or height is None:
        h, w = first[1].shape[:2]
        width, height = width or w, height or h
    emulation = Emulation(params, width, height, seed=seed, interpolation=interpolation or InterpolationConfig())
    stored: list[tuple[int, np.ndarray]] = []
    bar = tqdm(desc=f"emulate {output.name}", unit="frame", disable=not progress, leave=False)

    if output_format == "recording":
        sink: Any = RecordingWriter(output, sensor_size=(width, height), source_format=source_format,
                                    source_files=source_files, codec=codec, overwrite=overwrite)
    elif output_format == "v2e":
        sink = V2eH5Writer(output, t_origin_us=int(first[0]), overwrite=overwrite, frames=store_frames)
    else:
        sink = V2eTextWriter(output, t_origin_us=int(first[0]), overwrite=overwrite)

    def flush_frames() -> None:
        if stored:
            sink.add_frames(np.array([t for t, _ in stored], np.int64), np.stack([img for _, img in stored]))
            stored.clear()

    def conditioned() -> Iterator[tuple[int, np.ndarray]]:
        for t, image in _chain(first, iterator):
            grey = prepare_frame(image, width, height)
            if store_frames and output_format == "recording":
                stored.append((t, grey))
                if len(stored) >= FRAME_BATCH:
                    flush_frames()
            elif store_frames and output_format == "v2e":
                sink.add_frame(t, grey)
            bar.update(1)
            yield t, grey

    n_events = 0
    with sink:
        buffer = _EventBuffer(sink)
        for chunk in emulation.run(conditioned()):
            buffer.add(chunk)
            n_events += len(chunk)
        buffer.flush()
        flush_frames()
        bar.close()
        counts = {**(input_counts or {}), **emulation.counts()}
        if output_format == "recording":
            _finish_recording(sink, counts, {**_provenance(params, seed, emulation, width, height),
                                             "statistics": emulation.statistics()}, extra_attrs or {})
        sink.commit()
    return _summary(output, emulation, n_events, time.perf_counter() - started, counts)


def _finish_recording(sink: RecordingWriter, counts: dict[str, int], provenance: dict[str, Any],
                      extra_attrs: dict[str, Any]) -> None:
    # Frames alone carry no positions: the recording gets an empty track.
    sink.set_poses(PoseTrack(t=np.empty(0, np.int64), easting=np.empty(0), northing=np.empty(0)))
    sink.add_counts(counts)
    sink.set_attr("emulator", provenance)
    for key, value in extra_attrs.items():
        sink.set_attr(key, value)


def _summary(output: Path, emulation: Emulation, n_events: int, seconds: float,
             counts: dict[str, int]) -> EmulateSummary:
    stats = emulation.emulator.stats if emulation.emulator else None
    return EmulateSummary(
        output=output, source_frames=emulation.interpolator.stats.source_frames,
        emulated_frames=emulation.interpolator.stats.output_frames, events=n_events,
        on=(stats.on_events + stats.shot_on_events) if stats else 0,
        off=(stats.off_events + stats.shot_off_events) if stats else 0,
        noise=(stats.shot_on_events + stats.shot_off_events) if stats else 0,
        seconds=seconds, counts=counts,
    )


def _chain(first: tuple[int, np.ndarray], rest: Iterator[tuple[int, np.ndarray]]) -> Iterator[tuple[int, np.ndarray]]:
    yield first
    yield from rest


def _provenance(params: DvsParams, seed: int, emulation: Emulation, width: int, height: int) -> dict[str, Any]:
    cfg = emulation.interpolator.config
    em = emulation.emulator
    # The order of events within one sub-step depends on the backend (numpy or the numba kernels).
    return {"model": "v2e pixel model (evprep.emulator)", "params": params.to_dict(), "seed": seed,
            "backend": em.backend if em is not None else resolve_backend("auto"),
            "width": width, "height": height,
            "interpolation": {"mode": cfg.mode, "upsampling": cfg.upsampling,
                              "timestamp_resolution_us": cfg.timestamp_resolution_us,
                              "max_upsampling": cfg.max_upsampling}}
