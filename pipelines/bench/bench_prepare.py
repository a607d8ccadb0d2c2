"""Benchmark of ``evprep prepare``: N synthetic RobotCar traversals with 1 and 2 local workers.

    .venv/bin/python pipelines/bench/bench_prepare.py              # 8 traversals of the tiny sample
    .venv/bin/python pipelines/bench/bench_prepare.py --recordings 4 --dataset mvsec

Measured in one run, on the same raw files:

* baseline: the sequential loop the recipes had, one ``evprep convert <kind>`` process per recording;
* ``prepare`` with 1 worker and with 2 workers (LocalCluster, conversion only: ``--no-split``);
* the per-task overhead of Dask: the conversion phase's wall time with 1 worker (tasks run one after another)
  minus the sum of the tasks' own conversion times measured inside the worker, per task and as a fraction of
  the conversion time; the cluster's start-up is a separate, fixed cost and printed on its own;
* for RobotCar the cost per image (task time / images), the number the extrapolation to a real dataset uses.

The speed-up of 2 workers is compared with the ideal min(2, free cores); on a shared machine the other
jobs' load is printed (load average), since it takes cores from the workers.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from evprep.prepare import ClusterOptions, discover, prepare
from evprep.synth.sample import write_sample


def make_raw(work: Path, dataset: str, n: int) -> Path:
    raw = work / "raw"
    write_sample(raw, preset="tiny", formats=(dataset,))
    d = raw / dataset
    for extra in sorted(d.glob("day*")):  # exactly n recordings, also when --work held more
        if int(extra.name[3:].split("_")[0].split(".")[0]) > n:
            shutil.rmtree(extra) if extra.is_dir() else extra.unlink()
    for k in range(2, n + 1):
        name = f"day{k}"
        if any(d.glob(f"{name}*")):  # kept from an earlier run (--work)
            continue
        if dataset == "robotcar":
            shutil.copytree(d / "day1", d / name)
        elif dataset == "mvsec":
            for part in ("data", "gt"):
                shutil.copy(d / f"day1_{part}.bag", d / f"{name}_{part}.bag")
        elif dataset == "ddd17":
            shutil.copy(d / "day1.hdf5", d / f"{name}.hdf5")
        else:
            for ext in ("parquet", "nmea"):
                shutil.copy(d / f"day1.{ext}", d / f"{name}.{ext}")
    return d


def sequential_loop(root: Path, dataset: str, out: Path) -> float:
    """The recipes' old loop: one ``evprep convert`` process per recording, one after another."""
    out.mkdir(parents=True)
    jobs = discover(dataset, root)
    t0 = time.perf_counter()
    for job in jobs:
        inputs = job.inputs
        args = {"robotcar": [inputs.get("traversal", "")],
                "mvsec": [inputs.get("data", ""), "--gt", inputs.get("gt", "")],
                "ddd17": [inputs.get("file", "")],
                "brisbane": ["--events", inputs.get("events", ""), "--nmea", inputs.get("nmea", "")]}[dataset]
        subprocess.run([sys.executable, "-m", "evprep", "convert", dataset, *args, "-o", str(out / f"{job.name}.h5"),
                        "-q"], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def run_prepare(root: Path, dataset: str, out: Path, workers: int) -> tuple[float, list[float], list[float]]:
    jobs = discover(dataset, root)
    t0 = time.perf_counter()
    summary = prepare(jobs, out, None, cluster=ClusterOptions(workers=workers), progress=False, dataset=dataset)
    total = time.perf_counter() - t0
    assert summary.ok and len(summary.converted) == len(jobs)
    print(f"  prepare, {workers} worker(s): {total:.2f} s in all = cluster start {summary.startup_s:.2f} s + "
          f"conversion phase {summary.wall_s:.2f} s (+ discovery, ledger, shutdown)")
    return summary.wall_s, [r.seconds for r in summary.converted], [r.cpu_seconds for r in summary.converted]


def images_per_traversal(root: Path) -> int:
    first = sorted(p for p in root.iterdir() if p.is_dir())[0]
    return sum(1 for _ in (first / "stereo" / "centre").glob("*.png"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recordings", type=int, default=8)
    ap.add_argument("--dataset", choices=["robotcar", "mvsec", "ddd17", "brisbane"], default="robotcar")
    ap.add_argument("--work", type=Path, help="Keep the raw files here (default: a temporary folder).")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-prepare-"))
    root = make_raw(work, args.dataset, args.recordings)
    cores = len(os.sched_getaffinity(0))
    print(f"== evprep prepare: {args.recordings} {args.dataset} recordings (tiny sample), {cores} cores, "
          f"load average {os.getloadavg()[0]:.1f} at the start ==")
    n = args.recordings
    for d in ("seq", "w1", "w2"):
        shutil.rmtree(work / d, ignore_errors=True)
    seq_s = sequential_loop(root, args.dataset, work / "seq")
    print(f"  baseline, {n} sequential `evprep convert` processes: {seq_s:.2f} s ({seq_s / n:.2f} s per recording)")
    wall1, tasks1, cpu1 = run_prepare(root, args.dataset, work / "w1", 1)
    wall2, tasks2, _ = run_prepare(root, args.dataset, work / "w2", 2)
    task_sum = sum(tasks1)
    overhead = (wall1 - task_sum) / n
    print(f"  per task (1 worker): conversion inside the worker {task_sum / n:.3f} s, wall {wall1 / n:.3f} s, "
          f"Dask overhead {overhead * 1e3:.1f} ms = {100 * overhead / (task_sum / n):.2f} % of the conversion")
    ideal = min(2, cores)
    print(f"  speed-up of 2 workers over 1 (conversion phase): {wall1 / wall2:.2f}× (ideal {ideal}×; tasks took "
          f"{sum(tasks2) / n:.3f} s each with 2 workers vs {task_sum / n:.3f} s with 1); over the baseline loop "
          f"{seq_s / wall2:.2f}×")
    print(f"  load average at the end {os.getloadavg()[0]:.1f}")
    if args.dataset == "robotcar":
        images = images_per_traversal(root)
        print(f"  RobotCar: {images} images (1280×960 Bayer → 346×260 events) per traversal, "
              f"{1e3 * task_sum / (n * images):.1f} ms wall and {1e3 * sum(cpu1) / (n * images):.1f} ms CPU per "
              "image in a task (1 worker; whole conversion, fixed costs included)")
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
