"""v2e's numerics: float64 state with the low-pass on, floor-division counts, exact lin-log round trips.

The float32 references below show that each test can fail: they compute the same model with the state in
float32 (the emulator's numerics before issue 17) and give other counts.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from evprep.emulator import DvsEmulator, DvsParams, default_params, kernels, lin_log
from evprep.emulator.pixel import crossing_counts
from evprep.emulator.reference import LoopDvsEmulator

BACKENDS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="no numba"))]
NOISE_FREE = DvsParams(sigma_thres=0.0, cutoff_hz=300.0, leak_rate_hz=0.0, shot_noise_rate_hz=0.0,
                       refractory_period_s=0.0)


def dim_flicker(n: int = 450, width: int = 64, height: int = 48) -> list[np.ndarray]:
    """A dim photo-like texture (DN ≈ 12–22) flickering ×1.5 at 5 Hz, sampled at 300 fps (uint8)."""
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur((rng.random((height, width)) * 28 + 2).astype(np.float32), (0, 0), 1.5)
    dark = np.clip(np.round(texture), 0, 255).astype(np.uint8)
    bright = np.clip(np.round(texture * 1.5), 0, 255).astype(np.uint8)
    return [dark if (k // 30) % 2 == 0 else bright for k in range(n)]


def reference_count(frames: list[np.ndarray], dt_us: int, dtype: type) -> int:
    """The noise-free model (σ = 0, 300 Hz) written out with the state, ε and the threshold in ``dtype``."""
    tau = 1.0 / (2.0 * math.pi * 300.0)
    theta = dtype(0.2)
    photo = lin_log(frames[0].astype(np.float64)).astype(dtype)
    memorised = photo.copy()
    total = 0
    for frame in frames[1:]:
        brightness = lin_log(frame.astype(np.float64))
        eps = np.minimum(((frame.astype(np.float64) + 20.0) / 275.0).astype(dtype) * dtype(dt_us * 1e-6 / tau), 1)
        photo = (1 - eps) * photo + eps * brightness
        diff = photo - memorised
        n_on = np.floor_divide(np.maximum(diff, 0), theta).astype(np.int32)
        n_off = np.floor_divide(np.maximum(-diff, 0), theta).astype(np.int32)
        memorised = memorised + n_on.astype(np.float32) * np.float32(0.2) - n_off.astype(np.float32) * np.float32(0.2)
        total += int(n_on.sum() + n_off.sum())
    return total


def test_floor_division_counts_are_numpys_floor_divide() -> None:
    rng = np.random.default_rng(0)
    # Multiples of the threshold are where ⌊D/θ⌋ computed as floor(D/θ) goes wrong (1.0 // 0.2 is 4).
    excess = np.concatenate([np.arange(1, 5000) * 0.2, np.arange(1, 5000) * float(np.float32(0.2)),
                             rng.random(20_000) * 4 + 0.2])
    for theta in (0.2, float(np.float32(0.2)), 0.17):
        expected = np.floor_divide(excess, theta)
        assert np.array_equal(crossing_counts(excess, theta), expected)
        assert np.array_equal(crossing_counts(excess, np.full(len(excess), theta)), expected)
        if kernels.HAVE_NUMBA:
            assert [kernels.crossing_count(a, theta) for a in excess] == expected.astype(int).tolist()
    assert np.count_nonzero(np.floor(excess / 0.2) != np.floor_divide(excess, 0.2)) > 1000  # the check matters


@pytest.mark.parametrize("cutoff_hz", [300.0, 0.0])
def test_state_dtype_follows_v2e(cutoff_hz: float) -> None:
    em = DvsEmulator(default_params().with_overrides(cutoff_hz=cutoff_hz), 8, 6)
    em.step(np.full((6, 8), 50, np.uint8), 0)
    em.step(np.full((6, 8), 90, np.uint8), 1000)
    expected = np.float64 if cutoff_hz > 0 else np.float32  # v2e passes the float32 lin-log frame through
    assert em.photoreceptor.dtype == expected and em.memorised_brightness.dtype == expected


@pytest.mark.slow(seconds=1)
@pytest.mark.parametrize("backend", BACKENDS)
def test_dim_slow_flicker_gives_the_float64_counts(backend: str) -> None:
    """Slow because: it runs 450 frames of a dim flicker, for the slowly creeping float32 state to end on other
    counts than float64, and the loop reference (LoopDvsEmulator) steps through every sub-step of them."""
    frames = dim_flicker()
    dt_us = 3333
    float64_count = reference_count(frames, dt_us, np.float64)
    float32_count = reference_count(frames, dt_us, np.float32)
    # The creeping float32 low-pass state lands on the other side of threshold boundaries.
    assert abs(float32_count - float64_count) > 0.01 * float64_count
    for em in (DvsEmulator(NOISE_FREE, 64, 48, backend=backend), LoopDvsEmulator(NOISE_FREE, 64, 48)):
        count = sum(len(em.step(f, k * dt_us)) for k, f in enumerate(frames))
        assert count == float64_count, type(em).__name__


@pytest.mark.slow(seconds=1)
def test_lin_log_round_trip_is_exact_over_thousands_of_frames() -> None:
    """Up-and-down ramps: every ON threshold added is removed again, so B returns to L exactly, every time.
    Slow because: it steps 3001 frames (50 round trips), so that a rounding error that builds up over many returns
    would show; one ramp checks a single return."""
    width, height, period = 32, 24, 60
    rng = np.random.default_rng(5)
    base = cv2.GaussianBlur((rng.random((height, width)) * 60 + 30).astype(np.float32), (0, 0), 1.0)
    gains = [1 + 1.5 * (1 - abs(1 - 2 * k / period)) for k in range(period)]
    images = [np.clip(np.round(base * g), 0, 255).astype(np.uint8) for g in gains]
    start = lin_log(images[0].astype(np.float64)).reshape(height, width)
    em = DvsEmulator(NOISE_FREE, width, height)  # 30 fps: ε = 1, so P is exactly L
    balance = np.zeros((height, width), np.int64)
    returns = 0
    for k in range(3001):
        chunk = em.step(images[k % period], k * 33_333)
        np.add.at(balance, (chunk.y, chunk.x), np.where(chunk.p == 1, 1, -1))
        if k and k % period == 0:
            assert not balance.any(), f"frame {k}: ON and OFF counts differ"
            assert np.array_equal(em.memorised_brightness, start), f"frame {k}: B did not return to L"
            returns += 1
    assert returns == 50 and em.stats.on_events > 100_000
    # In float32, B + θ − θ is not B: the same ramps lose the ON/OFF balance in most pixels.
    memorised = start.astype(np.float32)
    theta = np.float32(0.2)
    balance[:] = 0
    for k in range(1, 3001):
        diff = lin_log(images[k % period].astype(np.float64)) - memorised
        n_on = np.floor_divide(np.maximum(diff, 0), theta).astype(np.int32)
        n_off = np.floor_divide(np.maximum(-diff, 0), theta).astype(np.int32)
        memorised = memorised + n_on.astype(np.float32) * theta - n_off.astype(np.float32) * theta
        balance += n_on - n_off
    assert np.count_nonzero(balance) > 0.5 * balance.size


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="no numba")
@pytest.mark.parametrize("params", [
    default_params(),
    default_params().with_overrides(refractory_period_s=0.002, leak_rate_hz=2.0, cutoff_hz=80.0),
    NOISE_FREE.with_overrides(sigma_thres=0.05),
    default_params().with_overrides(shot_noise_rate_hz=10.0),
    default_params().with_overrides(shot_noise_rate_hz=300.0),
], ids=["cli-defaults", "long-refractory-slow-lowpass", "mismatch-only", "sparse-shot-noise", "dense-shot-noise"])
def test_compiled_kernels_give_the_numpy_state_and_events(params: DvsParams) -> None:
    rng = np.random.default_rng(1)
    texture = cv2.GaussianBlur((rng.random((48, 200)) * 230 + 10).astype(np.float32), (0, 0), 1.2)
    fast = DvsEmulator(params, 96, 48, seed=4, backend="numba")
    plain = DvsEmulator(params, 96, 48, seed=4, backend="numpy")
    assert fast.uses_compiled_kernels and not plain.uses_compiled_kernels
    total = 0
    for k in range(30):
        frame = texture[:, 3 * k: 3 * k + 96].astype(np.uint8)
        a, b = fast.step(frame, 1000 + k * 2500), plain.step(frame, 1000 + k * 2500)
        key_a = np.sort((a.t * 100_000 + a.y.astype(np.int64) * 1000 + a.x) * 2 + a.p)
        key_b = np.sort((b.t * 100_000 + b.y.astype(np.int64) * 1000 + b.x) * 2 + b.p)
        assert np.array_equal(key_a, key_b), f"frame {k}"
        assert a.is_time_ordered()
        assert np.array_equal(fast.photoreceptor, plain.photoreceptor)
        assert np.array_equal(fast.memorised_brightness, plain.memorised_brightness)
        total += len(a)
    assert total > 5000 and fast.stats == plain.stats
    if params.shot_noise_rate_hz > 1:
        assert fast.stats.shot_on_events + fast.stats.shot_off_events > 50


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="no numba")
def test_compiled_order_within_a_substep_is_uniform() -> None:
    """Two pixels firing once at the same sub-step: each order about half the time, reproducible by seed."""
    params = NOISE_FREE.with_overrides(cutoff_hz=300.0)
    firsts = []
    for seed in range(400):
        em = DvsEmulator(params, 2, 1, seed=seed, backend="numba")
        em.step(np.array([[50, 50]], np.uint8), 0)
        chunk = em.step(np.array([[70, 70]], np.uint8), 100_000)  # one ON event each, M = 1
        assert len(chunk) == 2
        firsts.append(int(chunk.x[0]))
    assert 0.4 < np.mean(firsts) < 0.6
    again = DvsEmulator(params, 2, 1, seed=7, backend="numba")
    again.step(np.array([[50, 50]], np.uint8), 0)
    assert int(again.step(np.array([[70, 70]], np.uint8), 100_000).x[0]) == firsts[7]


def test_unknown_or_missing_backend_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match="backend must be one of auto, numpy, numba, got 'cuda'"):
        DvsEmulator(default_params(), 4, 4, backend="cuda")
    monkeypatch.setattr(kernels, "HAVE_NUMBA", False)
    with pytest.raises(ValueError, match=r"backend 'numba' needs the numba package"):
        DvsEmulator(default_params(), 4, 4, backend="numba")
    assert DvsEmulator(default_params(), 4, 4).backend == "numpy"


@pytest.mark.slow(seconds=1)
@pytest.mark.parametrize("sigma", [0.0, 0.03])
@pytest.mark.parametrize("cutoff_hz", [300.0, 0.0])
def test_counts_and_state_follow_torch_promotion(sigma: float, cutoff_hz: float) -> None:
    """The noise-free model written with torch tensors as v2e holds them (a float64 frame tensor, a float32
    lin-log frame, int32 counts times a Python-float or float32 threshold) gives our counts and B exactly.
    Slow because: each of the four cases runs 150 frames twice, through the emulator and written out in real torch
    tensors; only torch itself, not a numpy imitation, shows that its type promotion gives our counts."""
    torch = pytest.importorskip("torch")
    params = NOISE_FREE.with_overrides(sigma_thres=sigma, cutoff_hz=cutoff_hz)
    frames = dim_flicker(150)
    dt_us = 3333
    em = DvsEmulator(params, 64, 48, seed=2)
    counts = [len(em.step(f, k * dt_us)) for k, f in enumerate(frames)][1:]
    if sigma > 0:
        theta_on, theta_off = (torch.tensor(np.ascontiguousarray(th)) for th in em.thresholds)
    else:
        theta_on = theta_off = 0.2  # a Python float, as v2e keeps a uniform threshold
    photo = memorised = None
    expected = []
    for frame in frames:
        dn = torch.tensor(frame, dtype=torch.float64)
        level = np.where(frame <= 20, frame * ((1 / 20) * math.log(20)), np.log(np.maximum(frame, 20.0)))
        brightness = torch.tensor(np.round(level * 1e8) / 1e8).float()
        if photo is None:
            photo = memorised = brightness.double() if cutoff_hz > 0 else brightness
            continue
        if cutoff_hz > 0:
            tau = 1 / (math.pi * 2 * cutoff_hz)
            eps = torch.clamp((dn + 20) / 275.0 * (dt_us * 1e-6 / tau), max=1)
            photo = (1 - eps) * photo + eps * brightness
        else:
            photo = brightness
        diff = photo - memorised
        n_on = torch.div(torch.relu(diff), theta_on, rounding_mode="floor").type(torch.int32)
        n_off = torch.div(torch.relu(-diff), theta_off, rounding_mode="floor").type(torch.int32)
        memorised = memorised + n_on * theta_on
        memorised = memorised - n_off * theta_off
        expected.append(int(n_on.sum() + n_off.sum()))
    assert counts == expected
    assert np.array_equal(em.memorised_brightness, memorised.numpy())
    assert em.memorised_brightness.dtype == memorised.numpy().dtype
