"""The vectorised model against the per-sub-step reference, ESIM timing, moving-edge statistics, interpolation."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from evprep.emulator import (
    DvsEmulator,
    DvsParams,
    Emulation,
    InterpolationConfig,
    Interpolator,
    default_params,
    emulate,
    kernels,
    lin_log,
    params_from_preset,
    prepare_frame,
)
from evprep.emulator.reference import LoopDvsEmulator
from evprep.errors import ConfigError
from evprep.events import EventChunk

T0 = 1_700_000_000_000_000


def texture_frames(n: int, width: int = 96, height: int = 48, speed: float = 3.0, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    cols = width + int(n * speed) + 8
    blocks = rng.random((height // 4 + 1, cols // 4 + 1)) * 240 + 8  # 4-px blocks: strong edges, M up to ~15
    wide = cv2.GaussianBlur(np.kron(blocks, np.ones((4, 4)))[:height, :cols].astype(np.float32), (0, 0), 0.8)
    return [wide[:, int(k * speed): int(k * speed) + width].astype(np.uint8) for k in range(n)]


def sorted_keys(chunk: EventChunk) -> np.ndarray:
    return np.sort((chunk.t - T0) * 100_000_000 + chunk.y.astype(np.int64) * 100_000 + chunk.x.astype(np.int64) * 10
                   + chunk.p)


@pytest.mark.parametrize("params", [
    default_params(),
    default_params().with_overrides(refractory_period_s=0.002, leak_rate_hz=2.0, shot_noise_rate_hz=0.0),
    params_from_preset("noisy", refractory_period_s=0.0007),
    DvsParams(sigma_thres=0.0, cutoff_hz=0.0, refractory_period_s=0.0),
], ids=["cli-defaults", "long-refractory", "noisy", "ideal"])
@pytest.mark.parametrize("backend", [
    "numpy", pytest.param("numba", marks=pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="no numba"))])
def test_closed_form_matches_the_per_substep_loop(params: DvsParams, backend: str) -> None:
    frames = texture_frames(25, speed=4.0)
    fast = DvsEmulator(params, 96, 48, seed=9, backend=backend)
    loop = LoopDvsEmulator(params, 96, 48, seed=9)
    total = 0
    for k, frame in enumerate(frames):
        t = T0 + k * 3000
        a, b = fast.step(frame, t), loop.step(frame, t)
        assert np.array_equal(sorted_keys(a), sorted_keys(b)), f"frame {k}"
        assert np.array_equal(fast.memorised_brightness, loop.memorised_brightness), f"frame {k}"
        total += len(a)
    assert total > 1000
    assert fast.stats == loop.stats
    assert fast.stats.max_substeps > 3


def test_moving_edge_counts_match_the_analytic_expectation() -> None:
    width, height = 60, 10
    dark, bright = 30.0, 180.0
    em = DvsEmulator(DvsParams(sigma_thres=0.0, cutoff_hz=0.0, leak_rate_hz=0.0, shot_noise_rate_hz=0.0,
                               refractory_period_s=0.0), width, height)
    xx = np.arange(width)[None, :].repeat(height, 0)
    on = off = 0
    for k in range(41):  # a bright half-plane advancing 1 px per frame over 40 columns
        edge = 10 + k
        frame = np.where(xx < edge, bright, dark).astype(np.float32)
        chunk = em.step(frame, T0 + k * 1000)
        on += int((chunk.p == 1).sum())
        off += int((chunk.p == 0).sum())
    per_pixel = math.floor((math.log(bright) - math.log(dark)) / 0.2)  # ln 6 / 0.2 → 8
    assert on == 40 * height * per_pixel
    assert off == 0
    # And back: the same number of OFF events (up to one per pixel of float32 drift).
    for k in range(41):
        edge = 50 - k
        frame = np.where(xx < edge, bright, dark).astype(np.float32)
        chunk = em.step(frame, T0 + (41 + k) * 1000)
        off += int((chunk.p == 0).sum())
    assert 40 * height * (per_pixel - 1) <= off <= 40 * height * per_pixel


def test_esim_timing_gives_each_crossing_its_interpolated_time() -> None:
    params = DvsParams(sigma_thres=0.0, cutoff_hz=0.0, leak_rate_hz=0.0, shot_noise_rate_hz=0.0,
                       refractory_period_s=0.0, timing="esim")
    em = DvsEmulator(params, 3, 1)
    base = np.full((1, 3), 50.0, np.float32)
    em.step(base, T0)
    frame = base.copy()
    # Not exactly 1.0 and 0.5: ⌊1.0/0.2⌋ is 4 or 5 by a float32 rounding (floor division, as v2e counts).
    frame[0, 0] = 50.0 * math.exp(1.01)  # 5 crossings at 0.2/1.01, 0.4/1.01, …, 1.0/1.01 of the interval
    frame[0, 1] = 50.0 * math.exp(0.51)  # 2 crossings at 0.2/0.51 and 0.4/0.51
    chunk = em.step(frame, T0 + 10_000)
    t0 = sorted(chunk.t[chunk.x == 0].tolist())
    t1 = sorted(chunk.t[chunk.x == 1].tolist())
    assert [t - T0 for t in t0] == pytest.approx([j * 0.2 / 1.01 * 10_000 for j in range(1, 6)], abs=1)
    assert [t - T0 for t in t1] == pytest.approx([j * 0.2 / 0.51 * 10_000 for j in (1, 2)], abs=1)
    assert chunk.is_time_ordered()


def test_esim_refractory_and_counts_match_grid_totals_without_refractory() -> None:
    frames = texture_frames(20)
    base = dict(sigma_thres=0.03, cutoff_hz=0.0, leak_rate_hz=0.0, shot_noise_rate_hz=0.0, refractory_period_s=0.0)
    grid = DvsEmulator(DvsParams(**base), 96, 48, seed=2)
    esim = DvsEmulator(DvsParams(**base, timing="esim"), 96, 48, seed=2)
    for k, f in enumerate(frames):
        a, b = grid.step(f, T0 + k * 5000), esim.step(f, T0 + k * 5000)
        assert np.array_equal(np.sort(a.y.astype(int) * 1000 + a.x), np.sort(b.y.astype(int) * 1000 + b.x))
        assert b.is_time_ordered()
    # With a refractory period, no pixel fires twice within it.
    refr = DvsEmulator(DvsParams(**{**base, "refractory_period_s": 0.003}, timing="esim"), 96, 48, seed=2)
    events = EventChunk.concatenate([refr.step(f, T0 + k * 5000) for k, f in enumerate(frames)])
    key = events.y.astype(np.int64) * 96 + events.x
    order = np.lexsort((events.t, key))
    same = key[order][1:] == key[order][:-1]
    gaps = np.diff(events.t[order])[same]
    assert len(gaps) > 100
    assert gaps.min() >= 3000  # > R before flooring to integer µs
    assert refr.stats.refractory_suppressed > 0


def test_photoreceptor_noise_gives_balanced_noise_near_the_target_rate() -> None:
    target_hz = 10.0
    params = DvsParams(sigma_thres=0.03, cutoff_hz=100.0, leak_rate_hz=0.0, shot_noise_rate_hz=target_hz,
                       refractory_period_s=0.0, photoreceptor_noise=True)
    em = DvsEmulator(params, 32, 32, seed=1)
    frame = np.full((32, 32), 128, np.uint8)
    frames, dt_us = 3000, 200  # 5 kHz sampling, well inside the filter's band
    events = EventChunk.concatenate([em.step(frame, T0 + k * dt_us) for k in range(frames + 1)])
    rate = len(events) / 32**2 / (frames * dt_us / 1e6)
    assert em.stats.shot_on_events == 0  # it replaces shot noise
    assert 0.7 * target_hz < rate < 1.4 * target_hz  # v2e's empirical fit (measured ≈ 10.3 Hz here)
    assert (events.p == 1).mean() == pytest.approx(0.5, abs=0.03)


def test_step_rejects_bad_frames_and_times() -> None:
    em = DvsEmulator(default_params(), 10, 8)
    with pytest.raises(ValueError, match=r"frame must be \(8, 10\)"):
        em.step(np.zeros((10, 8), np.uint8), 0)
    em.step(np.zeros((8, 10), np.uint8), 100)
    with pytest.raises(ValueError, match="not after the previous frame"):
        em.step(np.zeros((8, 10), np.uint8), 100)
    with pytest.raises(ValueError, match="non-finite"):
        em.step(np.full((8, 10), np.nan, np.float32), 200)


def test_params_validation() -> None:
    with pytest.raises(ConfigError, match="pos_thres must be a positive"):
        DvsParams(pos_thres=0.0)
    with pytest.raises(ConfigError, match="cutoff_hz must be a finite number >= 0"):
        DvsParams(cutoff_hz=-1.0)
    with pytest.raises(ConfigError, match="photoreceptor noise needs"):
        DvsParams(photoreceptor_noise=True, shot_noise_rate_hz=0.0)
    with pytest.raises(ConfigError, match="unknown DVS preset 'foggy'"):
        params_from_preset("foggy")
    with pytest.raises(ConfigError, match="unknown DVS parameters: bogus"):
        default_params().with_overrides(bogus=1)
    with pytest.raises(ConfigError, match=r"^mode: expected one of none, linear, flow, got 'slomo'$"):
        InterpolationConfig(mode="slomo")


def test_uint8_and_float_frames_give_the_same_events() -> None:
    frames = texture_frames(8)
    a = EventChunk.concatenate(emulate(((T0 + k * 2000, f) for k, f in enumerate(frames)), seed=4))
    b = EventChunk.concatenate(emulate(((T0 + k * 2000, f.astype(np.float32)) for k, f in enumerate(frames)), seed=4))
    assert len(a) > 0
    assert np.array_equal(sorted_keys(a), sorted_keys(b))


def test_linear_interpolation_keeps_counts_and_refines_times() -> None:
    params = DvsParams(sigma_thres=0.0, cutoff_hz=0.0, leak_rate_hz=0.0, shot_noise_rate_hz=0.0,
                       refractory_period_s=0.0)
    frames = [(T0 + k * 10_000, f) for k, f in enumerate(texture_frames(6))]
    plain = Emulation(params, seed=1)
    none_events = EventChunk.concatenate(plain.run(frames))
    lin = Emulation(params, seed=1, interpolation=InterpolationConfig("linear", upsampling=10))
    lin_events = EventChunk.concatenate(lin.run(frames))
    assert lin.interpolator.stats.output_frames == 1 + 5 * 10
    assert abs(len(lin_events) - len(none_events)) <= 0.01 * len(none_events)


def test_linear_interpolation_replaces_the_global_grid_by_per_pixel_times() -> None:
    params = DvsParams(sigma_thres=0.0, cutoff_hz=0.0, leak_rate_hz=0.0, shot_noise_rate_hz=0.0,
                       refractory_period_s=0.0)
    a = np.full((1, 2), 50.0, np.float32)
    b = a.copy()
    b[0, 0] = 50.0 * math.exp(1.01)  # 5 crossings
    b[0, 1] = 50.0 * math.exp(0.51)  # 2 crossings, truly at 0.4 and 0.8 of the interval
    frames = [(T0, a), (T0 + 10_000, b)]
    none = EventChunk.concatenate(emulate(frames, params))
    lin = EventChunk.concatenate(emulate(frames, params, interpolation=InterpolationConfig("linear", upsampling=50)))
    # v2e's grid puts the slow pixel's events on the first sub-steps of the fast pixel (2 and 4 ms) ...
    assert sorted(none.t[none.x == 1] - T0) == [2000, 4000]
    # ... the log-linear cross-fade puts them where the log intensity crosses the levels.
    assert sorted(lin.t[lin.x == 1] - T0) == pytest.approx([4000, 8000], abs=200)
    assert sorted(lin.t[lin.x == 0] - T0) == pytest.approx([2000, 4000, 6000, 8000, 10_000], abs=200)


def test_linear_interpolated_frames_are_log_linear() -> None:
    a = np.full((2, 2), 20.0, np.float32)
    b = np.full((2, 2), 180.0, np.float32)
    out = list(Interpolator(InterpolationConfig("linear", upsampling=4)).run([(0, a), (4000, b)]))
    assert [t for t, _ in out] == [0, 1000, 2000, 3000, 4000]
    mid = out[2][1]
    assert float(lin_log(mid)[0, 0]) == pytest.approx((math.log(20) + math.log(180)) / 2, abs=1e-5)
    assert out[-1][1] is b


def test_flow_interpolation_moves_the_image_and_follows_v2es_rule() -> None:
    frames = texture_frames(5, width=96, height=64, speed=5.0)
    interp = Interpolator(InterpolationConfig("flow"))
    out = list(interp.run([(T0 + k * 10_000, f) for k, f in enumerate(frames)]))
    u = interp.stats.upsampling_by_batch[0]
    assert 5 <= u <= 10  # ⌈max |F|⌉ for 5 px per frame (classical flow maxima are noisy)
    assert len(out) == 1 + 4 * u
    times = [t for t, _ in out]
    assert times == sorted(set(times))
    # The middle frame of a pair is closer to the shifted image than to a cross-fade.
    mid = out[u // 2][1].astype(float)
    shifted = np.roll(frames[0].astype(float), -round(5.0 * (u // 2) / u), axis=1)
    fade = (frames[0].astype(float) + frames[1].astype(float)) / 2
    inner = np.s_[5:-5, 10:-10]
    assert np.abs(mid - shifted)[inner].mean() < np.abs(mid - fade)[inner].mean()


def test_flow_upsampling_is_capped_and_counted() -> None:
    frames = texture_frames(3, speed=12.0)
    interp = Interpolator(InterpolationConfig("flow", max_upsampling=4))
    out = list(interp.run([(T0 + k * 10_000, f) for k, f in enumerate(frames)]))
    assert interp.stats.pairs_upsampling_capped == 1
    assert len(out) == 1 + 2 * 4


def test_prepare_frame_resizes_before_grey_conversion() -> None:
    bgr = np.zeros((96, 128, 3), np.uint8)
    bgr[..., 2] = 200  # red
    grey = prepare_frame(bgr, 64, 48)
    assert grey.shape == (48, 64) and grey.dtype == np.uint8
    assert int(grey[0, 0]) == round(0.299 * 200)
    assert prepare_frame(np.full((48, 64), 7, np.uint8), 64, 48)[0, 0] == 7


def test_chunks_follow_the_event_contract() -> None:
    for timing in ("v2e", "esim"):
        em = DvsEmulator(default_params().with_overrides(timing=timing), 96, 48, seed=1)
        chunks = [em.step(f, T0 + k * 2000) for k, f in enumerate(texture_frames(6))]
        events = EventChunk.concatenate(chunks)
        assert len(events) > 0
        assert (events.x.dtype, events.y.dtype, events.t.dtype, events.p.dtype) == (
            np.dtype("<u2"), np.dtype("<u2"), np.dtype("<i8"), np.dtype("u1"))
        assert events.is_time_ordered()
        assert int(events.x.max()) < 96 and int(events.y.max()) < 48
        assert int(events.t.min()) > T0 and int(events.t.max()) <= T0 + 5 * 2000


def test_interpolation_never_repeats_a_time() -> None:
    a = np.full((16, 16), 20.0, np.float32)
    b = np.full((16, 16), 200.0, np.float32)
    for dt in (1, 5):
        for mode in ("linear", "flow"):
            frames = [(0, a.astype(np.uint8)), (dt, b.astype(np.uint8)), (2 * dt, a.astype(np.uint8))]
            out = list(Interpolator(InterpolationConfig(mode, upsampling=10)).run(frames))
            times = [t for t, _ in out]
            assert times == sorted(set(times)) and times[0] == 0 and times[-1] == 2 * dt
            assert dt in times
    with pytest.raises(ConfigError, match="optical flow failed on 4x4 frames"):
        list(Interpolator(InterpolationConfig("flow")).run([(0, a[:4, :4]), (10, b[:4, :4])]))


def test_v2e_writer_refuses_times_beyond_uint32(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from evprep.emulator.v2e_h5 import V2eH5Writer
    from evprep.errors import EvprepError

    path = tmp_path / "long.h5"
    with V2eH5Writer(path, t_origin_us=0) as writer, pytest.raises(EvprepError, match="does not fit v2e's uint32"):
        writer.add_events(EventChunk.from_arrays([0], [0], [2**32 + 5], [1]))
    assert not path.exists() and not list(tmp_path.glob("long.h5.partial*"))
