"""The conformance tests of specs/v2e-model.md §6, one test (or a few) per numbered item."""

from __future__ import annotations

import math

import h5py
import numpy as np
import pytest

from evprep.emulator import DvsEmulator, DvsParams, inverse_lin_log, lin_log, params_from_preset
from evprep.emulator.v2e_h5 import V2eH5Writer, v2e_time_us
from evprep.emulator.v2e_text import V2eTextWriter, read_v2e_text
from evprep.events import EventChunk

T0 = 1_416_316_812_000_000  # a RobotCar-era absolute time: the model must not depend on t starting at 0


def ideal(**overrides: float) -> DvsParams:
    """No mismatch, no noise, unlimited bandwidth, no refractory period."""
    base = {"sigma_thres": 0.0, "cutoff_hz": 0.0, "leak_rate_hz": 0.0, "shot_noise_rate_hz": 0.0,
            "refractory_period_s": 0.0, "leak_jitter_fraction": 0.0, "noise_rate_cov_decades": 0.0}
    return DvsParams(**{**base, **overrides})


def uniform(value: float, shape: tuple[int, int] = (4, 5)) -> np.ndarray:
    return np.full(shape, value, np.float32)


# -- 1. lin_log --------------------------------------------------------------------------------------
def test_lin_log_values_and_continuity() -> None:
    assert lin_log(0.0) == 0.0
    assert lin_log(20.0) == np.float32(math.log(20))
    assert lin_log(255.0) == pytest.approx(5.541263, abs=1e-6)
    assert lin_log(10.0) == pytest.approx(10 * math.log(20) / 20, abs=1e-7)  # linear part, slope 0.149787
    below, above = lin_log(np.array([20 - 1e-6, 20 + 1e-6]))
    assert abs(float(above) - float(below)) < 1e-6  # continuous at 20 DN


def test_lin_log_rounding_makes_threshold_round_trips_exact() -> None:
    dn = np.linspace(0, 255, 2001)
    levels = np.round(np.where(dn <= 20, dn * math.log(20) / 20, np.log(np.maximum(dn, 20))) * 1e8) / 1e8
    for theta in (0.2, 0.17, 0.3333):
        back = np.round((levels + theta - theta) * 1e8) / 1e8
        assert np.array_equal(back, levels)
    # Our float32 result is the 8-decimal value cast to float32.
    assert np.array_equal(lin_log(dn), levels.astype(np.float32))


def test_inverse_lin_log() -> None:
    dn = np.array([0.0, 5.0, 20.0, 21.0, 100.0, 255.0])
    assert np.allclose(inverse_lin_log(lin_log(dn)), dn, rtol=1e-5, atol=1e-4)


# -- 2. step: counts, the global sub-step grid, the residual ------------------------------------------
def test_step_counts_and_global_substep_times() -> None:
    em = DvsEmulator(ideal(), 5, 4, seed=0)
    before = uniform(50.0)
    after = before.copy()
    after[0, 0] = 200.0  # ΔL = ln 4 = 1.386 → 6 ON events at θ = 0.2
    after[1, 2] = 100.0  # ΔL = ln 2 = 0.693 → 3 ON events
    after[3, 4] = 25.0  # ΔL = −0.693 → 3 OFF events
    em.step(before, T0)
    dt = 30_000
    chunk = em.step(after, T0 + dt)
    m_max = 6
    grid = [T0 + (m * dt) // m_max for m in range(1, m_max + 1)]

    def times(x: int, y: int, p: int) -> list[int]:
        sel = (chunk.x == x) & (chunk.y == y) & (chunk.p == p)
        return sorted(chunk.t[sel].tolist())

    assert len(chunk) == 12
    assert times(0, 0, 1) == grid  # n = ⌊ln4/0.2⌋ = 6 at t0 + m·Δt/M, the last exactly at t1
    assert times(2, 1, 1) == grid[:3]  # the first three sub-steps of the global grid, not spread over Δt
    assert times(4, 3, 0) == grid[:3]
    assert grid[-1] == T0 + dt


def test_single_event_per_frame_is_at_the_frame_time() -> None:
    em = DvsEmulator(ideal(), 5, 4)
    em.step(uniform(100.0), T0)
    frame = uniform(100.0)
    frame[2, 2] = 130.0  # ΔL = 0.262 → 1 event, M = 1 → at t_k
    chunk = em.step(frame, T0 + 1000)
    assert chunk.t.tolist() == [T0 + 1000]


def test_residual_carries_over_so_a_slow_ramp_fires() -> None:
    em = DvsEmulator(ideal(), 5, 4)
    em.step(uniform(100.0), T0)
    fired = []
    for k in range(1, 21):
        chunk = em.step(uniform(100.0 * math.exp(0.045 * k)), T0 + k * 1000)  # 0.045 ln per frame < θ
        fired.append(len(chunk) // 20)
    assert sum(fired) == 4  # ⌊20·0.045/0.2⌋ = 4 per pixel
    assert fired.index(1) == 4  # the first at frame 5 (0.225 ≥ 0.2), never before
    assert np.allclose(em.memorised_brightness, lin_log(100.0) + 4 * np.float32(0.2), atol=1e-5)


# -- 3. moving dot there and back ----------------------------------------------------------------------
def test_dot_there_and_back_gives_balanced_on_and_off() -> None:
    width, height = 40, 12
    em = DvsEmulator(ideal(), width, height)
    yy, xx = np.mgrid[0:height, 0:width]
    positions = [*np.linspace(5, 34, 60), *np.linspace(34, 5, 60)]
    on = np.zeros((height, width), int)
    off = np.zeros((height, width), int)
    for k, cx in enumerate(positions):
        frame = 30 + 200 * np.exp(-((xx - cx) ** 2 + (yy - 6.0) ** 2) / 8.0)
        chunk = em.step(frame.astype(np.float32), T0 + k * 2000)
        np.add.at(on, (chunk.y[chunk.p == 1], chunk.x[chunk.p == 1]), 1)
        np.add.at(off, (chunk.y[chunk.p == 0], chunk.x[chunk.p == 0]), 1)
    assert on.sum() > 500
    assert np.abs(on - off).max() <= 1  # per pixel; ±1 for float32 drift of the memorised brightness
    assert np.count_nonzero(on) > 200


# -- 4. static scene with leak -----------------------------------------------------------------------
def test_leak_rate_on_a_static_scene() -> None:
    rate, cov = 5.0, 0.1
    params = ideal(sigma_thres=0.03, leak_rate_hz=rate, leak_jitter_fraction=0.1, noise_rate_cov_decades=cov)
    em = DvsEmulator(params, 64, 64, seed=4)
    frame = uniform(100.0, (64, 64))
    n_on = n_off = 0
    frames = 2000
    dt_us = 10_000  # 20 s
    for k in range(frames + 1):
        chunk = em.step(frame, T0 + k * dt_us)
        n_on += int((chunk.p == 1).sum())
        n_off += int((chunk.p == 0).sum())
    duration = frames * dt_us / 1e6
    # Each pixel fires ⌊T·r_i⌋ times: about T·r_i − 1/2 on average.
    measured = (n_on / 64**2 + 0.5) / duration
    expected = rate * math.exp((cov * math.log(10)) ** 2 / 2)  # R·E[m] ≈ 1.027 R
    assert n_off == 0
    assert measured == pytest.approx(expected, rel=0.01)
    assert abs(measured - rate) > 0.015 * rate  # the log-normal spread is really there


# -- 5. shot noise -----------------------------------------------------------------------------------
@pytest.mark.parametrize(("rate_hz", "dn"), [(10.0, 50.0), (300.0, 200.0)])  # sparse and dense drawing
def test_shot_noise_rate_polarity_and_reset(rate_hz: float, dn: float) -> None:
    params = ideal(sigma_thres=0.03, shot_noise_rate_hz=rate_hz)
    size = (64, 64)
    em = DvsEmulator(params, *size, seed=5)
    frame = uniform(dn, size)
    dt_us = 1000
    frames = 600
    chunks = [em.step(frame, T0 + k * dt_us) for k in range(frames + 1)]
    events = EventChunk.concatenate(chunks)
    theta_on, theta_off = em.thresholds
    rho = (0.2 / theta_on.astype(np.float64) + 0.2 / theta_off.astype(np.float64)) / 2
    expected_rate = rate_hz * (1 - 0.75 * (dn + 20) / 275) * float(rho.mean())
    measured_rate = len(events) / (size[0] * size[1]) / (frames * dt_us / 1e6)
    assert measured_rate == pytest.approx(expected_rate, rel=0.04)
    n_on = int((events.p == 1).sum())
    assert n_on / len(events) == pytest.approx(0.5, abs=0.03)
    for k, chunk in enumerate(chunks[1:], start=1):
        assert np.all(chunk.t == T0 + k * dt_us)  # stamped at the frame time
        keys = chunk.y.astype(np.int64) * 64 + chunk.x
        assert len(np.unique(keys)) == len(keys)  # at most one per pixel per frame
    assert em.stats.shot_on_events + em.stats.shot_off_events == len(events)


def test_shot_noise_resets_the_reference_to_the_photoreceptor() -> None:
    params = ideal(shot_noise_rate_hz=400.0)
    em = DvsEmulator(params, 32, 32, seed=6)
    em.step(uniform(100.0, (32, 32)), T0)
    # Leave a sub-threshold residual everywhere, then look at the pixels that got a noise event.
    chunk = em.step(uniform(110.0, (32, 32)), T0 + 1000)  # ΔL = 0.095 < θ: no signal events
    assert len(chunk) > 0
    hit = np.zeros((32, 32), bool)
    hit[chunk.y, chunk.x] = True
    b, p = em.memorised_brightness, em.photoreceptor
    assert np.array_equal(b[hit], p[hit])
    assert np.allclose(b[~hit], lin_log(100.0))


def test_shot_noise_decreases_with_brightness() -> None:
    rates = []
    for dn in (0.0, 255.0):
        em = DvsEmulator(ideal(shot_noise_rate_hz=200.0), 64, 64, seed=7)
        frame = uniform(dn, (64, 64))
        rates.append(sum(len(em.step(frame, T0 + k * 1000)) for k in range(301)))
    # 1 − 0.75·a: 0.945 at DN 0 and 0.25 at DN 255.
    assert rates[1] / rates[0] == pytest.approx(0.25 / (1 - 0.75 * 20 / 275), rel=0.08)


# -- 6. refractory period ----------------------------------------------------------------------------
def test_refractory_keeps_every_qth_substep_and_defers_the_rest() -> None:
    em = DvsEmulator(ideal(refractory_period_s=0.0003), 5, 4)
    base = uniform(50.0)
    em.step(base, T0)
    bright = base.copy()
    bright[1, 1] = 50.0 * math.exp(8.5 * 0.2)  # 8 crossings
    first = em.step(bright, T0 + 1000)
    # M = 8, s = 125 µs, R/s = 2.4 → every ⌊2.4⌋+1 = 3rd sub-step: m = 1, 4, 7.
    assert first.t.tolist() == [T0 + 125, T0 + 500, T0 + 875]
    # The 5 suppressed crossings stay in D: M = 5, s = 200 µs, R/s = 1.5 → every 2nd: m = 1, 3, 5.
    second = em.step(bright, T0 + 2000)
    assert second.t.tolist() == [T0 + 1200, T0 + 1600, T0 + 2000]
    # 2 left: s = 500 µs > R, so the refractory rule is not applied.
    third = em.step(bright, T0 + 3000)
    assert third.t.tolist() == [T0 + 2500, T0 + 3000]
    assert len(em.step(bright, T0 + 4000)) == 0
    assert em.stats.refractory_suppressed == 5 + 2


def test_refractory_is_strict_and_shared_by_both_polarities() -> None:
    em = DvsEmulator(ideal(refractory_period_s=0.0005), 5, 4)
    base = uniform(100.0)
    em.step(base, T0)
    up = base.copy()
    up[0, 0] = 100.0 * math.exp(0.25)
    assert em.step(up, T0 + 1000).t.tolist() == [T0 + 1000]
    down = base.copy()
    down[0, 0] = 100.0 * math.exp(-0.2)  # an OFF crossing 400 µs later: inside R = 500 µs
    assert len(em.step(down, T0 + 1400)) == 0
    assert em.step(down, T0 + 1501).p.tolist() == [0]  # 501 µs after the ON event: kept


# -- 7. photoreceptor low-pass -----------------------------------------------------------------------
@pytest.mark.parametrize("dn_new", [10.0, 120.0, 255.0])
def test_lowpass_step_response_follows_the_intensity_dependent_rate(dn_new: float) -> None:
    cutoff = 50.0
    em = DvsEmulator(ideal(cutoff_hz=cutoff, pos_thres=100.0, neg_thres=100.0), 5, 4)  # thresholds: no events
    em.step(uniform(60.0), T0)
    dt_s = 0.0005
    eps = min(1.0, 2 * math.pi * cutoff * (dn_new + 20) / 275 * dt_s)
    start, target = float(lin_log(60.0)), float(lin_log(dn_new))
    for k in range(1, 31):
        em.step(uniform(dn_new), T0 + round(k * dt_s * 1e6))
        expected = target + (start - target) * (1 - eps) ** k
        assert float(em.photoreceptor[0, 0]) == pytest.approx(expected, abs=2e-5)


def test_lowpass_epsilon_is_clamped_to_one() -> None:
    em = DvsEmulator(ideal(cutoff_hz=300.0, pos_thres=100.0, neg_thres=100.0), 5, 4)
    em.step(uniform(60.0), T0)
    em.step(uniform(200.0), T0 + 100_000)  # a·Δt/τ ≈ 180: no filtering at all
    assert np.array_equal(em.photoreceptor, np.full((4, 5), lin_log(200.0)))
    assert em.stats.frames_lowpass_eps_over_0_3 == 1


def test_events_lag_more_in_the_dark() -> None:
    def first_event_time(dn_from: float) -> int:
        em = DvsEmulator(ideal(cutoff_hz=20.0), 5, 4)
        em.step(uniform(dn_from), T0)
        for k in range(1, 400):
            chunk = em.step(uniform(dn_from * 2), T0 + k * 500)  # the same ln 2 step
            if len(chunk):
                return int(chunk.t[0]) - T0
        raise AssertionError("no event")

    dark, bright = first_event_time(30.0), first_event_time(120.0)
    assert dark > 1.8 * bright  # effective cutoffs 20·(60+20)/275 vs 20·(240+20)/275 Hz


# -- 8. ordering -------------------------------------------------------------------------------------
def moving_bar_frames(width: int = 48, height: int = 16, n: int = 12) -> list[np.ndarray]:
    xx = np.arange(width)[None, :].repeat(height, 0)
    return [np.where(np.abs(xx - (8 + 2.5 * k)) < 4, 220.0, 25.0).astype(np.float32) for k in range(n)]


@pytest.mark.parametrize("cutoff_hz", [0.0, 5000.0])  # numpy, and the compiled kernels where numba is installed
def test_ordering_monotone_and_shot_noise_last(cutoff_hz: float) -> None:
    width, height = 48, 16
    params = ideal(shot_noise_rate_hz=300.0, cutoff_hz=cutoff_hz)
    em = DvsEmulator(params, width, height, seed=1)
    frames = moving_bar_frames(width, height)
    for f in frames:
        f[:, 32:] = 80.0  # a static block: only shot noise can fire there
    shot_before = 0
    checked = 0
    for k, frame in enumerate(frames):
        chunk = em.step(frame, T0 + k * 1000)
        shot_now = em.stats.shot_on_events + em.stats.shot_off_events
        n_shot, shot_before = shot_now - shot_before, shot_now
        assert chunk.is_time_ordered()
        if k == 0:
            continue
        tail = chunk[len(chunk) - n_shot:]
        assert np.all(tail.t == T0 + k * 1000)  # stamped t_k
        assert np.all(np.diff(tail.p.astype(int)) <= 0)  # the ON block, then the OFF block
        for block in (tail[tail.p == 1], tail[tail.p == 0]):
            assert np.all(np.diff(block.y.astype(np.int64) * width + block.x) > 0)  # raster order, unshuffled
        static_all = int((chunk.x >= 32).sum())
        assert static_all == int((tail.x >= 32).sum())  # every event of the static block is in the tail
        checked += n_shot
    assert checked > 20


def test_signal_order_within_a_substep_is_random_but_the_set_is_fixed() -> None:
    width, height = 48, 16
    orders, sets = [], []
    for seed in (11, 12):
        em = DvsEmulator(ideal(), width, height, seed=seed)
        frames = moving_bar_frames(width, height)
        chunks = [em.step(f, T0 + k * 1000) for k, f in enumerate(frames)]
        chunk = chunks[4]
        key = (chunk.t - T0) * 10_000_000 + chunk.y.astype(np.int64) * 10_000 + chunk.x * 10 + chunk.p
        orders.append(key)
        sets.append(np.sort(key))
    assert np.array_equal(sets[0], sets[1])
    assert not np.array_equal(orders[0], orders[1])
    # Within one sub-step, not raster order.
    chunk_keys = orders[0]
    assert not np.all(np.diff(chunk_keys) >= 0)


def test_same_seed_same_events() -> None:
    params = DvsParams()  # the CLI defaults: mismatch, low-pass, leak, shot noise, refractory
    outs = []
    for _ in range(2):
        em = DvsEmulator(params, 48, 16, seed=3)
        outs.append(EventChunk.concatenate([em.step(f, T0 + k * 1000) for k, f in enumerate(moving_bar_frames())]))
    assert len(outs[0]) > 0
    for name in ("x", "y", "t", "p"):
        assert np.array_equal(getattr(outs[0], name), getattr(outs[1], name))


# -- 9. output formats -------------------------------------------------------------------------------
def test_v2e_hdf5_layout(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "dvs.h5"
    chunk = EventChunk.from_arrays([1, 2, 3], [4, 5, 6], [T0 + 0, T0 + 45_000, T0 + 16_777_217], [1, 0, 1])
    with V2eH5Writer(path, t_origin_us=T0) as writer:
        writer.add_events(chunk)
        writer.commit()
    with h5py.File(path, "r") as h5:
        ds = h5["events"]
        assert ds.dtype == np.uint32
        assert ds.shape == (3, 4)
        assert ds.maxshape == (None, 4)
        assert ds.compression == "gzip"
        rows = ds[:]
    assert rows[:, 1].tolist() == [1, 2, 3]
    assert rows[:, 2].tolist() == [4, 5, 6]
    assert rows[:, 3].tolist() == [1, 0, 1]
    # float32 seconds × 1e6: above 2^24 µs float32 has a step of 2 µs, so 16 777 217 µs cannot be stored.
    assert rows[:, 0].tolist() == [0, 45_000, 16_777_218]
    assert v2e_time_us(np.array([45_000]))[0] == 45_000


def test_v2e_text_layout(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "events.txt"
    chunk = EventChunk.from_arrays([1, 2], [4, 5], [T0 + 10, T0 + 45_000], [1, 0])
    with V2eTextWriter(path, t_origin_us=T0) as writer:
        writer.add_events(chunk)
        writer.commit()
    lines = path.read_text().splitlines()
    assert lines[0] == "#!events.txt"
    body = [line for line in lines if not line.startswith("#")]
    assert [line.split(" ")[1:] for line in body] == [["1", "4", "1"], ["2", "5", "0"]]
    assert float(body[1].split(" ")[0]) == pytest.approx(0.045, abs=1e-7)
    t, x, _y, p = read_v2e_text(path)
    assert x.tolist() == [1, 2] and p.tolist() == [1, 0]
    assert t[1] == pytest.approx(0.045, abs=1e-7)


def test_presets() -> None:
    clean, noisy = params_from_preset("clean"), params_from_preset("noisy")
    assert (clean.sigma_thres, clean.cutoff_hz, clean.leak_rate_hz, clean.shot_noise_rate_hz) == (0.02, 0, 0, 0)
    assert (noisy.sigma_thres, noisy.cutoff_hz, noisy.leak_rate_hz, noisy.shot_noise_rate_hz) == (0.05, 30, 0.1, 5.0)
    cli = DvsParams()
    assert (cli.cutoff_hz, cli.leak_rate_hz, cli.shot_noise_rate_hz, cli.refractory_period_s) == (
        300.0, 0.01, 0.001, 0.0005)
