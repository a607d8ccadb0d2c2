"""The factor that expresses v2e's speed through the loop baseline (``LOOP_PER_OLD`` in bench_emulator.py).

Issue 17 timed the real v2e (CPU, one thread) against the emulator of commit 1e7956a: v2e took 3.8× its
time on 30 fps video. v2e is not installable here, so this script times that old emulator against today's
``LoopDvsEmulator`` on bench_emulator.py's 30 fps scenario, in alternating runs (separate processes: the old
code is extracted from git into a temporary folder), and prints each pair's ratio and the median.

Run: ``PYTHONPATH=. .venv/bin/python pipelines/bench/bench_emulator_calibration.py --pairs 3`` (from a git
checkout; about 2 min per pair on a shared 2-core machine).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tarfile  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

OLD_COMMIT = "1e7956a"
REPO = Path(__file__).resolve().parents[2]


def worker(root: str, which: str, n_frames: int, repeats: int) -> None:
    """Prints the frames/s (CPU time, best of ``repeats``) of one implementation found under ``root``."""
    sys.path[:0] = [root, str(Path(root) / "pipelines" / "bench")]
    import bench_emulator  # the frames of that checkout's benchmark (the same scene in both)

    import evprep
    from evprep.emulator import DvsEmulator, default_params
    from evprep.emulator.reference import LoopDvsEmulator

    assert evprep.__file__.startswith(root), evprep.__file__
    frames = bench_emulator.drive_frames(n_frames, 30.0, 4.0)
    cls = LoopDvsEmulator if which == "loop" else DvsEmulator
    best = float("inf")
    for _ in range(repeats):
        em = cls(default_params(), bench_emulator.WIDTH, bench_emulator.HEIGHT, seed=1)
        started = time.process_time()
        for t, frame in frames:
            em.step(frame, t)
        best = min(best, time.process_time() - started)
    print(len(frames) / best)


def run(root: Path, which: str, n_frames: int, repeats: int) -> float:
    out = subprocess.run([sys.executable, __file__, "--worker", str(root), which, str(n_frames), str(repeats)],
                         check=True, capture_output=True, text=True, cwd=root)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=3, help="Alternating (old emulator, loop) runs.")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker[0], args.worker[1], int(args.worker[2]), int(args.worker[3]))
        return
    with tempfile.TemporaryDirectory() as tmp:
        archive = Path(tmp) / "old.tar"
        subprocess.run(["git", "archive", "-o", str(archive), OLD_COMMIT, "evprep", "pipelines/bench"],
                       check=True, cwd=REPO)
        old = Path(tmp) / "old"
        with tarfile.open(archive) as tar:
            tar.extractall(old, filter="data")
        ratios = []
        for k in range(args.pairs):
            old_fps = run(old, "fast", args.frames, args.repeats)
            loop_fps = run(REPO, "loop", args.frames, args.repeats)
            ratios.append(old_fps / loop_fps)
            print(f"pair {k + 1}: emulator of {OLD_COMMIT} {old_fps:.1f} frames/s, today's loop {loop_fps:.1f} "
                  f"frames/s, ratio {ratios[-1]:.2f}")
    median = statistics.median(ratios)
    print(f"LOOP_PER_OLD = {median:.2f} (median of {len(ratios)}); v2e ≈ {3.8 / median:.2f} × the loop's time")


if __name__ == "__main__":
    main()
