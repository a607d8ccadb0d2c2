"""Benchmark of the DVS emulator and the RobotCar conversion (numbers for docs/emulator.md / the README).

1. Emulator throughput at 346×260, no interpolation, v2e's CLI-default noise model, one thread: the
   closed-form vectorised ``DvsEmulator`` against ``LoopDvsEmulator`` — the same model with v2e's Python loop
   over the sub-steps (full-frame masks, refractory test and a shuffle per sub-step) — on the same frames
   in the same run. Reports frames/s, events/s and the ratio; checks both give the same event set.
2. RobotCar conversion throughput: 1280×960 Bayer PNGs → demosaic → resize → emulator → recording file,
   in images/s, against decoding alone (PNG read + demosaic + resize) in the same run.

Run: ``.venv/bin/python pipelines/bench/bench_emulator.py`` (about two minutes on a shared 2-core machine;
``--quick`` for a smoke run).
"""

from __future__ import annotations

import os

# One core, as the issue asks: pin the math libraries before numpy/cv2 load.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from evprep.convert import convert  # noqa: E402
from evprep.emulator import DvsEmulator, DvsParams, default_params, prepare_frame  # noqa: E402
from evprep.emulator.reference import LoopDvsEmulator  # noqa: E402
from evprep.sources.robotcar import CAMERAS, RobotcarSource  # noqa: E402
from evprep.synth.robotcar_writer import street_scene, write_traversal  # noqa: E402

cv2.setNumThreads(1)
WIDTH, HEIGHT = 346, 260


def drive_frames(n: int, fps: float, speed_px: float) -> list[tuple[int, np.ndarray]]:
    """A street facade moving sideways at ``speed_px`` per frame (grey, 346×260), frame times at ``fps``."""
    # Rendered once at twice the sensor size and cropped: the motion is quantised to 0.5 px steps.
    wide = street_scene(WIDTH * 2 + int(2 * n * speed_px) + 2, HEIGHT * 2, 0.0, seed=1)[..., ::-1]
    frames = []
    for k in range(n):
        x0 = round(2 * k * speed_px)
        frames.append((round(k * 1e6 / fps), prepare_frame(wide[:, x0: x0 + WIDTH * 2], WIDTH, HEIGHT)))
    return frames


def run_emulator(cls: type[DvsEmulator], params: DvsParams, frames: list[tuple[int, np.ndarray]],
                 repeats: int) -> tuple[float, int, np.ndarray]:
    best = float("inf")
    n_events = 0
    keys = np.empty(0, np.int64)
    for _ in range(repeats):
        em = cls(params, WIDTH, HEIGHT, seed=1)
        parts = []
        started = time.perf_counter()
        for t, frame in frames:
            parts.append(em.step(frame, t))
        best = min(best, time.perf_counter() - started)
        n_events = sum(len(c) for c in parts)
        keys = np.sort(np.concatenate([c.t * 1_000_000 + c.y.astype(np.int64) * 1000 + c.x for c in parts]) * 2
                       + np.concatenate([c.p for c in parts]))
    return best, n_events, keys


def bench_emulator(n_frames: int, repeats: int) -> None:
    print(f"emulator: {WIDTH}x{HEIGHT}, no interpolation, v2e CLI defaults (σ 0.03, cutoff 300 Hz, leak 0.01 Hz, "
          "shot 0.001 Hz, refractory 0.5 ms), 1 thread")
    static = drive_frames(1, 1000.0, 0.0)[0][1]
    scenarios = [
        ("static scene, 1 kHz (noise only)", [(k * 1000, static) for k in range(n_frames)], default_params()),
        ("30 fps video, 4 px/frame", drive_frames(n_frames, 30.0, 4.0), default_params()),
        ("1 kHz upsampled, 0.3 px/frame", drive_frames(n_frames, 1000.0, 0.3), default_params()),
        ("30 fps, noisy preset", drive_frames(n_frames, 30.0, 4.0),
         default_params().with_overrides(sigma_thres=0.05, cutoff_hz=30.0, leak_rate_hz=0.1,
                                         shot_noise_rate_hz=5.0, refractory_period_s=0.0)),
    ]
    header = (f"{'scenario':33s} {'impl':22s} {'frames/s':>9s} {'Mevents/s':>9s} {'events/frame':>12s} "
              f"{'ratio':>6s}")
    print(header)
    print("-" * len(header))
    for name, frames, params in scenarios:
        t_fast, n_fast, k_fast = run_emulator(DvsEmulator, params, frames, repeats)
        t_loop, n_loop, k_loop = run_emulator(LoopDvsEmulator, params, frames, repeats)
        same = "same events" if np.array_equal(k_fast, k_loop) else "EVENTS DIFFER"
        for impl, t, n in (("vectorised (evprep)", t_fast, n_fast), ("per-sub-step loop", t_loop, n_loop)):
            ratio = t_loop / t if impl.startswith("vectorised") else 1.0
            print(f"{name:33s} {impl:22s} {len(frames) / t:9.0f} {n / t / 1e6:9.2f} {n / len(frames):12,.0f} "
                  f"{ratio:5.1f}x")
        print(f"{'':33s} ({same})")
    esim_frames = drive_frames(n_frames, 30.0, 4.0)
    t_esim, n_esim, _ = run_emulator(DvsEmulator, default_params().with_overrides(timing="esim"), esim_frames,
                                     repeats)
    print(f"{'30 fps video, 4 px/frame':33s} {'vectorised, --esim':22s} {len(esim_frames) / t_esim:9.0f} "
          f"{n_esim / t_esim / 1e6:9.2f} {n_esim / len(esim_frames):12,.0f}")


def bench_robotcar(n_images: int) -> None:
    print(f"\nrobotcar convert: {n_images} Bayer GBRG PNGs 1280x960 → 346x260 events (v2e CLI defaults), 1 thread")
    with tempfile.TemporaryDirectory() as tmp:
        trav = write_traversal(Path(tmp), n_images=n_images, speed_px_per_frame=24.0)
        pngs = sorted((trav / "stereo" / "centre").glob("*.png"))
        # Baseline: decoding alone (what any RobotCar reader has to do).
        started = time.perf_counter()
        for path in pngs:
            raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            prepare_frame(cv2.cvtColor(raw, CAMERAS["stereo/centre"].bayer_to_bgr), WIDTH, HEIGHT)
        t_decode = time.perf_counter() - started
        source = RobotcarSource(trav)
        started = time.perf_counter()
        summary = convert(source, Path(tmp) / "rc.h5", progress=False)
        t_convert = time.perf_counter() - started
        source.close()
    print(f"{'decode only (PNG + demosaic + resize)':45s} {n_images / t_decode:8.1f} images/s")
    print(f"{'convert robotcar (decode + emulate + write)':45s} {n_images / t_convert:8.1f} images/s "
          f"({summary.events:,} events, {summary.events / t_convert / 1e6:.2f} M events/s)")
    print(f"{'ratio convert / decode time':45s} {t_convert / t_decode:8.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200, help="Frames per emulator scenario.")
    parser.add_argument("--images", type=int, default=24, help="RobotCar images.")
    parser.add_argument("--repeats", type=int, default=2, help="Best of this many runs per emulator measurement.")
    parser.add_argument("--quick", action="store_true", help="A smoke run (30 frames, 6 images, 1 repeat).")
    args = parser.parse_args()
    if args.quick:
        args.frames, args.images, args.repeats = 30, 6, 1
    bench_emulator(args.frames, args.repeats)
    bench_robotcar(args.images)


if __name__ == "__main__":
    main()
