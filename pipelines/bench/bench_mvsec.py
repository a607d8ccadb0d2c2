"""Benchmark of the MVSEC path: event decode, end-to-end convert, compression codecs, memory.

Run: ``.venv/bin/python pipelines/bench/bench_mvsec.py [--events 4000000] [--out /tmp/evprep-bench]``

Prints, measured in this run on this machine:
1. decode rate of our numpy EventArray decoder vs rosbags' generic ``deserialize_ros1`` path on the same
   bag (the baseline is timed on the first messages only, it is that slow) — at the DAVIS driver's default
   30 messages/s and at a stress rate of 1000 messages/s;
2. each compression codec: write rate and bytes per event on realistic (synthetic-drive) events;
3. ``evprep convert mvsec`` end to end (a subprocess) and its peak RSS on a bag and on a bag 10× larger.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from evprep.codecs import CODECS
from evprep.events import EventChunk
from evprep.geo import track_from_local
from evprep.recording import RecordingWriter
from evprep.sources.rosbag import EventArrayStream, open_bag
from evprep.sources.rosmsgs import EVENT_ARRAY
from evprep.synth.mvsec_writer import (
    GpsFixes,
    write_mvsec_data_bag,
    write_mvsec_gt_bag,
)
from evprep.synth.traverse import Traversal, TraversalSpec
from evprep.synth.world import Town

T0 = 1_506_117_000_000_000


def random_events(n: int, rate_hz: float, seed: int) -> list[EventChunk]:
    """Uniformly scattered events at a constant rate, generated in 1 M blocks."""
    rng = np.random.default_rng(seed)
    out, t_start, block = [], T0, 1_000_000
    for lo in range(0, n, block):
        m = min(block, n - lo)
        dt = rng.exponential(1e6 / rate_hz, m)
        t = t_start + np.cumsum(dt).astype(np.int64)
        t_start = int(t[-1])
        out.append(EventChunk.from_arrays(rng.integers(0, 346, m), rng.integers(0, 260, m), t, rng.integers(0, 2, m)))
    return out


def write_bag_pair(folder: Path, name: str, chunks: list[EventChunk], message_us: int) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    data = write_mvsec_data_bag(folder / f"{name}_data.bag", chunks, message_us=message_us)
    t_end = int(chunks[-1].t[-1])
    gps_t = np.arange(T0 - 1_000_000, t_end + 1_000_000, 200_000, dtype=np.int64)
    lat = 39.952 + np.linspace(0, 0.002, len(gps_t))
    gps = GpsFixes(gps_t, lat, np.full(len(gps_t), -75.193), np.zeros(len(gps_t)), np.zeros(len(gps_t), np.int8))
    return data, write_mvsec_gt_bag(folder / f"{name}_gt.bag", gps=gps)


def bench_decode(data: Path, baseline_events: int) -> dict[str, float]:
    reader = open_bag(data)
    stream = EventArrayStream(data, reader, "/davis/left/events", (346, 260))
    t = time.perf_counter()
    n = sum(len(c) for c in stream.chunks())
    ours = n / (time.perf_counter() - t)
    from evprep.sources.rosmsgs import typestore

    store = typestore()
    t = time.perf_counter()
    m = 0
    for _conn, _ts, raw in reader.messages(connections=stream.conns):
        msg = store.deserialize_ros1(raw, EVENT_ARRAY)
        ev = msg.events
        x = np.fromiter((e.x for e in ev), np.uint16, len(ev))
        y = np.fromiter((e.y for e in ev), np.uint16, len(ev))
        ts = np.fromiter((e.ts.sec * 1_000_000 + e.ts.nanosec // 1000 for e in ev), np.int64, len(ev))
        p = np.fromiter((e.polarity for e in ev), np.uint8, len(ev))
        m += len(x) + 0 * (len(y) + len(ts) + len(p))
        if m >= baseline_events:
            break
    generic = m / (time.perf_counter() - t)
    reader.close()
    return {"events": n, "ours_ev_s": ours, "generic_ev_s": generic, "ratio": ours / generic}


def bench_codecs(folder: Path, chunks: list[EventChunk]) -> list[dict[str, float | str]]:
    n = sum(len(c) for c in chunks)
    rows = []
    for name in CODECS:
        out = folder / f"codec-{name}.h5"
        out.unlink(missing_ok=True)
        t = time.perf_counter()
        with RecordingWriter(out, sensor_size=(346, 260), source_format="bench", codec=name) as w:
            for c in chunks:
                w.add_events(c)
            w.set_poses(track_from_local(np.array([0, 1]), np.zeros(2), np.zeros(2)))
            w.commit()
        dt = time.perf_counter() - t
        rows.append({"codec": name, "write_ev_s": n / dt, "bytes_per_event": out.stat().st_size / n})
        out.unlink()
    return rows


CONVERT_SNIPPET = """
import resource, subprocess, sys, time
t = time.perf_counter()
r = subprocess.run(sys.argv[1:], capture_output=True, text=True)
dt = time.perf_counter() - t
if r.returncode: sys.exit(r.stderr)
print(dt, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
"""


def bench_convert(data: Path, gt: Path, out: Path) -> tuple[float, float]:
    cmd = [sys.executable, "-c", CONVERT_SNIPPET, sys.executable, "-m", "evprep", "convert", "mvsec", str(data),
           "--gt", str(gt), "-o", str(out), "--overwrite", "--quiet"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    seconds, rss_kb = res.stdout.split()
    return float(seconds), float(rss_kb) / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=4_000_000, help="events in the 1x bag")
    ap.add_argument("--out", type=Path, default=Path("/tmp/evprep-bench-mvsec"))
    args = ap.parse_args()
    folder = args.out
    folder.mkdir(parents=True, exist_ok=True)
    results: dict[str, object] = {}

    print(f"== decode ({args.events:,} events, ~1 M ev/s scene) ==")
    chunks = random_events(args.events, 1e6, seed=1)
    for label, message_us in (("30 msg/s", 33_333), ("1000 msg/s", 1000)):
        data, gt = write_bag_pair(folder, f"decode{message_us}", chunks, message_us)
        r = bench_decode(data, baseline_events=200_000)
        results[f"decode {label}"] = r
        print(f"{label:>11}: ours {r['ours_ev_s'] / 1e6:6.1f} M ev/s   rosbags deserialize_ros1 "
              f"{r['generic_ev_s'] / 1e6:6.3f} M ev/s   ratio {r['ratio']:6.0f}x")

    print("== compression (events of a 40 m day drive through the synthetic town) ==")
    drive = Traversal(Town(seed=7, approx_length_m=300), TraversalSpec("bench", "day", seed=1, distance_m=40))
    for row in (rows := bench_codecs(folder, list(drive.events()))):
        print(f"{row['codec']:>11}: write {row['write_ev_s'] / 1e6:6.1f} M ev/s   {row['bytes_per_event']:.2f} B/event")
    results["codecs"] = rows

    print("== convert end to end and peak RSS ==")
    data1, gt1 = write_bag_pair(folder, "size1x", chunks, 33_333)
    chunks10 = random_events(args.events * 10, 1e6, seed=2)
    data10, gt10 = write_bag_pair(folder, "size10x", chunks10, 33_333)
    del chunks10
    for label, data, gt, n in (("1x", data1, gt1, args.events), ("10x", data10, gt10, args.events * 10)):
        seconds, rss = bench_convert(data, gt, folder / f"{label}.h5")
        results[f"convert {label}"] = {"events": n, "seconds": seconds, "ev_s": n / seconds, "peak_rss_mb": rss,
                                       "bag_mb": data.stat().st_size / 1e6}
        print(f"{label:>4}: {n:,} events, bag {data.stat().st_size / 1e6:,.0f} MB: {seconds:.2f} s "
              f"({n / seconds / 1e6:.1f} M ev/s incl. start-up), peak RSS {rss:.0f} MB")
    r1, r10 = results["convert 1x"], results["convert 10x"]
    steady = (r10["events"] - r1["events"]) / (r10["seconds"] - r1["seconds"])  # type: ignore[index]
    print(f"convert rate without start-up ((10x - 1x) events / (10x - 1x) seconds): {steady / 1e6:.1f} M ev/s")
    print(f"peak RSS 10x / 1x = {r10['peak_rss_mb'] / r1['peak_rss_mb']:.2f}")  # type: ignore[index]
    (folder / "results.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
