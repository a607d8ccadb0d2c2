"""Where a training step's time goes, part by part, for a configuration and a baseline in the same run.

A step is the trainer's: a batch of tuples (query, positive, hard negatives) read from the shards (data), the
representation (with ``resize_mode = "events"`` the event resize first), the input transform (crop, resize,
normalisation), the backbone, NetVLAD with the triplet loss, backward, optimiser. Each part is timed with
the model in training mode on the same tuples, the first step (warm-up) left out.

    .venv/bin/python pipelines/bench/bench_step.py --shards data/quickstart/shards
    .venv/bin/python pipelines/bench/bench_step.py --shards S --baseline model.resize_mode=bilinear \\
        --baseline model.resize=128x96 --contiguous-baseline

Without ``--shards`` it builds bins of uniformly random events (``--events`` per bin, 346×260).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from evprep.shards import ShardSet
from evvpr.config import load_config, resolve_from_manifest
from evvpr.data import Augment, TrainingTuple, TupleDataset, collate_tuples
from evvpr.losses import batch_loss
from evvpr.threads import set_threads
from evvpr.train import build_model, build_optimiser, prepare_data

PARTS = ("event resize", "representation", "input transform", "backbone", "netvlad + loss", "backward", "optimiser")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=Path("pipelines/quickstart.toml"))
    parser.add_argument("--shards", type=Path, help="shard directory (default: synthetic bins)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    parser.add_argument("--baseline", action="append", default=None, metavar="SECTION.KEY=VALUE",
                        help="overrides of the baseline (default: the previous quickstart input, "
                             "model.resize=128x96 with bilinear resizing of the grid)")
    parser.add_argument("--contiguous-baseline", action="store_true",
                        help="the baseline's backbone in the contiguous (NCHW) layout instead of channels-last")
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--events", type=int, default=20_000, help="events per synthetic bin")
    args = parser.parse_args()
    baseline = args.baseline if args.baseline is not None else ["model.resize=128x96", "model.resize_mode=bilinear"]
    threads = set_threads(0)
    load = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else ["?"]
    with tempfile.TemporaryDirectory() as tmp:
        shard_dir = args.shards
        if shard_dir is None:
            sys.path.insert(0, str(Path(__file__).resolve().parent))
            from bench_train import write_loop_shards

            shard_dir = write_loop_shards(Path(tmp) / "shards", 96, args.events, (346, 260))
        print(f"torch threads {threads}, load average {' '.join(load)} at the start")
        for name, overrides, contiguous in (("baseline", baseline, args.contiguous_baseline),
                                            ("configuration", args.overrides, False)):
            parts, data_s, shape = time_steps(args, shard_dir, overrides, contiguous)
            total = sum(parts.values())
            print(f"{name} ({args.config}, {' '.join(overrides) or 'as configured'}"
                  f"{', contiguous backbone' if contiguous else ''}): input {shape}, "
                  f"{1000 * total:.0f} ms per step + data {1000 * data_s:.0f} ms")
            for part in PARTS:
                print(f"  {part:<16}{1000 * parts[part]:8.1f} ms")


def time_steps(args: argparse.Namespace, shard_dir: Path, overrides: list[str],
               contiguous: bool) -> tuple[dict[str, float], float, tuple[int, ...]]:
    """Per-step seconds of each part (mean over the timed steps), data seconds per step, the backbone input."""
    shards = ShardSet(shard_dir)
    config = resolve_from_manifest(load_config(args.config, overrides), shards.thresholds)
    data, t = prepare_data(shards, config), config.train
    rng = np.random.default_rng(0)
    n_neg = config.mining.hard_negatives or 1
    tuples = []
    for _ in range(args.steps * t.batch_size):
        q = int(rng.integers(len(data.query_rows)))
        pos = int(data.db_rows[int(rng.choice(data.positives[q]))])
        negatives = tuple(int(r) for r in rng.choice(data.db_rows, n_neg))
        tuples.append(TrainingTuple(int(data.query_rows[q]), pos, negatives))
    loader = DataLoader(TupleDataset(data.dataset, tuples, Augment(t.augment_shift_px, t.augment_drop), seed=[0]),
                        batch_size=t.batch_size, collate_fn=collate_tuples)
    start = time.perf_counter()
    batches = list(loader)
    data_s = (time.perf_counter() - start) / len(batches)
    torch.manual_seed(0)
    model = build_model(config, shards.sensor_size).train()
    layout = torch.contiguous_format if contiguous else torch.channels_last
    model.backbone.to(memory_format=layout)
    optimiser, _ = build_optimiser(model, config)
    parts = dict.fromkeys(PARTS, 0.0)
    shape: tuple[int, ...] = ()
    for step, tuple_batch in enumerate(batches):
        clock = [time.perf_counter()]
        batch = tuple_batch.batch
        if model.event_resize is not None:
            batch = model.event_resize(batch)
        clock.append(time.perf_counter())
        grid = model.representation(batch)
        clock.append(time.perf_counter())
        x = model.input_transform(grid).contiguous(memory_format=layout)
        clock.append(time.perf_counter())
        features = model.backbone(x)
        clock.append(time.perf_counter())
        loss = batch_loss(model.netvlad(features), tuple_batch.negatives, config.mining.margin, config.mining.distance)
        clock.append(time.perf_counter())
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        clock.append(time.perf_counter())
        optimiser.step()
        clock.append(time.perf_counter())
        shape = tuple(x.shape)
        if step:  # the first step warms up the allocator and the kernels
            for part, a, b in zip(PARTS, clock, clock[1:], strict=False):
                parts[part] += (b - a) / (len(batches) - 1)
    return parts, data_s, shape


if __name__ == "__main__":
    main()
