"""The whole training loop timed part by part, and the training throughput against the data pipeline.

Default (``--loop``): ``evvpr.train.fit`` end to end on synthetic bins of the paper's size (``--events``
20,000 events per bin, 346×260 DAVIS sensor) with the paper's configuration, a few steps, and the share of
each part of the loop: NetVLAD k-means initialisation, cache refresh (descriptors of the training database
and the chunk's queries), mining (positives, negatives, margin test on the cache), training steps (data,
forward, loss, backward, optimiser), validation, checkpoints. The parts are timed by wrapping the trainer's
own functions, so what is measured is what ``evvpr train`` runs.

    .venv/bin/python pipelines/bench/bench_train.py                      # paper config, ≤ 3 min on CPU
    .venv/bin/python pipelines/bench/bench_train.py --config pipelines/tiny.toml --events 1200 --sensor 64x48

``--throughput``: training samples/s and how much faster the data pipeline delivers than training consumes,
both measured in the same run on the same tuples (query, positive, n_neg negatives; a sample = one bin):
the data pipeline is a DataLoader over the shards (read, normalise, collate) with the configuration's
``num_workers``; training is forward + triplet loss + backward + optimiser step on batches already in memory.

    .venv/bin/python pipelines/bench/bench_train.py --throughput [--config pipelines/tiny.toml] [--steps 20]

Without ``--shards`` the throughput mode builds evprep's tiny synthetic dataset (64×48 sensor).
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
    parser.add_argument("--throughput", action="store_true", help="samples/s of training vs the data pipeline")
    parser.add_argument("--config", type=Path, help="default: pipelines/event_vpr.toml (loop), tiny.toml (throughput)")
    parser.add_argument("--shards", type=Path, help="shard directory (default: synthetic bins)")
    parser.add_argument("--steps", type=int, default=0, help="training steps to time (default: loop 4, throughput 20)")
    parser.add_argument("--data-batches", type=int, default=0, help="loader batches to time (default 5 × steps)")
    parser.add_argument("--events", type=int, default=20_000, help="loop: events per synthetic bin")
    parser.add_argument("--sensor", default="346x260", help="loop: synthetic sensor WIDTHxHEIGHT")
    parser.add_argument("--bins", type=int, default=96, help="loop: synthetic bins (3 database : 1 query)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = parser.parse_args()
    args.config = args.config or Path("pipelines/tiny.toml" if args.throughput else "pipelines/event_vpr.toml")
    args.steps = args.steps or (20 if args.throughput else 4)
    with tempfile.TemporaryDirectory() as tmp:
        shard_dir = args.shards
        if args.throughput:
            if shard_dir is None:
                from evprep.synth.tiny import make_tiny_dataset

                shard_dir = make_tiny_dataset(Path(tmp), frames=False)
            run(args, shard_dir)
            return
        if shard_dir is None:
            width, height = (int(v) for v in args.sensor.lower().split("x"))
            shard_dir = write_loop_shards(Path(tmp) / "shards", args.bins, args.events, (width, height))
        time_loop(args, shard_dir, Path(tmp) / "run")


def write_loop_shards(directory: Path, n_bins: int, events_per_bin: int, sensor: tuple[int, int]) -> Path:
    """One straight 1 m-spaced drive of uniformly random events, every 4th bin a query, all in the train split."""
    from evprep.manifest import write_manifest
    from evprep.shards import ShardWriter

    rng = np.random.default_rng(0)
    writer = ShardWriter(directory, "train/shard-00000.h5", split="train", sensor_size=sensor, config_hash="bench",
                         with_frames=False)
    for i in range(n_bins):
        n = events_per_bin
        writer.add_bin(id=i, recording="r", role=int(i % 4 == 3), has_positive=True, t_start=i * 50_000,
                       t_end=(i + 1) * 50_000, easting=float(i), northing=0.0, lat=np.nan, lon=np.nan,
                       x=rng.integers(0, sensor[0], n), y=rng.integers(0, sensor[1], n),
                       t_rel=np.sort(rng.integers(0, 50_000, n)), p=rng.integers(0, 2, n))
    info = writer.commit()
    write_manifest(directory, {
        "format": "evprep.shards", "format_version": 1, "crs": "local", "sensor_size": list(sensor),
        "has_frames": False, "shards": [info.to_dict()],
        "thresholds": {"lambda_m": 10, "delta_m": 25, "phi_m": 20, "random_negatives": 500, "hard_negatives": 10},
    })
    return directory


def time_loop(args: argparse.Namespace, shard_dir: Path, run_dir: Path) -> None:
    """fit() with the trainer's parts wrapped in timers; prints each part's seconds and share of the loop."""
    import evvpr.train as train_module

    parts: dict[str, float] = {}
    originals = {name: getattr(train_module, name) for name in
                 ("init_netvlad", "_mine_chunk", "sharded_descriptors", "compute_descriptors", "_validate",
                  "save_checkpoint")}
    inside: list[str] = []  # the part being timed, so that nested calls are charged to one part only

    first_part: list[float] = []  # when the first timed part began: before it is setup

    def timed(name: str, part: str):
        def wrapper(*a, **k):
            if not first_part:
                first_part.append(time.perf_counter())
            if inside:
                return originals[name](*a, **k)
            key = part
            if name in ("sharded_descriptors", "compute_descriptors"):
                key = "cache refresh" if str(k.get("desc", a[-1])).startswith("cache") else "validation"
            inside.append(key)
            start = time.perf_counter()
            try:
                return originals[name](*a, **k)
            finally:
                parts[key] = parts.get(key, 0.0) + time.perf_counter() - start
                inside.pop()
        return wrapper

    # cache refresh is the descriptor pass inside _mine_chunk; the rest of _mine_chunk is mining proper
    for name, part in (("init_netvlad", "k-means init"), ("sharded_descriptors", "cache refresh"),
                       ("compute_descriptors", "cache refresh"), ("_validate", "validation"),
                       ("save_checkpoint", "checkpoints")):
        setattr(train_module, name, timed(name, part))

    def mine(*a, **k):
        start, cache_before = time.perf_counter(), parts.get("cache refresh", 0.0)
        try:
            return originals["_mine_chunk"](*a, **k)
        finally:
            spent = time.perf_counter() - start - (parts.get("cache refresh", 0.0) - cache_before)
            parts["mining"] = parts.get("mining", 0.0) + spent

    train_module._mine_chunk = mine
    shards = ShardSet(shard_dir)
    # one epoch of steps × batch queries in two cache chunks, then its validation (no max_steps: it would stop
    # the loop before the validation); a query without a violating negative gives no step, so steps ≤ --steps
    batch = 2
    defaults = ["train.epochs=1", "train.num_workers=0", "train.log_every=1", "train.kmeans_samples=2000",
                "train.val_fraction=0.25", f"mining.cache_refresh={max(1, args.steps * batch // 2)}",
                f"train.queries_per_epoch={args.steps * batch}", f"train.batch_size={batch}", "train.amp=false"]
    config = load_config(args.config, [*defaults, *args.overrides])
    start = time.perf_counter()
    result = train_module.fit(shard_dir, run_dir, config, device_name=args.device, progress=False)
    total = time.perf_counter() - start
    for name, original in originals.items():
        setattr(train_module, name, original)
    parts["setup"] = (first_part[0] - start) if first_part else 0.0  # shard check, data preparation, model
    parts["training steps"] = total - sum(parts.values())  # data, forward, loss, backward, optimiser, logging
    resolved = resolve_from_manifest(config, shards.thresholds)
    m, t = resolved.model, resolved.train
    events = sum(s["events"] for s in shards.manifest["shards"]) // len(shards.bins)
    print(f"config {args.config} ({m.representation} C={m.channels} {m.est_measure}, {m.backbone}, K = {m.clusters}, "
          f"input {m.input}), {len(shards.bins)} bins of ~{events:,} events on a "
          f"{shards.sensor_size[0]}x{shards.sensor_size[1]} sensor, batch {t.batch_size} tuples × "
          f"{2 + (resolved.mining.hard_negatives or 0)} bins, cache refresh every {resolved.mining.cache_refresh} "
          f"queries, device {args.device}, torch threads {torch.get_num_threads()}")
    print(f"whole loop: {total:.1f} s for {result.steps} steps ({result.stop_reason})")
    for name in ("setup", "k-means init", "cache refresh", "mining", "training steps", "validation", "checkpoints"):
        seconds = parts.get(name, 0.0)
        print(f"  {name:<15} {seconds:8.2f} s  {100 * seconds / total:5.1f} %")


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
