"""Benchmark of ``evprep convert events``: decode rates per camera-file format and the end-to-end conversion.

Run: ``.venv/bin/python pipelines/bench/bench_events.py [--events 5000000] [--out /tmp/evprep-bench-events]``

The files are real events: the AEDAT4 sample of shared/realdata (DVXplorer, 111,954 events in 0.59 s)
repeated back to back in time until ``--events`` events, written in each format by faery's own writers
(AEDAT4 LZ4, RAW EVT 2.0 and 3.0, Event Stream, CSV). Prints, measured in this run (one process):

1. per format, M events per CPU second (best of ``--repeat``) of
   * evprep's ``CameraFileSource.events()`` (faery's Rust decoders, packets gathered into 256 Ki-event chunks
     of the evprep dtypes, sensor bounds checked),
   * faery's own Python-level path (``faery.events_stream_from_file``: its ``Decoder`` class, packets as
     they come, the ES row flip in numpy),
   * an independent decoder where one reads the format (aedat for AEDAT4, expelliarmus for EVT 2.0/3.0),
   with the event counts of all three compared;
2. ``evprep convert events`` end to end (best CPU time of ``--repeat`` runs, each in a fresh subprocess:
   the command's two library calls ``open_camera_file`` + ``convert``: detection, GPS, decode, time-order
   guard, ms index, blosc-lz4 HDF5 writes, atomic publish) on the AEDAT4 and EVT3 files and on files 10×
   longer: M events per CPU second and per wall second, and the subprocess's peak RSS. On a shared machine
   the CPU rate is the one to compare (the wall rate depends on the other jobs). With ``--baseline ROOT``
   (another checkout, e.g. the commit before a change) each conversion also runs with that checkout's
   evprep on the same files, alternating, so the before/after rates come from the same run and machine state.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
REALDATA = Path(os.environ.get("EVPREP_REALDATA", ROOT / ".." / "shared" / "realdata"))
SAMPLE = REALDATA / "tonic" / "sample.aedat4"
SIZE = (320, 240)
PACKET = 65_536


def sample_events(path: Path) -> np.ndarray:
    from faery import aedat

    with aedat.Decoder(str(path)) as decoder:
        return np.concatenate([p for t, p in decoder if t.data_type == "events"])  # type: ignore[misc]


def tiled(base: np.ndarray, n_events: int) -> Iterator[np.ndarray]:
    """``base`` repeated back to back in time (t from 0) until ``n_events`` events, in faery packets."""
    t0 = int(base["t"][0])
    period = int(base["t"][-1]) - t0 + 1
    copy = base.copy()
    copy["t"] -= t0
    done, k = 0, 0
    while done < n_events:
        block = copy[: n_events - done].copy()
        block["t"] += k * period
        for lo in range(0, len(block), PACKET):
            yield block[lo : lo + PACKET]
        done += len(block)
        k += 1


def write_files(base: np.ndarray, n_events: int, out: Path, tag: str, kinds: tuple[str, ...]) -> dict[str, Path]:
    from faery.file_encoder import events_to_file

    paths: dict[str, Path] = {}
    for kind in kinds:
        suffix = {"aedat4": ".aedat4", "evt2": ".raw", "evt3": ".raw", "es": ".es", "csv": ".csv"}[kind]
        path = out / f"{tag}-{kind}{suffix}"
        if not path.exists():
            n = n_events // 10 if kind == "csv" else n_events  # text is slow to write and read
            version = kind if kind in ("evt2", "evt3") else None
            events_to_file(tiled(base, n), str(path), SIZE, version=version, zero_t0=True,
                           use_write_suffix=False)
        paths[kind] = path
    return paths


def best_rate(fn: Callable[[], int], repeat: int) -> tuple[int, float]:
    best = float("inf")
    n = 0
    for _ in range(repeat):
        c0 = time.process_time()
        n = fn()
        best = min(best, time.process_time() - c0)
    return n, best


def decode_evprep(path: Path) -> int:
    from evprep.sources.camera_files import CameraFileSource

    src = CameraFileSource(path, sensor_size=SIZE if path.suffix in (".raw", ".csv") else None)
    return sum(len(c) for c in src.events())


def decode_faery_python(path: Path) -> int:
    import faery

    return sum(len(p) for p in faery.events_stream_from_file(str(path), dimensions_fallback=SIZE))


def decode_independent(kind: str, path: Path) -> tuple[str, int] | None:
    if kind == "aedat4":
        try:
            import aedat
        except ImportError:
            return None
        return "aedat", sum(len(p["events"]) for p in aedat.Decoder(str(path)) if "events" in p)
    if kind in ("evt2", "evt3"):
        try:
            from expelliarmus import Wizard
        except ImportError:
            return None
        return "expelliarmus", len(Wizard(encoding=kind).read(str(path)))
    return None


def bench_decoders(paths: dict[str, Path], repeat: int) -> None:
    for kind, path in paths.items():
        decode_evprep(path)  # warm-up: imports and the page cache, outside the timings
        decode_faery_python(path)
        n, ours = best_rate(lambda p=path: decode_evprep(p), repeat)
        n_f, theirs = best_rate(lambda p=path: decode_faery_python(p), repeat)
        line = (f"decode {kind:6s} {n:>11,} events ({path.stat().st_size / 1e6:6.1f} MB): evprep {n / ours / 1e6:6.1f}"
                f" M ev/s, faery Python path {n_f / theirs / 1e6:6.1f} M ev/s")
        c0 = time.process_time()
        other = decode_independent(kind, path)
        if other is not None:
            name, n_o = other
            rate = n_o / (time.process_time() - c0) / 1e6
            line += f", {name} {rate:6.1f} M ev/s (whole file at once)"
            assert n_o == n, f"{name} decodes {n_o} events, evprep {n}"
        assert n_f == n, f"faery's Python path decodes {n_f} events, evprep {n}"
        print(line, flush=True)


def write_gps_csv(path: Path, span_s: float) -> None:
    """A straight drive north at 10 m/s, 1 Hz, on the files' relative clock (t from 0)."""
    rows = ["t_us,lat,lon"]
    for k in range(int(span_s) + 3):
        rows.append(f"{(k - 1) * 1_000_000},{60.0 + k * 10 / 111_320:.8f},30.0")
    path.write_text("\n".join(rows) + "\n")


def peak_rss_mb() -> float:
    """This process's peak RSS. Linux's VmHWM belongs to the address space, so unlike ``ru_maxrss`` (which a
    child inherits from the parent it was started from) it starts afresh at exec."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def child(path: Path, gps: Path, out: Path, codec: str) -> None:
    """One conversion as ``evprep convert events`` runs it (the same two library calls), in a fresh process."""
    from evprep.convert import convert
    from evprep.sources.camera_files import open_camera_file

    wall0, cpu0 = time.perf_counter(), time.process_time()
    source = open_camera_file(path, gps=gps, gps_offset_s=0.0)
    summary = convert(source, out, frames=False, overwrite=True, progress=False, source_files=[path, gps], codec=codec)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    peak_mb = peak_rss_mb()
    print(json.dumps({"wall": wall, "cpu": cpu, "peak_mb": peak_mb, "events": summary.events}))


def convert_in_child(path: Path, gps: Path, out: Path, codec: str = "blosc-lz4", root: Path = ROOT) -> dict[str, float]:
    """One conversion in a fresh process importing evprep from ``root`` (this checkout or a baseline)."""
    proc = subprocess.run([sys.executable, __file__, "--child", str(path), str(gps), str(out), codec],
                          capture_output=True,
                          text=True, check=False, env={**os.environ, "PYTHONPATH": str(root)})
    if proc.returncode != 0:
        raise SystemExit(f"convert failed: {proc.stdout}{proc.stderr}")
    return json.loads(proc.stdout.splitlines()[-1])  # type: ignore[no-any-return]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--events", type=int, default=5_000_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("/tmp/evprep-bench-events"))
    parser.add_argument("--keep", action="store_true", help="Keep the files (default: delete them at the end).")
    parser.add_argument("--baseline", type=Path, default=None,
                        help="Another checkout whose evprep converts the same files first (before/after in one run).")
    parser.add_argument("--skip-decoders", action="store_true", help="Only the end-to-end conversions.")
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(Path(args.child[0]), Path(args.child[1]), Path(args.child[2]), args.child[3])
        return
    args.out.mkdir(parents=True, exist_ok=True)
    base = sample_events(SAMPLE)
    print(f"base: {SAMPLE.name}, {len(base):,} real events, tiled to {args.events:,} (CSV {args.events // 10:,})",
          flush=True)
    paths = write_files(base, args.events, args.out, "1x", ("aedat4", "evt2", "evt3", "es", "csv"))
    if not args.skip_decoders:
        bench_decoders(paths, args.repeat)
    long_paths = write_files(base, 10 * args.events, args.out, "10x", ("aedat4", "evt3"))
    period_s = (int(base["t"][-1]) - int(base["t"][0]) + 1) / 1e6
    gps = args.out / "gps.csv"
    write_gps_csv(gps, 10 * args.events / len(base) * period_s)
    runs = [(kind, tag, path, "blosc-lz4") for kind in ("aedat4", "evt3")
            for tag, path in (("1x", paths[kind]), ("10x", long_paths[kind]))]
    runs.append(("evt3", "10x", long_paths["evt3"], "none"))  # the codec's share of the cost
    roots = [("baseline", args.baseline.resolve()), ("this", ROOT)] if args.baseline else [("this", ROOT)]
    for kind, tag, path, codec in runs:
        best: dict[str, dict[str, float]] = {}
        for _ in range(args.repeat):  # alternating, so that both see the same machine state
            for label, root in roots:
                r = convert_in_child(path, gps, args.out / f"{tag}-{kind}.h5", codec, root)
                if label not in best or r["cpu"] < best[label]["cpu"]:
                    best[label] = r
        for label, _root in roots:
            r = best[label]
            n = int(r["events"])
            who = f"[{label}] " if args.baseline else ""
            print(f"{who}convert events {kind:6s} {tag:>3s} {codec:9s} ({path.stat().st_size / 1e6:6.1f} MB, "
                  f"{n:,} events): {n / r['cpu'] / 1e6:5.1f} M events per CPU second ({r['cpu']:.1f} s CPU), "
                  f"{n / r['wall'] / 1e6:5.1f} M events/s wall ({r['wall']:.1f} s), peak RSS {r['peak_mb']:.0f} MB",
                  flush=True)
    print(f"(this process: peak RSS {peak_rss_mb():.0f} MB)")
    if not args.keep:
        for path in args.out.iterdir():
            path.unlink()
        args.out.rmdir()


if __name__ == "__main__":
    main()
