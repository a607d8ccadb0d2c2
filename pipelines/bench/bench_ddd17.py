"""Benchmark of the DDD17/DDD20 reader: batched numpy decode vs a straightforward per-packet decode.

Run: ``.venv/bin/python pipelines/bench/bench_ddd17.py [--events 10000000] [--out /tmp/evprep-bench-ddd17]``

Prints, measured in this run on this machine (one process, one core):
1. the decode rate of ``Ddd17Source.events()`` (header scan + clock estimate + decode of every polarity
   packet, host-clock times) and of a straightforward per-packet decode (one h5py read, one
   ``struct.unpack`` and one numpy decode per row — how the DDD tools read packets), on the same file,
   for full packets (8192 events: a busy scene, 0.8 M events/s or more) and for 10 ms packets of 1024
   events (a quiet scene, ~0.1 M events/s);
2. the peak RSS of a subprocess decoding the full-packet file and a file 10× larger (bounded memory).

The files are layout-faithful (formats.md §2): polarity packets at most 10 ms long, an IMU packet every
4 packets, GPS channels, 128-row blocks and the zero tail.
"""

from __future__ import annotations

import argparse
import json
import resource
import struct
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

from evprep.events import EventChunk
from evprep.sources.ddd17 import TS_OVERFLOW_SHIFT, Ddd17Source
from evprep.synth.ddd17_writer import DddFileWriter, imu6_packet, packet_header

T0 = 1_487_350_455_000_000
PACKET_US = 10_000  # libcaer's default container interval [mem]: a packet is at most 10 ms of events


def write_bench_file(path: Path, n_events: int, packet_events: int = 8192, seed: int = 0) -> int:
    """Stream a DDD17-layout file with ``n_events`` events in packets of ``packet_events``; returns rows kept."""
    rng = np.random.default_rng(seed)
    # A few packet templates (x, y, p words) reused with fresh timestamps keep writing fast.
    templates = []
    for _ in range(16):
        x = rng.integers(0, 346, packet_events, dtype=np.uint32)
        y = rng.integers(0, 260, packet_events, dtype=np.uint32)
        p = rng.integers(0, 2, packet_events, dtype=np.uint32)
        templates.append((x << 17) | (y << 2) | (p << 1) | 1)
    packet_us = PACKET_US
    steps = np.sort(rng.integers(0, packet_us, packet_events)).astype(np.int64)
    device0 = (1 << TS_OVERFLOW_SHIFT) - 60_000_000  # wraps a minute in
    offset = T0 - device0
    n_packets = max(1, n_events // packet_events)
    with DddFileWriter(path) as w:
        for k in range(n_packets):
            device = device0 + k * packet_us + steps
            overflow = int(device[0]) >> TS_OVERFLOW_SHIFT
            device = np.minimum(device, ((overflow + 1) << TS_OVERFLOW_SHIFT) - 1)  # one overflow period
            words = np.empty((packet_events, 2), "<u4")
            words[:, 0] = templates[k % len(templates)]
            words[:, 1] = (device & ((1 << TS_OVERFLOW_SHIFT) - 1)).astype(np.uint32)
            header = packet_header(1, 8, overflow, packet_events, packet_events, packet_events)
            host = int(device[-1]) + offset + int(rng.integers(200, 900))
            w.add_packet(host, (header, words.tobytes()))
            if k % 4 == 3:
                w.add_packet(host + 100, imu6_packet([int(device[-1])], rng))
        t_end = T0 + n_packets * packet_us
        for i, t in enumerate(range(T0 - 1_000_000, t_end + 20_000_000, 100_000)):
            w.add_value("latitude", t, 47.377 + i * 1e-6)
            w.add_value("longitude", t + 2000, 8.542 + i * 1e-6)
        kept = w.rows_written["dvs"]
    return kept


def decode_ours(path: Path) -> tuple[int, float, float]:
    """(events, wall s, CPU s) of ``Ddd17Source.events()`` over the whole file."""
    started, cpu = time.perf_counter(), time.process_time()
    src = Ddd17Source(path)
    n = 0
    for chunk in src.events():
        n += len(chunk)
    src.close()
    return n, time.perf_counter() - started, time.process_time() - cpu


def decode_per_packet(path: Path, offset: int) -> tuple[int, float, float]:
    """The straightforward reader: one row at a time, one numpy decode per packet, host times per packet."""
    started, cpu = time.perf_counter(), time.process_time()
    n = 0
    with h5py.File(path, "r") as h5:
        data, stamps = h5["dvs/data"], h5["dvs/timestamp"]
        for i in range(data.shape[0]):
            if stamps[i] == 0:
                continue
            _host, header, body = data[i]
            etype, _src, size, _tso, overflow, capacity, number, _valid = struct.unpack("<hhiiiiii",
                                                                                         bytes(header))
            if etype != 1 or size != 8 or len(body) != capacity * size:
                continue
            words = np.frombuffer(body, "<u4").reshape(capacity, 2)[:number]
            word = words[:, 0]
            valid = (word & 1) == 1
            chunk = EventChunk.from_arrays(
                (word >> 17)[valid], ((word >> 2) & 0x7FFF)[valid],
                (words[:, 1].astype(np.int64) + (overflow << TS_OVERFLOW_SHIFT) + offset)[valid],
                ((word >> 1) & 1)[valid],
            )
            n += len(chunk)
    return n, time.perf_counter() - started, time.process_time() - cpu


def child(path: Path) -> None:
    n, seconds, _cpu = decode_ours(path)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"events": n, "seconds": seconds, "peak_rss_mb": peak_mb}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=10_000_000)
    ap.add_argument("--out", type=Path, default=Path("/tmp/evprep-bench-ddd17"))
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child)
        return
    args.out.mkdir(parents=True, exist_ok=True)
    small, large = args.out / "rec_1x.hdf5", args.out / "rec_10x.hdf5"
    for packet_events in (8192, 1024):
        path = small if packet_events == 8192 else args.out / "rec_small_packets.hdf5"
        t = time.perf_counter()
        rows = write_bench_file(path, args.events, packet_events)
        print(f"wrote {path.name}: {rows} packet rows of {packet_events} events, {path.stat().st_size / 1e6:.0f} MB "
              f"in {time.perf_counter() - t:.1f} s")
        decode_ours(path)  # warm the page cache so both readers see the same storage state
        # Best of 5 by CPU time: the development machine is shared, and CPU seconds of this process are
        # what "one core" means; the wall time of the same run is printed beside it.
        n_ours, w_ours, c_ours = min((decode_ours(path) for _ in range(5)), key=lambda r: r[2])
        offset = Ddd17Source(path).epochs[0].offset_us
        n_base, w_base, c_base = min((decode_per_packet(path, offset) for _ in range(5)), key=lambda r: r[2])
        assert n_ours == n_base, (n_ours, n_base)
        r_ours, r_base = n_ours / c_ours / 1e6, n_base / c_base / 1e6
        print(f"  decode {n_ours:,} events ({packet_events}-event packets, best of 5, per CPU second): evprep "
              f"batched {r_ours:.1f} M events/s ({c_ours:.2f} s CPU, {w_ours:.2f} s wall), per-packet baseline "
              f"{r_base:.1f} M events/s ({c_base:.2f} s CPU, {w_base:.2f} s wall) → {r_ours / r_base:.1f}×")

    t = time.perf_counter()
    rows = write_bench_file(large, args.events * 10, seed=1)
    print(f"wrote {large.name}: {rows} packet rows, {large.stat().st_size / 1e6:.0f} MB "
          f"in {time.perf_counter() - t:.1f} s")
    for path in (small, large):
        out = subprocess.run([sys.executable, __file__, "--child", str(path)], check=True, capture_output=True,
                             text=True)
        res = json.loads(out.stdout)
        print(f"peak RSS decoding {path.name} ({path.stat().st_size / 1e6:.0f} MB, {res['events']:,} events): "
              f"{res['peak_rss_mb']:.0f} MB ({res['events'] / res['seconds'] / 1e6:.1f} M events/s)")
    large.unlink()


if __name__ == "__main__":
    main()
