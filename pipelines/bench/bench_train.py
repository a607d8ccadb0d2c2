"""Training throughput (samples/s) and how much faster the data pipeline delivers than training consumes.

Both measured in the same run on the same tuples (query, positive, n_neg negatives; a sample = one bin):

- data pipeline: DataLoader over the shards (read, normalise, collate to the (N, 5) tensor) with the
  configuration's ``num_workers``, nothing else;
- training: forward + triplet loss + backward + optimiser step on batches already in memory.

    .venv/bin/python pipelines/bench/bench_train.py [--config pipelines/tiny.toml] [--steps 20] [--device cpu]
    .venv/bin/python pipelines/bench/bench_train.py --config pipelines/event_vpr.toml --steps 3   # the paper's

Without ``--shards`` it builds evprep's tiny synthetic dataset (64×48 sensor) in a temporary folder; the
paper configuration's reference input (centre crop, resize to 224×224) makes its compute that of the paper.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from evprep.shards import ShardSet
from evvpr.config import load_config, resolve_from_manifest
from evvpr.data import TrainingTuple, TupleDataset, collate_tuples
from evvpr.losses import batch_loss
from evvpr.train import build_model, build_optimiser, prepare_data


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=Path("pipelines/tiny.toml"))
    parser.add_argument("--shards", type=Path, help="shard directory (default: a fresh tiny synthetic dataset)")
    parser.add_argument("--steps", type=int, default=20, help="training steps to time")
    parser.add_argument("--data-batches", type=int, default=0, help="loader batches to time (default 5 × steps)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        shard_dir = args.shards
        if shard_dir is None:
            from evprep.synth.tiny import make_tiny_dataset

            shard_dir = make_tiny_dataset(Path(tmp), frames=False)
        run(args, shard_dir)


def run(args: argparse.Namespace, shard_dir: Path) -> None:
    shards = ShardSet(shard_dir)
    config = load_config(args.config, args.overrides, overrides_origin="--set")
    config = resolve_from_manifest(config, shards.thresholds)
    data = prepare_data(shards, config)
    t = config.train
    rng = np.random.default_rng(0)
    n_neg = config.mining.hard_negatives or 1

    def random_tuple() -> TrainingTuple:
        q = int(rng.integers(len(data.query_rows)))
        pos = data.db_rows[int(rng.choice(data.positives[q]))]
        return TrainingTuple(int(data.query_rows[q]), int(pos), tuple(int(r) for r in rng.choice(data.db_rows, n_neg)))

    n_data = args.data_batches or 5 * args.steps
    tuples = [random_tuple() for _ in range(max(n_data, args.steps + 2) * t.batch_size)]
    loader = DataLoader(TupleDataset(data.dataset, tuples), batch_size=t.batch_size, num_workers=t.num_workers,
                        collate_fn=collate_tuples, persistent_workers=False)
    # data pipeline alone (the first batch, which starts the workers, is not timed)
    iterator = iter(loader)
    batches = [next(iterator)]
    start = time.perf_counter()
    for _ in range(n_data - 1):
        batches.append(next(iterator))
    data_time = time.perf_counter() - start
    data_rate = sum(b.batch.batch_size for b in batches[1:]) / data_time
    del iterator

    device = torch.device(args.device)
    torch.manual_seed(0)
    model = build_model(config, shards.sensor_size).to(device).train()
    optimiser, _ = build_optimiser(model, config)
    amp = t.amp and device.type == "cuda"

    def step(tb) -> None:
        batch = tb.batch.to(device)
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=amp):
            desc = model(batch)
        loss = batch_loss(desc.float(), tb.negatives, config.mining.margin, config.mining.distance)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

    step(batches[0])  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for tb in batches[1:args.steps + 1]:
        step(tb)
    if device.type == "cuda":
        torch.cuda.synchronize()
    train_time = time.perf_counter() - start
    train_rate = sum(b.batch.batch_size for b in batches[1:args.steps + 1]) / train_time
    m = config.model
    print(f"config {args.config} ({m.representation}, {m.backbone}, K = {m.clusters}, input {m.input}), "
          f"sensor {shards.sensor_size[0]}x{shards.sensor_size[1]}, batch {t.batch_size} tuples × "
          f"{2 + n_neg} bins, {t.num_workers} loader workers, device {args.device}, "
          f"torch threads {torch.get_num_threads()}")
    per_step = train_time / args.steps * 1000
    print(f"training:      {train_rate:10.1f} samples/s ({args.steps} steps, {per_step:.0f} ms/step)")
    print(f"data pipeline: {data_rate:10.1f} samples/s ({n_data - 1} batches)")
    print(f"data pipeline / training: {data_rate / train_rate:.1f}x")


if __name__ == "__main__":
    main()
