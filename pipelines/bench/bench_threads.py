"""Two trainings on the same cores: each one's time against its time alone, by thread setting.

Each measurement is a fresh process that runs a fixed number of training steps (forward + triplet loss +
backward + optimiser step on tuples already in memory, as bench_train.py; the first steps are a warm-up)
and reports the time of its timed steps. For each setting the benchmark runs one process alone, then two
at once, and prints each of the two's time divided by the time alone (the baseline, measured in the same
run). Settings:

- ``oversubscribed``: torch's defaults (one thread per core, OpenMP threads spinning while they wait,
  ``OMP_WAIT_POLICY`` unset) — what evvpr did before ``--threads``;
- ``evvpr-auto``: what ``evvpr train`` does now without ``--threads``: affinity cores, one inter-op thread,
  ``OMP_WAIT_POLICY=PASSIVE``;
- ``evvpr-share``: ``--threads`` = cores / 2 for each of the two (the documented advice for a shared machine).

    .venv/bin/python pipelines/bench/bench_threads.py [--steps 20] [--settings oversubscribed,evvpr-auto]

The target (issue 15): two at once each take at most ~2.5× their time alone. The load average before and
after is printed: other jobs on the machine make every number noisier.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SETTINGS = ("oversubscribed", "evvpr-auto", "evvpr-share")


def worker(shard_dir: Path, setting: str, steps: int, warmup: int) -> None:
    """One training's timed steps (run in its own process: the OpenMP settings are read when torch loads)."""
    import torch

    from evprep.shards import ShardSet
    from evvpr.config import load_config, resolve_from_manifest
    from evvpr.data import TrainingTuple, TupleDataset, collate_tuples
    from evvpr.losses import batch_loss
    from evvpr.threads import available_cores, set_threads
    from evvpr.train import build_model, build_optimiser, prepare_data

    if setting == "evvpr-auto":
        set_threads(0)
    elif setting == "evvpr-share":
        set_threads(max(1, available_cores() // 2))
    config = load_config(Path("pipelines/tiny.toml"))
    shards = ShardSet(shard_dir)
    config = resolve_from_manifest(config, shards.thresholds)
    data = prepare_data(shards, config)
    n_neg = config.mining.hard_negatives or 2
    tuples = [TrainingTuple(int(data.query_rows[i]), int(data.db_rows[data.positives[i][0]]),
                            tuple(int(r) for r in data.db_rows[-n_neg - i:len(data.db_rows) - i]))
              for i in range(config.train.batch_size)]
    batch = collate_tuples([TupleDataset(data.dataset, tuples)[k] for k in range(len(tuples))])
    torch.manual_seed(0)
    model = build_model(config, shards.sensor_size)
    optimiser, _ = build_optimiser(model, config)
    model.train()
    for step in range(warmup + steps):
        if step == warmup:
            start = time.perf_counter()
        loss = batch_loss(model(batch.batch), batch.negatives, config.mining.margin or 0.1, config.mining.distance)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    print(json.dumps({"seconds": time.perf_counter() - start, "threads": torch.get_num_threads()}))


def launch(shard_dir: Path, setting: str, steps: int, warmup: int) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    if setting != "oversubscribed":
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    return subprocess.Popen([sys.executable, __file__, "--worker", str(shard_dir), "--settings", setting,
                             "--steps", str(steps), "--warmup", str(warmup)], env=env, stdout=subprocess.PIPE,
                            text=True)


def result(process: subprocess.Popen[str]) -> dict[str, float]:
    out, _ = process.communicate()
    if process.returncode != 0:
        raise SystemExit(f"a benchmark process failed (exit {process.returncode})")
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20, help="timed training steps per process")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--settings", default=",".join(SETTINGS))
    parser.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        worker(args.worker, args.settings, args.steps, args.warmup)
        return
    print(f"cores {len(os.sched_getaffinity(0))}, load average before {os.getloadavg()}")
    with tempfile.TemporaryDirectory() as tmp:
        from evprep.synth.tiny import make_tiny_dataset

        shard_dir = make_tiny_dataset(Path(tmp), frames=False)
        for setting in args.settings.split(","):
            alone = result(launch(shard_dir, setting, args.steps, args.warmup))
            pair = [launch(shard_dir, setting, args.steps, args.warmup) for _ in range(2)]
            together = [result(p) for p in pair]
            ratios = ", ".join(f"{t['seconds']:.2f} s = {t['seconds'] / alone['seconds']:.2f}×" for t in together)
            print(f"{setting:15s} threads {alone['threads']:.0f}: alone {alone['seconds']:.2f} s "
                  f"({args.steps} steps); two at once: {ratios}")
    print(f"load average after {os.getloadavg()}")


if __name__ == "__main__":
    main()
