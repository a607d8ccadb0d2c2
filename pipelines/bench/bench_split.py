"""Benchmark of the split and of the shard reader (numbers for docs/split.md and the README table).

    .venv/bin/python pipelines/bench/bench_split.py            # default run, under ~2 minutes
    .venv/bin/python pipelines/bench/bench_split.py --quick    # smaller sizes, for a smoke test

Part 1, splitting positions only (cells, buffer, roles, positives, the guarantee check) for 10⁴ → 10⁶
bins on a street-grid drive with revisits; baseline: the same buffer computed by brute force (every
training bin against every test bin, numpy blocks), the obvious O(n²) method, measured at the sizes it
can finish. Time per bin that stays flat from 10⁴ to 10⁶ means the split is not quadratic.

Part 2, random reads of 20,000-event bins through ``ShardSet.read_bin`` (one process, warm page cache);
baseline: the same bins read from a recording file with ``Recording.events_between``, which is what a
trainer without shards would do. Reported in two steps, so that the layout and the codec are not mixed up:
the shard layout against the recording **with the same codec** (the recording's default, blosc-lz4), then
the codec gain, each other shard codec against shards with that default codec.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from evprep.codecs import DEFAULT_CODEC
from evprep.events import EventChunk
from evprep.geo import track_from_local
from evprep.manifest import write_manifest
from evprep.recording import Recording, RecordingWriter
from evprep.shards import ShardSet, ShardWriter
from evprep.split.geometry import TEST, apply_buffer, cell_keys, choose_test_cells, split_bins


def street_drive(n: int, seed: int = 0) -> np.ndarray:
    """n bin positions 0.5 m apart on a random Manhattan drive (80 m blocks) that revisits streets."""
    rng = np.random.default_rng(seed)
    legs = n // 160 + 1
    dirs = np.array([[1.0, 0], [-1.0, 0], [0, 1.0], [0, -1.0]])[rng.integers(0, 4, legs)]
    steps = np.repeat(dirs, 160, axis=0)[:n] * 0.5
    return np.cumsum(steps, axis=0) + rng.normal(0, 0.5, (n, 2))


def brute_buffer(xy: np.ndarray, is_test: np.ndarray, buffer_m: float) -> np.ndarray:
    train, test = xy[~is_test], xy[is_test]
    near = np.zeros(len(train), bool)
    for lo in range(0, len(train), 256):
        d2 = ((train[lo : lo + 256, None, :] - test[None, :, :]) ** 2).sum(-1)
        near[lo : lo + 256] = (d2 < buffer_m**2).any(axis=1)
    return near


def bench_split(sizes: list[int], brute_max: int) -> None:
    print("== split of n bins (positions only), one core ==")
    print(f"{'bins':>10} {'split s':>9} {'µs/bin':>8} {'brute buffer s':>15} {'speed-up':>9}")
    times = {}
    for n in sizes:
        xy = street_drive(n)
        rec = np.zeros(n, np.int64)
        t0 = time.perf_counter()
        result = split_bins(xy[:, 0], xy[:, 1], rec, ["r"], cell_m=100.0, test_fraction=0.2, buffer_m=25.0,
                            queries=("random", 0.25, ""), lambda_m=10.0, phi_m=20.0, seed=0)
        dt = time.perf_counter() - t0
        times[n] = dt
        brute = ""
        ratio = ""
        if n <= brute_max:
            _, cell_test = choose_test_cells(cell_keys(xy[:, 0], xy[:, 1], 100.0), 0.2, 0)
            _, inverse = np.unique(cell_keys(xy[:, 0], xy[:, 1], 100.0), axis=0, return_inverse=True)
            is_test = cell_test[inverse.ravel()]
            t1 = time.perf_counter()
            near = brute_buffer(xy, is_test, 25.0)
            bt = time.perf_counter() - t1
            # Same answer as the k-d tree, or the comparison means nothing.
            assert np.array_equal(near, apply_buffer(xy, is_test, 25.0)[~is_test] == -1)
            brute, ratio = f"{bt:15.3f}", f"{bt / dt:8.1f}x"
        assert (result.labels == TEST).any()
        print(f"{n:>10,} {dt:9.3f} {dt / n * 1e6:8.2f} {brute:>15} {ratio:>9}")
    lo, hi = min(sizes), max(sizes)
    exponent = np.log(times[hi] / times[lo]) / np.log(hi / lo)
    print(f"growth exponent from {lo:,} to {hi:,} bins: {exponent:.2f} (1 = linear, 2 = quadratic)")


def write_bench_shards(directory: Path, n_bins: int, events_per_bin: int, codec: str) -> None:
    rng = np.random.default_rng(0)
    writer = ShardWriter(directory, "train/shard-00000.h5", split="train", sensor_size=(346, 260), config_hash="b",
                         with_frames=False, codec=codec)
    for i in range(n_bins):
        t = np.sort(rng.integers(0, 50_000, events_per_bin))
        writer.add_bin(id=i, recording="r", role=0, has_positive=True, t_start=i * 50_000, t_end=(i + 1) * 50_000,
                       easting=float(i), northing=0.0, lat=np.nan, lon=np.nan, x=rng.integers(0, 346, events_per_bin),
                       y=rng.integers(0, 260, events_per_bin), t_rel=t, p=rng.integers(0, 2, events_per_bin))
    info = writer.commit()
    write_manifest(directory, {
        "format": "evprep.shards", "format_version": 1, "crs": "local", "sensor_size": [346, 260],
        "has_frames": False, "shards": [info.to_dict()],
        "thresholds": {"lambda_m": 10, "delta_m": 25, "phi_m": 20, "random_negatives": 500, "hard_negatives": 10},
    })


def write_bench_recording(path: Path, n_bins: int, events_per_bin: int) -> None:
    rng = np.random.default_rng(0)
    with RecordingWriter(path, sensor_size=(346, 260), source_format="bench") as writer:
        for i in range(n_bins):
            t = i * 50_000 + np.sort(rng.integers(0, 50_000, events_per_bin))
            writer.add_events(EventChunk.from_arrays(rng.integers(0, 346, events_per_bin),
                                                     rng.integers(0, 260, events_per_bin), t,
                                                     rng.integers(0, 2, events_per_bin)))
        writer.set_poses(track_from_local(np.array([0, n_bins * 50_000]), np.zeros(2), np.zeros(2)))
        writer.commit()


def bench_reader(n_bins: int, events_per_bin: int, reads: int) -> None:
    print(f"\n== random reads of {events_per_bin:,}-event bins, one process ({n_bins:,} bins stored) ==")
    order = np.random.default_rng(1).integers(0, n_bins, reads)
    with tempfile.TemporaryDirectory() as tmp:
        rec_path = Path(tmp) / "rec.h5"
        write_bench_recording(rec_path, n_bins, events_per_bin)
        with Recording(rec_path) as rec:
            t0 = time.perf_counter()
            for i in order:
                rec.events_between(int(i) * 50_000, (int(i) + 1) * 50_000)
            base = reads / (time.perf_counter() - t0)
        print(f"{'baseline: Recording.events_between (' + DEFAULT_CODEC + ')':<48} {base:10,.0f} bins/s")
        rates: dict[str, float] = {}
        for codec in (DEFAULT_CODEC, "none", "lzf"):
            directory = Path(tmp) / codec
            write_bench_shards(directory, n_bins, events_per_bin, codec)
            size = (directory / "train/shard-00000.h5").stat().st_size / 1e6
            ds = ShardSet(directory)
            ds.read_bin(0)
            t0 = time.perf_counter()
            for i in order:
                ds.read_bin(int(i))
            rates[codec] = reads / (time.perf_counter() - t0)
            ds.close()
            if codec == DEFAULT_CODEC:  # like for like: same codec as the recording, only the layout differs
                note = f"{rates[codec] / base:6.1f}x the recording (same codec: the layout's gain)"
            else:
                note = f"{rates[codec] / rates[DEFAULT_CODEC]:6.1f}x shards in {DEFAULT_CODEC} (the codec's gain)"
            print(f"{'ShardSet.read_bin, shard codec ' + codec:<48} {rates[codec]:10,.0f} bins/s  {note}  "
                  f"({size:,.0f} MB)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
    args = parser.parse_args()
    if args.quick:
        bench_split([10_000, 30_000], brute_max=10_000)
        bench_reader(200, 20_000, 1_000)
    else:
        bench_split([10_000, 30_000, 100_000, 300_000, 1_000_000], brute_max=30_000)
        bench_reader(1_000, 20_000, 5_000)


if __name__ == "__main__":
    main()
