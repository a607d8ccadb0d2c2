import pytest

torch = pytest.importorskip("torch", reason="the trainer's tests need the `train` extra (torch, torchvision, faiss)")

import numpy as np  # noqa: E402

from evprep.shards import ShardSet  # noqa: E402
from evvpr.data import (  # noqa: E402
    Augment,
    Sample,
    ShardDataset,
    TrainingTuple,
    TupleDataset,
    bin_to_events,
    collate_samples,
    collate_tuples,
)


def test_bin_to_events_normalises_time_and_polarity():
    x = np.array([0, 3, 9], dtype=np.uint16)
    y = np.array([1, 2, 0], dtype=np.uint16)
    t = np.array([0, 25_000, 50_000], dtype=np.int64)
    p = np.array([1, 0, 1], dtype=np.uint8)
    out = bin_to_events(x, y, t, p, 100_000, (8, 4))  # x = 9 is outside an 8-wide sensor: dropped
    assert out.dtype == np.float32
    assert out.tolist() == [[0, 1, 0.0, 1], [3, 2, 0.25, -1]]
    assert bin_to_events(x[:0], y[:0], t[:0], p[:0], 0, (8, 4)).shape == (0, 4)
    # zero duration: scale by the last event time
    assert bin_to_events(x[:2], y[:2], t[:2], p[:2], 0, (8, 4))[:, 2].tolist() == [0.0, 1.0]


def test_collate_keeps_empty_samples_and_batch_size():
    a = Sample(0, np.array([[1, 1, 0.5, 1]], dtype=np.float32), None)
    empty = Sample(1, np.zeros((0, 4), dtype=np.float32), None)
    c = Sample(2, np.array([[2, 0, 0.1, -1], [3, 0, 0.2, 1]], dtype=np.float32), None)
    batch = collate_samples([a, empty, c])
    assert batch.batch_size == 3 and batch.frames is None
    assert batch.events[:, 4].tolist() == [0, 2, 2]
    expected = torch.tensor([[1, 1, 0.5, 1], [2, 0, 0.1, -1], [3, 0, 0.2, 1]], dtype=torch.float32)
    assert torch.equal(batch.events[:, :4], expected)
    tuples = collate_tuples([[a, c, empty], [c, a]])
    assert tuples.negatives == (1, 0) and tuples.batch.batch_size == 5


def test_shard_dataset_reads_bins(tiny_shards):
    shards = ShardSet(tiny_shards)
    ds = ShardDataset(shards, frames=True)
    assert len(ds) == len(shards.bins)
    sample = ds[5]
    n = int(shards.bins["n_events"].iloc[5])
    assert sample.events.shape == (n, 4)
    assert sample.events[:, 2].min() >= 0.0 and sample.events[:, 2].max() <= 1.0
    assert set(np.unique(sample.events[:, 3])) <= {-1.0, 1.0}
    width, height = shards.sensor_size
    assert sample.events[:, 0].max() < width and sample.events[:, 1].max() < height
    assert sample.frame is not None and sample.frame.shape == (height, width) and sample.frame.max() <= 1.0
    items = TupleDataset(ds, [TrainingTuple(0, 1, (2, 3))])[0]
    assert [s.index for s in items] == [0, 1, 2, 3]


def test_shard_dataset_in_dataloader_workers(tiny_shards):
    ds = ShardDataset(ShardSet(tiny_shards, verify=False))
    loader = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=2, collate_fn=collate_samples)
    batch = next(iter(loader))
    expected = sum(len(ds[i].events) for i in range(4))
    assert batch.batch_size == 4 and batch.events.shape == (expected, 5)


def test_frames_requested_but_absent(tmp_path):
    from evprep.synth.tiny import make_tiny_dataset

    pytest.importorskip("h5py")
    shards = ShardSet(make_tiny_dataset(tmp_path, frames=False))
    with pytest.raises(ValueError, match="has no frame"):
        ShardDataset(shards, frames=True)[0]


def _grid_sample() -> Sample:
    xs, ys = np.meshgrid(np.arange(10, dtype=np.float32), np.arange(8, dtype=np.float32))
    events = np.column_stack([xs.ravel(), ys.ravel(), np.linspace(0, 1, 80, dtype=np.float32),
                              np.ones(80, np.float32)])
    frame = np.arange(80, dtype=np.float32).reshape(8, 10)
    return Sample(3, events, frame)


def test_augment_shift_moves_events_and_frame_together_and_drops_what_leaves_the_sensor():
    sample = _grid_sample()
    aug = Augment(shift_px=3)
    for seed in range(10):
        dx, dy = (int(v) for v in np.random.default_rng(seed).integers(-3, 4, 2))  # the draw Augment makes
        out = aug(sample, (10, 8), np.random.default_rng(seed))
        moved = sample.events.copy()
        moved[:, 0] += dx
        moved[:, 1] += dy
        inside = (moved[:, 0] >= 0) & (moved[:, 0] < 10) & (moved[:, 1] >= 0) & (moved[:, 1] < 8)
        np.testing.assert_array_equal(out.events, moved[inside])
        assert len(out.events) == (10 - abs(dx)) * (8 - abs(dy))
        for y in range(8):
            for x in range(10):
                src_y, src_x = y - dy, x - dx
                inside_src = 0 <= src_y < 8 and 0 <= src_x < 10
                assert out.frame[y, x] == (sample.frame[src_y, src_x] if inside_src else 0.0)
        assert out.index == 3 and sample.events[0, 0] == 0  # the input is not modified


def test_augment_drop_keeps_about_the_rest_and_inactive_augment_is_identity(tiny_shards):
    sample = Sample(0, np.zeros((20_000, 4), np.float32), None)
    out = Augment(drop=0.25)(sample, (346, 260), np.random.default_rng(1))
    assert 14_500 < len(out.events) < 15_500
    assert not Augment().active and Augment(drop=0.1).active and Augment(shift_px=1).active
    dataset = ShardDataset(ShardSet(tiny_shards))
    tuples = [TrainingTuple(0, 1, (2, 3))]
    plain = TupleDataset(dataset, tuples, Augment())[0]
    again = TupleDataset(dataset, tuples)[0]
    for a, b in zip(plain, again, strict=True):
        np.testing.assert_array_equal(a.events, b.events)


def test_augmented_tuples_are_reproducible_by_position_in_the_chunk(tiny_shards):
    dataset = ShardDataset(ShardSet(tiny_shards))
    tuples = [TrainingTuple(0, 1, (2,)), TrainingTuple(3, 4, (5,)), TrainingTuple(6, 7, (8,))]
    aug = Augment(shift_px=5, drop=0.2)
    whole = TupleDataset(dataset, tuples, aug, seed=[0, 1, 2, 0])
    resumed = TupleDataset(dataset, tuples[2:], aug, seed=[0, 1, 2, 0], first=2)
    for a, b in zip(whole[2], resumed[0], strict=True):
        np.testing.assert_array_equal(a.events, b.events)
    other_epoch = TupleDataset(dataset, tuples, aug, seed=[0, 2, 2, 0])
    assert not np.array_equal(whole[0][0].events, other_epoch[0][0].events)
    clean = TupleDataset(dataset, tuples)[0][0].events
    assert len(whole[0][0].events) < len(clean)
