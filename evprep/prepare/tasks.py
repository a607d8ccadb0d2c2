"""One conversion task per recording: what a Dask worker runs.

The task calls the same library functions as the ``evprep convert <kind>`` command (the source class and
:func:`evprep.convert.convert`, with the command's defaults), so a recording prepared here is the file the
sequential command writes. It never raises for a bad recording: the error comes back as a result, so that
Dask does not retry it and the other recordings go on. Only a worker that dies (killed, out of memory)
makes Dask run the task again on another worker.

Each attempt writes under its own temporary name in ``recordings/.tmp/`` and renames the finished file into
place, so two attempts of one task (a worker thought dead that was not) never write the same file.
"""

from __future__ import annotations

import os
import socket
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evprep.codecs import DEFAULT_CODEC
from evprep.errors import EvprepError
from evprep.prepare.discover import RecordingJob

TMP_DIR = ".tmp"


@dataclass(frozen=True)
class TaskResult:
    """What a conversion task reports: the summary on success, the one-line error otherwise."""

    name: str
    ok: bool
    events: int = 0
    frames: int = 0
    seconds: float = 0.0  # the conversion itself, measured inside the worker (wall)
    cpu_seconds: float = 0.0  # CPU time of the worker process meanwhile (robust to other jobs' load)
    lines: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    error: str = ""
    worker: str = ""


def limit_threads(threads: int) -> None:
    """One task's numeric libraries use ``threads`` threads (workers × tasks × threads ≤ cores).

    The environment variables reach libraries loaded after this call (a fresh worker process); OpenCV's pool
    is set directly because cv2 may already be imported.
    """
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        os.environ[var] = str(threads)
    import cv2

    cv2.setNumThreads(threads)


def convert_recording(job: RecordingJob, output: str, threads: int = 1) -> TaskResult:
    """Convert ``job`` into ``output`` (atomically); errors become a failed :class:`TaskResult`."""
    limit_threads(threads)
    final = Path(output)
    tmp_dir = final.parent / TMP_DIR
    tmp_dir.mkdir(parents=True, exist_ok=True)
    tmp = tmp_dir / f"{final.stem}.{uuid.uuid4().hex[:12]}.h5"
    worker = f"{socket.gethostname()}:{os.getpid()}"
    started = time.perf_counter()
    cpu_started = time.process_time()
    try:
        summary, extra, warnings = _CONVERTERS[job.kind](job, tmp)
        os.replace(tmp, final)
    except EvprepError as err:
        return TaskResult(job.name, ok=False, error=str(err), worker=worker,
                          seconds=time.perf_counter() - started)
    except Exception as err:  # a reader that met damage it has no message for: still one line, still isolated
        where = f"{job.main_input}: " if str(job.main_input) not in str(err) else ""
        text = " ".join(str(err).split()) or "no message"
        return TaskResult(job.name, ok=False, error=f"{where}{type(err).__name__}: {text}", worker=worker,
                          seconds=time.perf_counter() - started)
    finally:
        tmp.unlink(missing_ok=True)
    lines = [line.replace(str(tmp), str(final)) for line in summary.lines()] + extra
    return TaskResult(job.name, ok=True, events=summary.events, frames=summary.frames,
                      seconds=time.perf_counter() - started, cpu_seconds=time.process_time() - cpu_started,
                      lines=lines, warnings=warnings, worker=worker)


def _common(job: RecordingJob) -> dict[str, Any]:
    return {"frames": bool(job.options.get("frames", True)), "codec": job.options.get("compression", DEFAULT_CODEC),
            "progress": False}


def _mvsec(job: RecordingJob, out: Path) -> tuple[Any, list[str], list[str]]:
    from evprep.convert import convert
    from evprep.sources.mvsec import open_mvsec

    data, gt = Path(job.inputs["data"]), Path(job.inputs["gt"])
    source = open_mvsec(data, gt, camera=job.options.get("camera", "left"))
    try:
        return convert(source, out, source_files=[data, gt], **_common(job)), [], []
    finally:
        source.close()


def _ddd17(job: RecordingJob, out: Path) -> tuple[Any, list[str], list[str]]:
    from evprep.convert import convert
    from evprep.sources.ddd17 import Ddd17Source

    path = Path(job.inputs["file"])
    source = Ddd17Source(path, progress=False, rotate180=bool(job.options.get("rotate180", False)))
    try:
        summary = convert(source, out, source_files=[path], **_common(job))
        extra = [f"  device clock → host: offset {e.offset_us / 1e6:.6f} s (spread {e.spread_us:.0f} µs over "
                 f"{e.packets} packets, from row {e.first_row})" for e in source.epochs]
        return summary, extra, []
    finally:
        source.close()


def _brisbane(job: RecordingJob, out: Path) -> tuple[Any, list[str], list[str]]:
    from evprep.convert import convert
    from evprep.sources.brisbane import BrisbaneSource

    events, nmea = Path(job.inputs["events"]), Path(job.inputs["nmea"])
    offset = job.options.get("gps_offset_s")
    source = BrisbaneSource(events, nmea, gps_offset_s=float(offset) if offset is not None else None,
                            traverse=job.options.get("traverse"))
    try:
        summary = convert(source, out, source_files=[events, nmea], **_common(job))
        info = source.describe()
        extra = [f"  GPS offset {info['gps_offset_us'] / 1e6:+.3f} s ({info['gps_offset_source']})"]
        return summary, extra, [f"{job.name}: {w}" for w in source.warnings]
    finally:
        source.close()


def _robotcar(job: RecordingJob, out: Path) -> tuple[Any, list[str], list[str]]:
    from evprep.convert import convert
    from evprep.emulator.params import default_params, params_from_preset
    from evprep.sources.robotcar import RobotcarSource

    opts = job.options
    # The defaults of `evprep convert robotcar` without emulator flags (v2e's CLI defaults, seed 0).
    preset = opts.get("dvs_params")
    params = (params_from_preset(preset, photoreceptor_noise=False, timing="v2e") if preset else default_params())
    lut, gps = job.inputs.get("lut"), job.inputs.get("gps")
    source = RobotcarSource(Path(job.inputs["traversal"]), camera=opts.get("camera", "stereo/centre"),
                            width=opts.get("width", 346), height=opts.get("height", 260), params=params,
                            seed=opts.get("seed", 0), lut=Path(lut) if lut else None,
                            gps=Path(gps) if gps else None, progress=False)
    try:
        summary = convert(source, out, source_files=source.source_files(),
                          extra_attrs={"emulator": source.emulator_provenance()}, **_common(job))
        return summary, [], []
    finally:
        source.close()


def _h5(job: RecordingJob, out: Path) -> tuple[Any, list[str], list[str]]:
    from evprep.convert import convert
    from evprep.prepare.discover import parse_sensor_size
    from evprep.sources.h5events import H5EventsSource

    path = Path(job.inputs["file"])
    poses = Path(job.inputs["poses"]) if "poses" in job.inputs else None
    source = H5EventsSource(path, poses, sensor_size=parse_sensor_size(job.options.get("sensor_size")),
                            time_offset_us=job.options.get("time_offset_us"))
    try:
        summary = convert(source, out, source_files=[path] + ([poses] if poses else []), **_common(job))
        extra = [f"  layout {source.layout}, sensor {source.sensor_size[0]}x{source.sensor_size[1]}"]
        return summary, extra, []
    finally:
        source.close()


_CONVERTERS = {"mvsec": _mvsec, "ddd17": _ddd17, "brisbane": _brisbane, "robotcar": _robotcar, "h5": _h5}
