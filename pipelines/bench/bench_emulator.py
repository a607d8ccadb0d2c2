"""Benchmark of the DVS emulator and the RobotCar conversion (numbers for docs/emulator.md / the README).

1. Emulator throughput at 346×260, no interpolation, one thread: the closed-form ``DvsEmulator`` (with the
   numba kernels when numba is installed, and with numpy alone) against ``LoopDvsEmulator`` — the same model
   written as v2e computes it (full-frame float64 arithmetic, a Python loop over the sub-steps with
   full-frame masks, refractory test and a shuffle per sub-step) — on the same frames in the same run.
   Scenarios: v2e's CLI defaults (static, 30 fps video, 1 kHz, the noisy preset) and the noise-free model
   with the 300 Hz low-pass (a photo panned at 300 fps; a dim photo flickering at 300 fps). Reports
   frames/s, events/s, the ratio to the loop and checks that all give the same event set. Times are the
   process's CPU time (best of ``--repeats``), which a machine shared with other jobs disturbs less than
   wall time; the compiled kernels are compiled (or loaded from numba's cache) before timing.

   v2e itself is not installed here. Issue 17 measured the real v2e (CPU, one thread) at 3.8× the time of
   this emulator as of commit 1e7956a on 30 fps video; that version ran ``LOOP_PER_OLD`` × faster than
   today's loop baseline on the 30 fps scenario (measured in alternating runs, see docs/emulator.md). So
   v2e's time ≈ (3.8 / LOOP_PER_OLD) × the loop's time, and the "≈ v2e" column is ratio × that factor.
2. RobotCar conversion throughput: 1280×960 Bayer PNGs → demosaic → resize → emulator → recording file,
   in images/s, against decoding alone (PNG read + demosaic + resize) in the same run.

Run: ``.venv/bin/python pipelines/bench/bench_emulator.py`` (a few minutes on a shared 2-core machine;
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
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from evprep.convert import convert  # noqa: E402
from evprep.emulator import DvsEmulator, DvsParams, default_params, kernels, prepare_frame  # noqa: E402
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


#: v2e (real, CPU, one thread) took 3.8× the time of the emulator of commit 1e7956a on 30 fps video (issue 17) ...
V2E_PER_OLD = 3.8
#: ... and that emulator ran this many times faster than today's loop baseline on the 30 fps scenario (median of
#: six alternating runs of bench_emulator_calibration.py: 1.90, 2.12, 2.10, 2.34, 2.16, 1.91).
LOOP_PER_OLD = 2.1
V2E_PER_LOOP = V2E_PER_OLD / LOOP_PER_OLD


def run_emulator(make: Callable[[], DvsEmulator], frames: list[tuple[int, np.ndarray]],
                 repeats: int) -> tuple[float, int, np.ndarray]:
    """Best CPU time over ``repeats`` fresh runs, the event count and the sorted event keys."""
    warm = make()  # compiles (or loads) the numba kernels outside the timing
    for t, frame in frames[:3]:
        warm.step(frame, t)
    best = float("inf")
    n_events = 0
    keys = np.empty(0, np.int64)
    for _ in range(repeats):
        em = make()
        parts = []
        started = time.process_time()
        for t, frame in frames:
            parts.append(em.step(frame, t))
        best = min(best, time.process_time() - started)
        n_events = sum(len(c) for c in parts)
        keys = np.sort(np.concatenate([c.t * 1_000_000 + c.y.astype(np.int64) * 1000 + c.x for c in parts]) * 2
                       + np.concatenate([c.p for c in parts]))
    return best, n_events, keys


def dim_flicker_frames(n: int) -> list[tuple[int, np.ndarray]]:
    """A dim street photo (DN ≈ 4–40) whose light flickers ×1.5 at 5 Hz, sampled at 300 fps."""
    photo = drive_frames(1, 300.0, 0.0)[0][1].astype(np.float32) * 0.15 + 4.0
    dark = np.clip(np.round(photo), 0, 255).astype(np.uint8)
    bright = np.clip(np.round(photo * 1.5), 0, 255).astype(np.uint8)
    return [(round(k * 1e6 / 300.0), dark if (k // 30) % 2 == 0 else bright) for k in range(n)]


def scenarios(n_frames: int) -> list[tuple[str, list[tuple[int, np.ndarray]], DvsParams]]:
    static = drive_frames(1, 1000.0, 0.0)[0][1]
    noise_free = default_params().with_overrides(sigma_thres=0.0, leak_rate_hz=0.0, shot_noise_rate_hz=0.0,
                                                 refractory_period_s=0.0)
    return [
        ("static scene, 1 kHz (noise only)", [(k * 1000, static) for k in range(n_frames)], default_params()),
        ("30 fps video, 4 px/frame", drive_frames(n_frames, 30.0, 4.0), default_params()),
        ("1 kHz upsampled, 0.3 px/frame", drive_frames(n_frames, 1000.0, 0.3), default_params()),
        ("30 fps, noisy preset", drive_frames(n_frames, 30.0, 4.0),
         default_params().with_overrides(sigma_thres=0.05, cutoff_hz=30.0, leak_rate_hz=0.1,
                                         shot_noise_rate_hz=5.0, refractory_period_s=0.0)),
        ("noise-free, photo panned 300 fps", drive_frames(2 * n_frames, 300.0, 1.0), noise_free),
        ("noise-free, dim flicker 300 fps", dim_flicker_frames(2 * n_frames), noise_free),
    ]


def bench_emulator(n_frames: int, repeats: int) -> None:
    print(f"emulator: {WIDTH}x{HEIGHT}, no interpolation, 1 thread, CPU time (best of {repeats}); CLI defaults = "
          "σ 0.03, cutoff 300 Hz, leak 0.01 Hz, shot 0.001 Hz, refractory 0.5 ms; noise-free = σ 0, no leak, "
          "no shot noise, no refractory, cutoff 300 Hz")
    impls: list[tuple[str, Callable[[DvsParams], Callable[[], DvsEmulator]]]] = [
        ("per-sub-step loop", lambda params: lambda: LoopDvsEmulator(params, WIDTH, HEIGHT, seed=1)),
        ("vectorised, numpy", lambda params: lambda: DvsEmulator(params, WIDTH, HEIGHT, seed=1, backend="numpy")),
    ]
    if kernels.HAVE_NUMBA:
        impls.append(("vectorised, numba", lambda params: lambda: DvsEmulator(params, WIDTH, HEIGHT, seed=1,
                                                                           backend="numba")))
    header = (f"{'scenario':33s} {'impl':20s} {'frames/s':>9s} {'Mevents/s':>9s} {'events/frame':>12s} "
              f"{'vs loop':>7s} {'≈ vs v2e':>8s}")
    print(header)
    print("-" * len(header))
    for name, frames, params in scenarios(n_frames):
        results = [(impl, *run_emulator(make(params), frames, repeats)) for impl, make in impls]
        t_loop = results[0][1]
        for impl, t, n, _keys in results:
            ratio = t_loop / t
            print(f"{name:33s} {impl:20s} {len(frames) / t:9.0f} {n / t / 1e6:9.2f} {n / len(frames):12,.0f} "
                  f"{ratio:6.1f}x {ratio * V2E_PER_LOOP:7.1f}x")
        same = all(np.array_equal(results[0][3], keys) for *_, keys in results[1:])
        print(f"{'':33s} ({'same events' if same else 'EVENTS DIFFER'})")
    esim_frames = drive_frames(n_frames, 30.0, 4.0)
    t_esim, n_esim, _ = run_emulator(
        lambda: DvsEmulator(default_params().with_overrides(timing="esim"), WIDTH, HEIGHT, seed=1), esim_frames,
        repeats)
    print(f"{'30 fps video, 4 px/frame':33s} {'vectorised, --esim':20s} {len(esim_frames) / t_esim:9.0f} "
          f"{n_esim / t_esim / 1e6:9.2f} {n_esim / len(esim_frames):12,.0f}")
    print(f"(≈ vs v2e = vs loop × {V2E_PER_LOOP:.2f}: v2e took {V2E_PER_OLD}× the time of the emulator of commit "
          f"1e7956a (issue 17), which ran {LOOP_PER_OLD}× faster than this loop on 30 fps video)")


def bench_robotcar(n_images: int) -> None:
    print(f"\nrobotcar convert: {n_images} Bayer GBRG PNGs 1280x960 → 346x260 events (v2e CLI defaults), 1 thread")
    with tempfile.TemporaryDirectory() as tmp:
        trav = write_traversal(Path(tmp), n_images=n_images, speed_px_per_frame=24.0)
        pngs = sorted((trav / "stereo" / "centre").glob("*.png"))
        # Baseline: decoding alone (what any RobotCar reader has to do).
        started = time.process_time()
        for path in pngs:
            raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            prepare_frame(cv2.cvtColor(raw, CAMERAS["stereo/centre"].bayer_to_bgr), WIDTH, HEIGHT)
        t_decode = time.process_time() - started
        source = RobotcarSource(trav)
        started = time.process_time()
        summary = convert(source, Path(tmp) / "rc.h5", progress=False)
        t_convert = time.process_time() - started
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
