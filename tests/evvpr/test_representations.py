"""Every representation on hand-made events whose grids are worked out by hand (sensor 4×3, C = 3 so the
time channels sit at t = 0, 0.5, 1)."""

import pytest

torch = pytest.importorskip("torch", reason="the trainer's tests need the `train` extra (torch, torchvision, faiss)")


from evvpr.batch import EventBatch  # noqa: E402
from evvpr.config import ModelConfig  # noqa: E402
from evvpr.representations import (  # noqa: E402
    EST,
    EventFrame,
    EventVoxelGrid,
    FixedEST,
    FourChannel,
    Frames,
    InputTransform,
    build_event_resize,
    build_representation,
)
from evvpr.representations.est import KernelMLP, fit_trilinear  # noqa: E402
from evvpr.representations.grid import trilinear_kernel  # noqa: E402

from .conftest import events  # noqa: E402

SENSOR = (4, 3)  # width, height
# ON at (x=1, y=2) t=0.25 in bin 0; OFF at the same pixel t=0.75 in bin 0; ON at (3, 0) t=1 in bin 2.
# Bins 1 and 3 are empty (batch size 4).
EVENTS = events((1, 2, 0.25, 1, 0), (1, 2, 0.75, -1, 0), (3, 0, 1.0, 1, 2))
BATCH = EventBatch(EVENTS, 4)


def test_fixed_est_by_hand():
    grid = FixedEST(SENSOR, channels=3)(BATCH)
    assert grid.shape == (4, 6, 3, 4)
    expected = torch.zeros(4, 6, 3, 4)
    # value t · max(0, 1 − 2|t − c/2|); OFF channels 0..2, ON channels 3..5
    expected[0, 3, 2, 1] = 0.25 * 0.5  # ON, c = 0
    expected[0, 4, 2, 1] = 0.25 * 0.5  # ON, c = 1
    expected[0, 1, 2, 1] = 0.75 * 0.5  # OFF, c = 1
    expected[0, 2, 2, 1] = 0.75 * 0.5  # OFF, c = 2
    expected[2, 5, 0, 3] = 1.0  # ON, c = 2, t = 1
    torch.testing.assert_close(grid, expected)
    assert grid[1].abs().sum() == 0 and grid[3].abs().sum() == 0  # empty bins


def test_fixed_est_paper_measure_by_hand():
    """The paper's eq. 5: p · max(0, 1 − 2|t − c/2|) with p = ±1 into C = 3 channels (no t factor, one grid)."""
    grid = FixedEST(SENSOR, channels=3, measure="paper")(BATCH)
    assert grid.shape == (4, 3, 3, 4)
    expected = torch.zeros(4, 3, 3, 4)
    expected[0, 0, 2, 1] = +0.5  # ON t = 0.25: c = 0 and c = 1 get 1 − 2·0.25 = 0.5
    expected[0, 1, 2, 1] = +0.5 - 0.5  # … and the OFF event at t = 0.75 takes 0.5 from c = 1
    expected[0, 2, 2, 1] = -0.5  # OFF, c = 2
    expected[2, 2, 0, 3] = 1.0  # ON, t = 1: c = 2 gets 1
    torch.testing.assert_close(grid, expected)


@pytest.mark.parametrize("kernel", ["table", "direct"])
def test_learnable_est_paper_measure_by_hand(kernel):
    """Exactly initialised, the learnable EST with the paper's measure gives the hand values above; the
    reference measure gives those of test_fixed_est_by_hand."""
    est = EST(SENSOR, channels=3, kernel=kernel, measure="paper")
    assert est.out_channels == 3
    torch.testing.assert_close(est(BATCH), FixedEST(SENSOR, 3, measure="paper")(BATCH), atol=1e-5, rtol=0)
    reference = EST(SENSOR, channels=3, kernel=kernel)
    assert reference.out_channels == 6
    torch.testing.assert_close(reference(BATCH), FixedEST(SENSOR, 3)(BATCH), atol=1e-5, rtol=0)
    assert build_representation(ModelConfig(channels=3, est_measure="paper"), SENSOR).out_channels == 3
    with pytest.raises(ValueError, match="measure must be 'reference' or 'paper'"):
        EST(SENSOR, 3, measure="ref")


def test_evg_ignores_polarity():
    grid = EventVoxelGrid(SENSOR, channels=3)(BATCH)
    assert grid.shape == (4, 3, 3, 4)
    expected = torch.zeros(4, 3, 3, 4)
    expected[0, 0, 2, 1] = 0.5
    expected[0, 1, 2, 1] = 0.5 + 0.5  # both events vote into channel 1
    expected[0, 2, 2, 1] = 0.5
    expected[2, 2, 0, 3] = 1.0
    torch.testing.assert_close(grid, expected)


def test_event_frame_counts():
    grid = EventFrame(SENSOR)(EventBatch(torch.cat([EVENTS, events((1, 2, 0.9, 1, 0))]), 4))
    expected = torch.zeros(4, 2, 3, 4)
    expected[0, 1, 2, 1] = 2  # two ON
    expected[0, 0, 2, 1] = 1  # one OFF
    expected[2, 1, 0, 3] = 1
    torch.testing.assert_close(grid, expected)


def test_four_channel_counts_and_latest_time():
    grid = FourChannel(SENSOR)(EventBatch(torch.cat([EVENTS, events((1, 2, 0.1, 1, 0))]), 4))
    assert grid.shape == (4, 4, 3, 4)
    assert grid[0, 1, 2, 1] == 2 and grid[0, 0, 2, 1] == 1  # counts ON, OFF
    assert grid[0, 3, 2, 1] == pytest.approx(0.25)  # latest ON: max(0.25, 0.1)
    assert grid[0, 2, 2, 1] == pytest.approx(0.75)  # latest OFF
    assert grid[2, 3, 0, 3] == 1.0
    assert grid.sum() == pytest.approx(2 + 1 + 1 + 0.25 + 0.75 + 1)


@pytest.mark.parametrize("rep", [FixedEST(SENSOR, 3), EventVoxelGrid(SENSOR, 3), EventFrame(SENSOR),
                                 FourChannel(SENSOR), EST(SENSOR, 3, init="random")], ids=type)
def test_batch_of_empty_bins(rep):
    grid = rep(EventBatch(events(), 2))
    assert grid.shape == (2, rep.out_channels, 3, 4)
    assert grid.abs().sum() == 0


def test_exact_trilinear_initialisation():
    from evvpr.representations.est import set_trilinear

    for channels in (2, 3, 9):
        mlp = KernelMLP()
        set_trilinear(mlp, channels)
        s = torch.linspace(-1, 1, 4001)
        with torch.no_grad():
            torch.testing.assert_close(mlp(s), trilinear_kernel(s, channels), atol=1e-5, rtol=0)
    assert trilinear_kernel(torch.tensor([0.0, 0.0625, 0.125, -0.2]), 9).tolist() == [1.0, 0.5, 0.0, 0.0]


def test_regression_trilinear_initialisation():
    torch.manual_seed(0)
    mlp = KernelMLP()
    mse = fit_trilinear(mlp, channels=9, steps=300)
    s = torch.linspace(-1, 1, 2001)
    assert mse < 1e-3
    assert (mlp(s) - trilinear_kernel(s, 9)).abs().max() < 0.1


@pytest.mark.parametrize(("init", "tolerance"), [("exact", 1e-5), ("regression", 0.05)])
def test_learnable_est_starts_as_fixed_est(init, tolerance):
    torch.manual_seed(0)
    est = EST(SENSOR, channels=3, init=init, init_steps=300)
    torch.testing.assert_close(est(BATCH), FixedEST(SENSOR, 3)(BATCH), atol=tolerance, rtol=0)
    grid = est(BATCH)
    grid.sum().backward()
    assert all(p.grad is not None for p in est.mlp.parameters())  # learnable from the start


def random_events(n: int, batch: int, width: int, height: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.stack([torch.randint(0, width, (n,), generator=g).float(),
                        torch.randint(0, height, (n,), generator=g).float(), torch.rand(n, generator=g),
                        torch.randint(0, 2, (n,), generator=g).float() * 2 - 1,
                        torch.randint(0, batch, (n,), generator=g).float()], dim=1)


@pytest.mark.parametrize("init", ["random", "regression", "exact"])
def test_fast_est_equals_direct_within_tolerance(init):
    """Stated tolerance: grids within 1e-3 of the largest grid value, MLP gradients within 2 % of the largest
    gradient entry (table resolution 256 per channel spacing, the default)."""
    batch = EventBatch(random_events(20_000, 3, 16, 12), 3)
    torch.manual_seed(3)
    direct = EST((16, 12), 9, kernel="direct", init=init, init_steps=200)
    fast = EST((16, 12), 9, kernel="table", init="random")
    fast.load_state_dict(direct.state_dict())
    g_direct, g_fast = direct(batch), fast(batch)
    scale = g_direct.abs().max()
    assert scale > 0
    assert (g_direct - g_fast).abs().max() / scale < 1e-3
    weights = torch.randn_like(g_direct)
    (g_direct * weights).sum().backward()
    (g_fast * weights).sum().backward()
    for p_direct, p_fast in zip(direct.mlp.parameters(), fast.mlp.parameters(), strict=True):
        assert p_fast.grad is not None and p_fast.grad.abs().sum() > 0
        assert (p_direct.grad - p_fast.grad).abs().max() / p_direct.grad.abs().max() < 2e-2


def test_est_single_event_matches_its_kernel():
    torch.manual_seed(0)
    est = EST(SENSOR, 3, init="random")
    grid = est(EventBatch(events((2, 1, 0.6, -1, 0)), 1))
    t = torch.tensor(0.6)
    with torch.no_grad():
        expected = [float(t * est.mlp(t - c / 2)) for c in range(3)]
    assert grid[0, :3, 1, 2].tolist() == pytest.approx(expected, abs=1e-4)
    assert grid[0, 3:].abs().sum() == 0  # nothing in the ON plane


def test_reference_input_crops_centre_square_and_resizes_to_224():
    grid = torch.arange(346, dtype=torch.float32).expand(1, 2, 260, 346).contiguous()
    out = InputTransform(ModelConfig(input="reference"), (346, 260))(grid)
    assert out.shape == (1, 2, 224, 224)
    assert out[0, 0, 0, 0] == 43  # (346 − 260) / 2 columns cropped on the left
    assert out[0, 0, 0, -1] <= 43 + 259


def test_custom_crop_and_resize():
    grid = torch.zeros(1, 1, 6, 8)
    cfg = ModelConfig(input="custom", crop="6x4", resize="3x2")  # width x height
    assert InputTransform(cfg, (8, 6))(grid).shape == (1, 1, 2, 3)
    assert InputTransform(ModelConfig(input="custom"), (8, 6))(grid).shape == (1, 1, 6, 8)
    from evprep.errors import ConfigError

    with pytest.raises(ConfigError, match=r"model\.crop: crop 6x7 is larger than the sensor 8x6"):
        InputTransform(ModelConfig(input="custom", crop="6x7"), (8, 6))


def test_est_gradients_are_the_same_on_every_run_with_several_threads():
    """The table EST's backward sums in a fixed order: with 2 threads, advanced indexing (table[i]) gave a
    different kernel gradient on each run, which made whole CPU trainings unrepeatable."""
    generator = torch.Generator().manual_seed(0)
    n = 300_000
    ev = torch.stack([torch.randint(0, 32, (n,), generator=generator).float(),
                      torch.randint(0, 24, (n,), generator=generator).float(), torch.rand(n, generator=generator),
                      torch.randint(0, 2, (n,), generator=generator).float() * 2 - 1, torch.zeros(n)], dim=1)
    weights = torch.rand(1, 10, 24, 32, generator=generator)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        gradients = []
        for _ in range(4):
            torch.manual_seed(0)
            est = EST((32, 24), channels=5)
            (est(EventBatch(ev, 1)) * weights).sum().backward()
            gradients.append(torch.cat([p.grad.flatten() for p in est.parameters()]))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(gradients[0], g) for g in gradients[1:])


def test_event_resize_moves_every_event_into_the_small_grid_once():
    """resize_mode = "events": a 346×260 sensor to 128×96, every pixel's event lands in the pixel of the small
    grid that covers it, so the event-frame grid sums to the event count (bilinear resizing loses events)."""
    width, height = 346, 260
    xs, ys = torch.meshgrid(torch.arange(width), torch.arange(height), indexing="xy")
    n = width * height
    ev = torch.stack([xs.flatten().float(), ys.flatten().float(), torch.full((n,), 0.5), torch.ones(n),
                      torch.zeros(n)], dim=1)
    cfg = ModelConfig(input="custom", resize="128x96", resize_mode="events", representation="ef")
    resize = build_event_resize(cfg, (width, height))
    assert resize is not None and resize.output_size == (128, 96)
    moved = resize(EventBatch(ev, 1)).events
    assert moved.shape == ev.shape and moved[:, 2:].equal(ev[:, 2:])
    assert int(moved[:, 0].max()) == 127 and int(moved[:, 1].max()) == 95
    assert torch.equal(moved[:, 0], torch.floor(ev[:, 0] * 128 / 346))  # ⌊x·W′/w⌋
    grid = EventFrame((128, 96))(EventBatch(moved, 1))
    assert float(grid.sum()) == n
    # each small pixel covers 2 or 3 sensor columns and 2 or 3 rows: 4 to 9 events
    assert set(grid[0, 1].unique().tolist()) <= {4.0, 6.0, 9.0}
    # bilinear resizing reads columns 0, 1, 3, 4, … for the first output columns: an event at x = 2 is lost
    bilinear = InputTransform(ModelConfig(input="custom", resize="128x96", resize_mode="bilinear"), (width, height))
    one = events((2, 0, 0.5, 1, 0))
    assert float(bilinear(EventFrame((width, height))(EventBatch(one, 1))).abs().sum()) == 0
    assert float(EventFrame((128, 96))(resize(EventBatch(one, 1))).sum()) == 1
    # the network's own transform leaves the grid at its size (only the normalisation is left to do)
    assert InputTransform(cfg, (width, height))(grid).shape == (1, 2, 96, 128)


def test_event_resize_crops_the_centre_and_drops_the_events_outside():
    cfg = ModelConfig(input="custom", crop="4x2", resize="2x1", resize_mode="events", representation="ef")
    resize = build_event_resize(cfg, (8, 6))  # crop columns 2..5, rows 2..3
    ev = events((2, 2, 0.1, 1, 0), (5, 3, 0.2, -1, 0), (1, 2, 0.3, 1, 0), (6, 3, 0.4, 1, 0), (3, 4, 0.5, 1, 0),
                (4, 3, 0.6, 1, 1))
    moved = resize(EventBatch(ev, 2)).events
    assert torch.equal(moved, events((0, 0, 0.1, 1, 0), (1, 0, 0.2, -1, 0), (1, 0, 0.6, 1, 1)))
    assert build_event_resize(ModelConfig(input="custom", resize="2x1"), (8, 6)) is None  # other modes: on grids
    # frames are images: averaged over the sensor pixels each output pixel covers
    frames_cfg = ModelConfig(input="custom", crop="4x2", resize="2x1", resize_mode="events", representation="frames")
    assert build_event_resize(frames_cfg, (8, 6)) is None
    image = torch.arange(48, dtype=torch.float32).view(1, 1, 6, 8)
    averaged = [[[[(18 + 19 + 26 + 27) / 4, (20 + 21 + 28 + 29) / 4]]]]
    assert InputTransform(frames_cfg, (8, 6))(image).tolist() == averaged


def test_rms_normalisation_removes_each_samples_gain():
    torch.manual_seed(0)
    grid = torch.randn(3, 4, 6, 8)
    scaled = grid * torch.tensor([1.0, 0.3, 7.0]).view(3, 1, 1, 1)  # e.g. night, rain and day event counts
    transform = InputTransform(ModelConfig(input="custom", normalize="rms"), (8, 6))
    out = transform(scaled)
    torch.testing.assert_close(out, transform(grid))
    torch.testing.assert_close(out.pow(2).mean(dim=(1, 2, 3)), torch.ones(3))
    assert transform(torch.zeros(1, 4, 6, 8)).abs().sum() == 0  # an empty bin stays empty, no NaN
    plain = InputTransform(ModelConfig(input="custom"), (8, 6))
    assert torch.equal(plain(scaled), scaled)


def test_frames_representation():
    rep = Frames(SENSOR)
    frames = torch.rand(2, 3, 4)
    assert torch.equal(rep(EventBatch(events(), 2, frames))[:, 0], frames)
    with pytest.raises(ValueError, match="needs a batch with frames"):
        rep(EventBatch(events(), 2))


@pytest.mark.parametrize(("name", "channels"), [("est", 6), ("est-fixed", 6), ("evg", 3), ("ef", 2), ("4ch", 4),
                                                ("frames", 1)])
def test_build_representation(name, channels):
    rep = build_representation(ModelConfig(representation=name, channels=3), SENSOR, init=False)
    assert rep.out_channels == channels
