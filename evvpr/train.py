"""Training: NetVLAD k-means initialisation, cache → mining → triplet steps, validation, checkpoints, resume, DDP.

One epoch = the training queries in a seeded random order, processed in chunks of ``cache_refresh``: before
each chunk the descriptors of the whole training database and of the chunk's queries are recomputed (the
cache, paper appendix), the chunk's tuples are mined from it, then trained on in batches of
``batch_size`` tuples. Every random choice is drawn from a generator seeded by (seed, epoch, chunk, rank), and
a checkpoint stores the current chunk's mined tuples and the position in them, so a run stopped at any step
and resumed gives the same weights as an uninterrupted one (tested on CPU).

Distributed (launched by ``torchrun``): the cache is computed sharded (each rank a strided part, then
all-gathered), so every rank mines from the same full cache; each rank mines and trains the queries
``chunk[rank::world]``; the previous hard negatives and the tuples are all-gathered so that rank 0's
checkpoint is complete. Each rank runs the same number of steps per chunk (the smallest count of any rank),
as DDP needs.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from evprep.atomic import write_text_atomic
from evprep.errors import ConfigError, ShardError
from evprep.shards import ShardSet
from evvpr.checkpoint import checkpoint_config, load_checkpoint, save_checkpoint
from evvpr.config import Config, apply_values, resolve_from_manifest, to_toml
from evvpr.data import Augment, IndexSubset, ShardDataset, Tuple, TupleDataset, collate_samples, collate_tuples
from evvpr.evaluate import compute_descriptors, recall_table
from evvpr.losses import batch_loss
from evvpr.mining import Miner, neighbours_within, plan_chunks
from evvpr.models import EventVPRNet

METRIC_FIELDS = ["kind", "step", "epoch", "loss", "lr", "R@1", "R@5", "R@10", "R@20", "tuples", "skipped_queries",
                 "elapsed_s", "samples_per_s", "data_wait_s"]


# -- distributed helpers ------------------------------------------------------------------------
@dataclass(frozen=True)
class World:
    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_world(device_name: str) -> World:
    """Join the process group when launched by torchrun (WORLD_SIZE > 1): gloo on CPU, nccl on CUDA."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size <= 1:
        return World()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_name == "cuda" else "gloo")
    return World(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def gather_objects(world: World, obj: Any) -> list[Any]:
    if not world.distributed:
        return [obj]
    out: list[Any] = [None] * world.size
    dist.all_gather_object(out, obj)
    return out


def barrier(world: World) -> None:
    if world.distributed:
        dist.barrier()


def sync_buffers(model: nn.Module, world: World) -> None:
    """Copy rank 0's buffers (BatchNorm running statistics) to every rank. DDP broadcasts them before each
    training forward, but each rank's own forward then updates them with its own batch, so after training
    steps the ranks' eval-mode networks differ unless synchronised."""
    if world.distributed:
        for buffer in model.buffers():
            dist.broadcast(buffer, src=0)


def sharded_descriptors(model: nn.Module, dataset: ShardDataset, rows: np.ndarray, world: World, config: Config,
                        device: torch.device, progress: bool, desc: str) -> np.ndarray:
    """Descriptors of ``rows``, each rank computing rows[rank::world], gathered back into order."""
    sync_buffers(model, world)
    mine = rows[world.rank::world.size]
    part = compute_descriptors(model, dataset, mine, batch_size=config.train.cache_batch_size, device=device,
                               num_workers=config.train.num_workers, progress=progress and world.main, desc=desc,
                               amp=config.train.amp)
    if not world.distributed:
        return part
    parts = gather_objects(world, part)
    dim = max(p.shape[1] for p in parts if p.size) if any(p.size for p in parts) else 0
    out = np.empty((len(rows), dim), dtype=np.float32)
    for r, p in enumerate(parts):
        if p.size:
            out[r::world.size] = p
    return out


# -- the data a run needs ---------------------------------------------------------------------------
@dataclass
class TrainData:
    shards: ShardSet
    dataset: ShardDataset
    db_rows: np.ndarray  # shard rows of the training database
    query_rows: np.ndarray  # shard rows of the training queries that have a potential positive
    positives: list[np.ndarray]  # per training query, database positions within λ
    not_negatives: list[np.ndarray]  # per training query, database positions within δ
    skipped_queries: int  # training queries without a potential positive (never mined)
    val_db_rows: np.ndarray
    val_query_rows: np.ndarray
    validation: str


def prepare_data(shards: ShardSet, config: Config) -> TrainData:
    bins = shards.bins
    frames = config.model.representation == "frames"
    if frames and not shards.has_frames:
        raise ConfigError("the frames representation needs shards written with frames", path=shards.directory)
    train = (bins["split"] == "train").to_numpy()
    role = bins["role"].to_numpy()
    db_rows = np.flatnonzero(train & (role == 0))
    all_queries = np.flatnonzero(train & (role == 1))
    if len(db_rows) == 0 or len(all_queries) == 0:
        raise ShardError(f"the train split needs database and query bins; it has {len(db_rows)} database and "
                         f"{len(all_queries)} query bins", path=shards.directory)
    xy = bins[["easting", "northing"]].to_numpy(dtype=np.float64)
    mining = config.mining
    assert mining.lambda_m is not None and mining.delta_m is not None
    val_queries = np.empty(0, dtype=np.int64)
    val_db = np.empty(0, dtype=np.int64)
    if config.train.validation == "train-holdout" and config.train.val_fraction > 0:
        rng = np.random.default_rng([config.train.seed, 7])
        n_val = max(1, int(round(config.train.val_fraction * len(all_queries))))
        if n_val >= len(all_queries):
            raise ConfigError(f"val_fraction leaves no training query ({len(all_queries)} queries)",
                              where="train.val_fraction")
        picked = np.zeros(len(all_queries), dtype=bool)
        picked[rng.choice(len(all_queries), size=n_val, replace=False)] = True
        val_queries, all_queries = all_queries[picked], all_queries[~picked]
        val_db = db_rows
    elif config.train.validation == "test":
        test = (bins["split"] == "test").to_numpy()
        val_db, val_queries = np.flatnonzero(test & (role == 0)), np.flatnonzero(test & (role == 1))
        if len(val_db) == 0 or len(val_queries) == 0:
            raise ShardError("validation on the test split needs test database and query bins",
                             path=shards.directory)
    positives = neighbours_within(xy[all_queries], xy[db_rows], mining.lambda_m)
    keep = np.array([len(p) > 0 for p in positives], dtype=bool)
    if not keep.any():
        raise ShardError(f"no training query has a database bin within λ = {mining.lambda_m:g} m",
                         path=shards.directory)
    query_rows = all_queries[keep]
    positives = [p for p, k in zip(positives, keep, strict=True) if k]
    not_negatives = neighbours_within(xy[query_rows], xy[db_rows], mining.delta_m)
    return TrainData(shards, ShardDataset(shards, frames=frames), db_rows, query_rows, positives, not_negatives,
                     int((~keep).sum()), val_db, val_queries, config.train.validation)


# -- model and optimisation ---------------------------------------------------------------------------
def build_model(config: Config, sensor_size: tuple[int, int]) -> EventVPRNet:
    return EventVPRNet(config.model, sensor_size)


@torch.no_grad()
def init_netvlad(model: EventVPRNet, data: TrainData, config: Config, device: torch.device,
                 progress: bool = False) -> float:
    """k-means on about ``kmeans_samples`` local descriptors, ``kmeans_per_bin`` from each sampled training
    database bin [ref]; returns the NetVLAD α."""
    rng = np.random.default_rng([config.train.seed, 11])
    per_bin = config.train.kmeans_per_bin
    n_bins = min(len(data.db_rows), math.ceil(config.train.kmeans_samples / per_bin))
    rows = np.sort(rng.choice(data.db_rows, size=n_bins, replace=False))
    model.eval()
    loader = DataLoader(IndexSubset(data.dataset, rows), batch_size=config.train.cache_batch_size,
                        num_workers=config.train.num_workers, collate_fn=collate_samples)
    samples: list[np.ndarray] = []
    for batch in tqdm(loader, desc="k-means descriptors", disable=not progress, leave=False, unit="batch"):
        feats = model.local_features(batch.to(device)).float()  # (B, D, h, w)
        feats = feats.flatten(2).transpose(1, 2).cpu().numpy()  # (B, M, D)
        for f in feats:
            take = rng.choice(len(f), size=per_bin, replace=len(f) < per_bin)
            samples.append(f[take])
    model.train()
    descriptors = np.concatenate(samples)
    if len(descriptors) < model.netvlad.clusters:
        raise ConfigError(f"k-means needs at least {model.netvlad.clusters} local descriptors, the training "
                          f"database gives {len(descriptors)}; lower model.clusters or raise train.kmeans_per_bin")
    return model.netvlad.init_from_descriptors(descriptors, seed=config.train.seed)


def build_optimiser(model: nn.Module, config: Config) -> tuple[torch.optim.Optimizer, Any]:
    params = [p for p in model.parameters() if p.requires_grad]
    t = config.train
    if t.optimizer == "adam":
        optimiser: torch.optim.Optimizer = torch.optim.Adam(params, lr=t.lr, weight_decay=t.weight_decay)
    else:
        optimiser = torch.optim.SGD(params, lr=t.lr, momentum=t.momentum, weight_decay=t.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimiser, step_size=t.lr_step_epochs, gamma=t.lr_gamma)
    return optimiser, scheduler


# -- run state ------------------------------------------------------------------------------------
@dataclass
class RunState:
    epoch: int = 0
    chunk: int = 0
    chunk_step: int = 0  # steps of this chunk already run (the same on every rank)
    step: int = 0
    chunk_steps: int = 0  # steps every rank runs in this chunk
    tuples: list[list[list[int]]] = field(default_factory=list)  # per rank: [query, positive, *negatives] rows
    skipped: int = 0  # queries of this chunk without a violating negative
    previous: dict[int, list[int]] = field(default_factory=dict)  # query row → previous hard-negative rows
    best_r5: float = -1.0
    best_epoch: int = -1
    bad_epochs: int = 0
    finished: bool = False
    stop_reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunState:
        state = cls(**{k: data[k] for k in cls.__dataclass_fields__ if k in data})
        state.previous = {int(k): list(v) for k, v in state.previous.items()}
        return state


class MetricsLog:
    """``metrics.csv``: appended and flushed row by row; on resume, rows after the checkpoint's step go."""

    def __init__(self, path: Path, resume_step: int | None, tensorboard: bool):
        self.path = path
        if resume_step is not None and path.exists():
            with path.open(newline="", encoding="utf-8") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
            tmp = path.with_name(path.name + ".partial")
            with tmp.open("w", newline="", encoding="utf-8") as f:
                writer = csv.DictWriter(f, fieldnames=METRIC_FIELDS)
                writer.writeheader()
                writer.writerows(rows)
            os.replace(tmp, path)
        else:
            with path.open("w", newline="", encoding="utf-8") as f:
                csv.DictWriter(f, fieldnames=METRIC_FIELDS).writeheader()
        self.writer = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise ConfigError("train.tensorboard needs the tensorboard package (pip install tensorboard)") from None
            self.writer = SummaryWriter(str(path.parent / "tensorboard"))

    def write(self, row: dict[str, Any]) -> None:
        with self.path.open("a", newline="", encoding="utf-8") as f:
            csv.DictWriter(f, fieldnames=METRIC_FIELDS).writerow(
                {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        if self.writer is not None:
            for key in ("loss", "lr", "R@1", "R@5", "R@10", "R@20", "samples_per_s"):
                if row.get(key) not in (None, ""):
                    self.writer.add_scalar(f"{row['kind']}/{key}", float(row[key]), int(row["step"]))
            self.writer.flush()


@dataclass(frozen=True)
class FitResult:
    run_dir: Path
    steps: int
    epochs_done: int
    best_r5: float
    stop_reason: str


def _payload(model: nn.Module, optimiser: torch.optim.Optimizer, scheduler: Any, state: RunState, config: Config,
             sensor_size: tuple[int, int], world: World) -> dict[str, Any]:
    rng = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()  # type: ignore[assignment]
    return {"config": config.to_dict(), "model": model.state_dict(), "optimizer": optimiser.state_dict(),
            "scheduler": scheduler.state_dict(), "state": state.to_dict(), "rng": rng,
            "sensor_size": list(sensor_size), "world_size": world.size}


def fit(shard_dir: Path, run_dir: Path, config: Config | None, *, resume: bool = False,
        resume_changes: dict[str, Any] | None = None, device_name: str = "cpu", progress: bool = True,
        log: Callable[[str], None] = lambda line: None) -> FitResult:
    """Train a new run in ``run_dir`` with ``config``, or resume it (``resume=True``: the run's own
    configuration, with ``resume_changes`` — only ``epochs`` and ``max_steps`` — applied to its train section)."""
    if device_name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda, but torch sees no CUDA device")
    world = init_world(device_name)
    if not world.main:
        log = lambda line: None  # noqa: E731 - one process speaks for the run
    try:
        return _fit(shard_dir, run_dir, config, resume, resume_changes, device_name, progress, log, world)
    finally:
        if world.distributed and dist.is_initialized():
            dist.destroy_process_group()


def _fit(shard_dir: Path, run_dir: Path, config: Config | None, resume: bool, resume_changes: dict[str, Any] | None,
         device_name: str, progress: bool, log: Callable[[str], None], world: World) -> FitResult:
    device = torch.device(f"cuda:{world.local_rank}" if device_name == "cuda" else "cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    run_dir = Path(run_dir)
    last_path = run_dir / "last.pt"
    checkpoint = None
    if resume:
        if not last_path.is_file():
            raise ConfigError("nothing to resume: the run directory has no last.pt", path=run_dir)
        checkpoint = load_checkpoint(last_path)
        saved = checkpoint_config(checkpoint)
        # only how long to train may change on resume; everything else is the run's own configuration
        changes = dict(resume_changes or {})
        unknown = set(changes) - {"epochs", "max_steps"}
        if unknown:
            raise ConfigError(f"only train.epochs and train.max_steps may change on resume, not train.{min(unknown)}")
        config = apply_values(saved, {"train": changes}, origin="--set") if changes else saved
    elif config is None:
        raise ValueError("a new run needs a configuration")
    elif last_path.exists():
        raise ConfigError("the run directory already has a checkpoint; pass --resume to continue it or choose "
                          "another --out", path=run_dir)

    shards = ShardSet(shard_dir, verify=world.main)
    barrier(world)
    config = resolve_from_manifest(config, shards.thresholds)
    data = prepare_data(shards, config)
    if world.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(run_dir / "config.toml", to_toml(config))

    torch.manual_seed(config.train.seed)
    model = build_model(config, shards.sensor_size).to(device)
    state = RunState()
    optimiser, scheduler = build_optimiser(model, config)
    if checkpoint is not None:
        model.load_state_dict(checkpoint["model"])
        optimiser.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
        state = RunState.from_dict(checkpoint["state"])
        torch.set_rng_state(checkpoint["rng"]["torch"])
        if "cuda" in checkpoint["rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(checkpoint["rng"]["cuda"])
        if checkpoint.get("world_size") != world.size and state.tuples:
            # the stored tuples were split for another number of processes: mine this chunk again
            state.tuples, state.chunk_step, state.chunk_steps = [], 0, 0
        log(f"resumed {run_dir} at step {state.step} ({state.epoch} epochs done)")
    elif world.main:
        alpha = init_netvlad(model, data, config, device, progress)
        log(f"NetVLAD initialised by k-means: K = {config.model.clusters}, alpha = {alpha:.2f}")
    train_model: nn.Module = model
    if world.distributed:
        train_model = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    metrics = MetricsLog(run_dir / "metrics.csv", state.step if checkpoint else None,
                         config.train.tensorboard) if world.main else None

    def save(name: str) -> None:
        if world.main:
            save_checkpoint(run_dir / name, _payload(model, optimiser, scheduler, state, config, shards.sensor_size,
                                                     world))

    if state.finished:
        log(f"run already finished ({state.stop_reason}); nothing to do")
        return FitResult(run_dir, state.step, state.epoch, state.best_r5, state.stop_reason)

    t = config.train
    mining = config.mining
    amp = t.amp and device.type == "cuda"
    db_index = {int(r): i for i, r in enumerate(data.db_rows)}
    query_index = {int(r): i for i, r in enumerate(data.query_rows)}
    started = time.perf_counter()
    loss_sum, loss_count, samples_done, data_wait = 0.0, 0, 0, 0.0
    window_start = time.perf_counter()
    stop = False

    while state.epoch < t.epochs and not stop:
        epoch_rng = np.random.default_rng([t.seed, state.epoch])
        order = epoch_rng.permutation(data.query_rows)
        if t.queries_per_epoch:
            order = order[:t.queries_per_epoch]
        chunks = plan_chunks(order, mining.cache_refresh)
        bar = tqdm(total=sum(math.ceil(len(c) / world.size) for c in chunks), desc=f"epoch {state.epoch + 1}",
                   disable=not (progress and world.main), unit="query", leave=False)
        epoch_losses: list[float] = []
        while state.chunk < len(chunks):
            chunk = chunks[state.chunk]
            if not state.tuples:
                state.tuples, state.skipped = _mine_chunk(model, data, chunk, db_index, query_index, state, config,
                                                          world, device, progress)
                local = len(state.tuples[world.rank])
                steps = math.ceil(local / t.batch_size)
                if world.distributed:
                    counts = gather_objects(world, steps)
                    steps = min(counts)
                state.chunk_steps, state.chunk_step = steps, 0
                save("last.pt")
            mine_tuples = [Tuple(r[0], r[1], tuple(r[2:])) for r in state.tuples[world.rank]]
            end = min(len(mine_tuples), state.chunk_steps * t.batch_size)
            start = state.chunk_step * t.batch_size
            jitter = Augment(t.augment_shift_px, t.augment_drop)
            tuples = TupleDataset(data.dataset, mine_tuples[start:end], jitter,
                                  seed=[t.seed, state.epoch, state.chunk, world.rank], first=start)
            loader = DataLoader(tuples, batch_size=t.batch_size,
                                shuffle=False, num_workers=t.num_workers, collate_fn=collate_tuples)
            train_model.train()
            fetch_start = time.perf_counter()
            for tuple_batch in loader:
                data_wait += time.perf_counter() - fetch_start
                batch = tuple_batch.batch.to(device)
                with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=amp):
                    descriptors = train_model(batch)
                loss = batch_loss(descriptors.float(), tuple_batch.negatives, mining.margin, mining.distance)
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                if t.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
                optimiser.step()
                state.step += 1
                state.chunk_step += 1
                bar.update(len(tuple_batch.negatives))
                loss_sum += float(loss.detach())
                loss_count += 1
                epoch_losses.append(float(loss.detach()))
                samples_done += batch.batch_size
                if world.main and metrics is not None and state.step % t.log_every == 0:
                    elapsed = time.perf_counter() - window_start
                    metrics.write({"kind": "train", "step": state.step, "epoch": state.epoch + 1,
                                   "loss": loss_sum / max(loss_count, 1), "lr": optimiser.param_groups[0]["lr"],
                                   "tuples": len(mine_tuples), "skipped_queries": state.skipped,
                                   "elapsed_s": time.perf_counter() - started,
                                   "samples_per_s": samples_done * world.size / max(elapsed, 1e-9),
                                   "data_wait_s": data_wait})
                    loss_sum, loss_count, samples_done, data_wait = 0.0, 0, 0, 0.0
                    window_start = time.perf_counter()
                if t.checkpoint_every and state.step % t.checkpoint_every == 0:
                    save("last.pt")
                if t.max_steps and state.step >= t.max_steps:
                    stop = True
                    break
                fetch_start = time.perf_counter()
            if stop:
                # the chunk is finished if every planned step ran; else resume continues inside it
                if state.chunk_step >= state.chunk_steps:
                    state.chunk, state.tuples, state.chunk_step = state.chunk + 1, [], 0
                state.stop_reason = f"max_steps = {t.max_steps} reached"
                break
            state.chunk, state.tuples, state.chunk_step = state.chunk + 1, [], 0
        bar.close()
        if stop and state.chunk < len(chunks):
            save("last.pt")
            break
        # the epoch is complete
        scheduler.step()
        epoch_loss = float(np.mean(epoch_losses)) if epoch_losses else float("nan")
        recalls = _validate(model, data, config, world, device, progress)
        state.epoch += 1
        state.chunk = 0
        lr = scheduler.get_last_lr()[0]
        line = f"epoch {state.epoch}/{t.epochs}: step {state.step}, loss {epoch_loss:.4f}, lr {lr:.2e}"
        if recalls is not None:
            improved = recalls[5] > state.best_r5
            if improved:
                state.best_r5, state.best_epoch, state.bad_epochs = recalls[5], state.epoch, 0
            else:
                state.bad_epochs += 1
            line += ", val " + " ".join(f"R@{n} {v:.2f}" for n, v in recalls.items())
            if metrics is not None:
                metrics.write({"kind": "val", "step": state.step, "epoch": state.epoch, "lr": lr,
                               **{f"R@{n}": v for n, v in recalls.items()},
                               "elapsed_s": time.perf_counter() - started})
            if t.patience and state.bad_epochs >= t.patience:
                state.finished, state.stop_reason = True, f"early stop: no better R@5 for {t.patience} epochs"
            if improved:
                save("best.pt")
        else:
            save("best.pt")  # without validation the latest epoch is the best we know
        if state.epoch >= t.epochs and not state.finished:
            state.finished, state.stop_reason = True, f"{t.epochs} epochs done"
        save("last.pt")
        log(line)
        if state.finished:
            log(state.stop_reason)
            break
        if stop:
            break
    if metrics is not None and metrics.writer is not None:
        metrics.writer.close()
    barrier(world)
    return FitResult(run_dir, state.step, state.epoch, state.best_r5, state.stop_reason or "stopped")


def _mine_chunk(model: nn.Module, data: TrainData, chunk: np.ndarray, db_index: dict[int, int],
                query_index: dict[int, int], state: RunState, config: Config, world: World, device: torch.device,
                progress: bool) -> tuple[list[list[list[int]]], int]:
    """Refresh the cache (training database + this chunk's queries), mine this rank's part of the chunk and
    gather everyone's tuples and previous hard negatives. Returns (tuples per rank, queries without a violating
    negative, summed over ranks)."""
    mining = config.mining
    assert mining.random_negatives is not None and mining.hard_negatives is not None
    db_desc = sharded_descriptors(model, data.dataset, data.db_rows, world, config, device, progress, "cache: database")
    my_queries = chunk[world.rank::world.size]
    q_desc = compute_descriptors(model, data.dataset, my_queries, batch_size=config.train.cache_batch_size,
                                 device=device, num_workers=config.train.num_workers,
                                 progress=progress and world.main, desc="cache: queries", amp=config.train.amp)
    positions = [query_index[int(r)] for r in my_queries]
    previous = {query_index[q]: np.array([db_index[r] for r in rows], dtype=np.int64)
                for q, rows in state.previous.items() if q in query_index}
    miner = Miner(data.positives, data.not_negatives, len(data.db_rows),
                  mining.random_negatives, mining.hard_negatives, mining.margin, mining.violation, previous)
    rng = np.random.default_rng([config.train.seed, state.epoch, state.chunk, world.rank])
    tuples: list[list[int]] = []
    updates: dict[int, list[int]] = {}
    skipped = 0
    for k, qpos in enumerate(positions):
        mined = miner.mine(qpos, q_desc[k], db_desc, rng)
        updates[int(data.query_rows[qpos])] = [int(data.db_rows[n]) for n in mined.negatives]
        if len(mined.negatives) == 0:
            skipped += 1  # no violating negative: contributes no loss this epoch [ref]
            continue
        tuples.append([int(data.query_rows[qpos]), int(data.db_rows[mined.positive]),
                       *(int(data.db_rows[n]) for n in mined.negatives)])
    gathered = gather_objects(world, (tuples, updates, skipped))
    for _, upd, _ in gathered:
        state.previous.update(upd)
    return [g[0] for g in gathered], sum(g[2] for g in gathered)


@torch.no_grad()
def _validate(model: EventVPRNet, data: TrainData, config: Config, world: World, device: torch.device,
              progress: bool) -> dict[int, float] | None:
    if len(data.val_query_rows) == 0:
        return None
    assert config.eval.phi_m is not None
    db = sharded_descriptors(model, data.dataset, data.val_db_rows, world, config, device, progress, "val: database")
    queries = sharded_descriptors(model, data.dataset, data.val_query_rows, world, config, device, progress,
                                  "val: queries")
    xy = data.shards.bins[["easting", "northing"]].to_numpy(dtype=np.float64)
    table = recall_table(queries, db, xy[data.val_query_rows], xy[data.val_db_rows],
                         ["val"] * len(data.val_query_rows), config.eval.phi_m, (1, 5, 10, 20),
                         config.eval.no_positive)
    row = table.table[table.table["recording"] == "all"].iloc[0]
    return {n: float(row[f"R@{n}"]) for n in (1, 5, 10, 20)}
