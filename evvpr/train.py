"""Training: NetVLAD k-means initialisation, cache → mining → triplet steps, validation, checkpoints, resume, DDP.

One epoch = the training queries in a seeded random order, processed in chunks of ``cache_refresh``: before
each chunk the descriptors of the whole training database and of the chunk's queries are recomputed (the
cache, paper appendix), the chunk's tuples are mined from it, then trained on in batches of
``batch_size`` tuples. Every random choice is drawn from a generator seeded by (seed, epoch, chunk, rank), and
a checkpoint stores the current chunk's mined tuples and the position in them, so a run stopped at any step
and resumed gives the same weights as an uninterrupted one (tested on CPU).

The loop reads like torchvision's reference scripts: :func:`fit` → :func:`start_or_resume` (the run's
configuration, data, model, optimiser, restored or new) → :func:`train_one_epoch` (chunks: :func:`start_chunk`
mines, :func:`train_steps` trains) → :func:`end_of_epoch` (validation, early stopping, checkpoints).

Distributed (launched by ``torchrun``): the cache is computed sharded (each rank a strided part, then
all-gathered), so every rank mines from the same full cache; each rank mines and trains the queries
``chunk[rank::world]``; the previous hard negatives and the tuples are all-gathered so that rank 0's
checkpoint is complete. Each rank runs the same number of steps per chunk (the smallest count of any rank),
as DDP needs.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from evprep.atomic import atomic_path, output_lock, write_text_atomic
from evprep.errors import CheckpointError, ConfigError, OutputError, ShardError
from evprep.shards import ShardSet
from evvpr.checkpoint import (
    RunState,
    check_shard_identity,
    checkpoint_config,
    load_checkpoint,
    non_finite_tensors,
    restore_training,
    save_checkpoint,
    shard_identity,
    training_payload,
)
from evvpr.config import Config, apply_values, resolve_from_manifest, to_toml
from evvpr.data import (
    Augment,
    IndexSubset,
    ShardDataset,
    TrainingTuple,
    TupleBatch,
    TupleDataset,
    collate_samples,
    collate_tuples,
    open_shards,
)
from evvpr.distributed import (
    World,
    any_rank,
    barrier,
    close_world,
    gather_objects,
    init_world,
    sync_buffers,
    torch_device,
)
from evvpr.errors import DivergedError
from evvpr.evaluate import compute_descriptors, recall_table
from evvpr.losses import batch_loss
from evvpr.mining import Miner, neighbours_within, plan_chunks
from evvpr.models import EventVPRNet
from evvpr.threads import set_threads

METRIC_FIELDS = ["kind", "step", "epoch", "loss", "lr", "R@1", "R@5", "R@10", "R@20", "tuples", "skipped_queries",
                 "elapsed_s", "samples_per_s", "data_wait_s"]
RESUME_CHANGES = ("epochs", "max_steps")  # the train keys a resume may change: how long to train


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


def seeded_model(config: Config, sensor_size: tuple[int, int], device: torch.device) -> EventVPRNet:
    """The network as every run starts it, seeded with train.seed (so :func:`init_run` builds the same one)."""
    torch.manual_seed(config.train.seed)
    return build_model(config, sensor_size).to(device)


def write_run_config(run_dir: Path, config: Config) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(run_dir / "config.toml", to_toml(config))


@dataclass(frozen=True)
class InitResult:
    checkpoint: Path
    clusters: int
    alpha: float


def init_run(shard_dir: Path, run_dir: Path, config: Config, *, device_name: str = "cpu",
             progress: bool = False, threads: int | None = None) -> InitResult:
    """``run_dir/init.pt`` (and the resolved ``config.toml``): the network as :func:`fit` starts it — the same
    seeding and order, so its weights equal a run's step-0 weights: random backbone (or model.weights), NetVLAD
    initialised by k-means on training database bins. The untrained baseline for evaluation."""
    device = torch_device(device_name)
    set_threads(config.train.threads if threads is None else threads)
    shards = open_shards(shard_dir)
    config = resolve_from_manifest(config, shards.thresholds)
    data = prepare_data(shards, config)
    model = seeded_model(config, shards.sensor_size, device)
    alpha = init_netvlad(model, data, config, device, progress)
    write_run_config(run_dir, config)
    path = run_dir / "init.pt"
    save_checkpoint(path, {"config": config.to_dict(), "model": model.state_dict(),
                           "sensor_size": list(shards.sensor_size), "state": {"step": 0}})
    return InitResult(path, config.model.clusters, alpha)


# -- the run's log --------------------------------------------------------------------------------
class MetricsLog:
    """``metrics.csv``: appended and flushed row by row; on resume, rows after the checkpoint's step go."""

    def __init__(self, path: Path, resume_step: int | None, tensorboard: bool):
        self.path = path
        kept: list[dict[str, str]] = []
        if resume_step is not None and path.exists():
            with path.open(newline="", encoding="utf-8") as f:
                kept = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        with atomic_path(path) as tmp, tmp.open("w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=METRIC_FIELDS)
            writer.writeheader()
            writer.writerows(kept)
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

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


@dataclass
class Throughput:
    """Mean loss, samples per second and time spent waiting for data since the last train row of the log."""

    loss_sum: float = 0.0
    steps: int = 0
    samples: int = 0
    data_wait: float = 0.0
    since: float = field(default_factory=time.perf_counter)

    def add(self, loss: float, samples: int) -> None:
        self.loss_sum += loss
        self.steps += 1
        self.samples += samples

    def row(self, world_size: int) -> dict[str, float]:
        elapsed = time.perf_counter() - self.since
        return {"loss": self.loss_sum / max(self.steps, 1), "data_wait_s": self.data_wait,
                "samples_per_s": self.samples * world_size / max(elapsed, 1e-9)}


# -- one run --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FitResult:
    run_dir: Path
    steps: int
    epochs_done: int
    best_r5: float
    stop_reason: str


@dataclass
class TrainingRun:
    """What the loop of one run works with, in each process."""

    run_dir: Path
    config: Config
    data: TrainData
    world: World
    device: torch.device
    model: EventVPRNet
    train_model: nn.Module  # the model, or its DistributedDataParallel wrapper
    optimiser: torch.optim.Optimizer
    scheduler: Any
    state: RunState
    metrics: MetricsLog | None  # rank 0 only
    progress: bool
    log: Callable[[str], None]
    data_identity: dict[str, Any] = field(default_factory=dict)  # the shards, stored in every checkpoint
    saved_step: int | None = None  # step of the last.pt on disk, when this process wrote or read it
    started: float = field(default_factory=time.perf_counter)
    throughput: Throughput = field(default_factory=Throughput)
    db_index: dict[int, int] = field(init=False)  # shard row → training database position
    query_index: dict[int, int] = field(init=False)  # shard row → training query position

    def __post_init__(self) -> None:
        self.db_index = {int(r): i for i, r in enumerate(self.data.db_rows)}
        self.query_index = {int(r): i for i, r in enumerate(self.data.query_rows)}

    def save(self, name: str) -> None:
        """``run_dir/name`` from rank 0 (every rank holds the same weights and, after the gathers, state). Weights
        holding a NaN or infinity are never saved: every rank checks (the same weights), and all stop."""
        poisoned = non_finite_tensors(self.model.state_dict())
        if poisoned:
            self.diverged(f"the weights hold NaN or infinite values ({', '.join(poisoned[:3])})", self.state.step)
        if self.world.main:
            save_checkpoint(self.run_dir / name, training_payload(
                self.model, self.optimiser, self.scheduler, self.state, self.config, self.data.shards.sensor_size,
                self.world.size, self.data_identity))
        if name == "last.pt":
            self.saved_step = self.state.step

    def diverged(self, what: str, step: int) -> None:
        """Stop the run: ``what`` went non-finite at optimiser step ``step`` (counted from 1); nothing more is
        saved."""
        last = self.run_dir / "last.pt"
        good = (f"last good checkpoint: {last} (step {self.saved_step})" if self.saved_step is not None
                else "no checkpoint was written")
        raise DivergedError(f"{what}; training stopped without saving, {good}", path=self.run_dir,
                            where=f"step {step} (epoch {self.state.epoch + 1})")


def fit(shard_dir: Path, run_dir: Path, config: Config | None, *, resume: bool = False,
        resume_changes: dict[str, Any] | None = None, changes_origin: str = "resume changes",
        device_name: str = "cpu", progress: bool = True, log: Callable[[str], None] = lambda line: None,
        threads: int | None = None) -> FitResult:
    """Train a new run in ``run_dir`` with ``config``, or resume it (``resume=True``: the run's own
    configuration, with ``resume_changes`` — only ``epochs`` and ``max_steps`` — applied to its train section;
    ``changes_origin`` names where they came from in error messages). ``threads``: CPU threads (None = the
    configuration's train.threads, 0 = automatic, see evvpr/threads.py)."""
    torch_device(device_name)  # refuse a missing GPU before joining a process group
    world = init_world(device_name)
    if not world.main:
        log = lambda line: None  # noqa: E731 - one process speaks for the run
    try:
        with run_lock(Path(run_dir), world):
            run = start_or_resume(shard_dir, Path(run_dir), config, resume=resume, resume_changes=resume_changes,
                                  changes_origin=changes_origin, device_name=device_name, progress=progress, log=log,
                                  world=world, threads=threads)
            if run.state.finished:
                log(f"run already finished ({run.state.stop_reason}); nothing to do")
                return FitResult(run.run_dir, run.state.step, run.state.epoch, run.state.best_r5,
                                 run.state.stop_reason)
            return train_epochs(run)
    finally:
        close_world(world)


@contextmanager
def run_lock(run_dir: Path, world: World) -> Iterator[None]:
    """An exclusive lock on the run directory (``.<run>.lock`` beside it) for the whole training: a second
    ``train`` into the same run, or a ``--resume`` while it trains, is refused instead of interleaving
    checkpoints. Rank 0 takes it and every rank learns whether it did, so that a refused torchrun job stops
    on all ranks rather than leaving the others waiting in a collective."""
    refusal: OutputError | None = None
    with ExitStack() as stack:
        if world.main:
            try:
                run_dir.parent.mkdir(parents=True, exist_ok=True)
                stack.enter_context(output_lock(run_dir))
            except OutputError as err:
                refusal = err
        refused = gather_objects(world, refusal is not None)[0]
        if refusal is not None:
            raise refusal
        if refused:
            raise OutputError("rank 0 could not lock the run directory", path=run_dir)
        yield


def train_epochs(run: TrainingRun) -> FitResult:
    """Epochs until train.epochs, early stopping or train.max_steps; every process runs the same loop."""
    state = run.state
    while state.epoch < run.config.train.epochs:
        epoch = train_one_epoch(run)
        if not epoch.complete:
            run.save("last.pt")  # stopped inside the epoch: a resume continues there
            break
        end_of_epoch(run, epoch.losses)
        if state.finished or epoch.stopped:
            break
    if run.metrics is not None:
        run.metrics.close()
    barrier(run.world)
    return FitResult(run.run_dir, state.step, state.epoch, state.best_r5, state.stop_reason or "stopped")


def run_config(run_dir: Path, config: Config | None, resume: bool, resume_changes: dict[str, Any] | None,
               changes_origin: str) -> tuple[Config, dict[str, Any] | None]:
    """The configuration of the run and, when resuming, its last.pt."""
    last_path = run_dir / "last.pt"
    if resume:
        if not last_path.is_file():
            raise CheckpointError("nothing to resume: the run directory has no last.pt", path=run_dir)
        checkpoint = load_checkpoint(last_path)
        saved = checkpoint_config(checkpoint)
        # only how long to train may change on resume; everything else is the run's own configuration
        changes = dict(resume_changes or {})
        unknown = set(changes) - set(RESUME_CHANGES)
        if unknown:
            raise ConfigError(f"only train.epochs and train.max_steps may change on resume, not train.{min(unknown)}")
        return (apply_values(saved, {"train": changes}, origin=changes_origin) if changes else saved), checkpoint
    if config is None:
        raise ValueError("a new run needs a configuration")
    if last_path.exists():
        raise OutputError("the run directory already has a checkpoint", path=run_dir, fix="resume_or_out")
    return config, None


def start_or_resume(shard_dir: Path, run_dir: Path, config: Config | None, *, resume: bool,
                    resume_changes: dict[str, Any] | None, changes_origin: str, device_name: str, progress: bool,
                    log: Callable[[str], None], world: World, threads: int | None = None) -> TrainingRun:
    """Everything a run needs, restored from its last.pt, or new: the resolved config.toml written, the network
    seeded (random backbone or model.weights) and NetVLAD initialised by k-means."""
    device = torch_device(device_name, world.local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    config, checkpoint = run_config(run_dir, config, resume, resume_changes, changes_origin)
    set_threads(config.train.threads if threads is None else threads)
    shards = open_shards(shard_dir, verify=world.main)
    barrier(world)
    if checkpoint is not None:
        check_shard_identity(checkpoint, shards, run_dir / "last.pt")
    config = resolve_from_manifest(config, shards.thresholds)
    data = prepare_data(shards, config)
    if world.main:
        write_run_config(run_dir, config)
    model = seeded_model(config, shards.sensor_size, device)
    optimiser, scheduler = build_optimiser(model, config)
    if checkpoint is not None:
        state = restore_training(checkpoint, model, optimiser, scheduler, world.size)
        reopen_if_extended(state, config)
        log(f"resumed {run_dir} at step {state.step} ({state.epoch} epochs done)")
    else:
        state = RunState()
        if world.main:
            alpha = init_netvlad(model, data, config, device, progress)
            log(f"NetVLAD initialised by k-means: K = {config.model.clusters}, alpha = {alpha:.2f}")
    train_model: nn.Module = model
    if world.distributed:
        train_model = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    metrics = MetricsLog(run_dir / "metrics.csv", state.step if checkpoint is not None else None,
                         config.train.tensorboard) if world.main else None
    return TrainingRun(run_dir, config, data, world, device, model, train_model, optimiser, scheduler, state,
                       metrics, progress, log, shard_identity(shards),
                       saved_step=state.step if checkpoint is not None else None)


def reopen_if_extended(state: RunState, config: Config) -> None:
    """A run finished by its epoch count continues when resumed with more epochs (``--set train.epochs=N``);
    one stopped early (patience) stays stopped."""
    t = config.train
    early_stopped = t.patience > 0 and state.bad_epochs >= t.patience
    if state.finished and state.epoch < t.epochs and not early_stopped:
        state.finished, state.stop_reason = False, ""


# -- an epoch -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EpochProgress:
    losses: list[float]  # of the steps this process ran in the epoch
    stopped: bool  # train.max_steps was reached
    complete: bool  # every chunk of the epoch is trained


def train_one_epoch(run: TrainingRun) -> EpochProgress:
    """The epoch's queries in a seeded order, chunk by chunk from ``state.chunk`` on (mined, then trained)."""
    t, state = run.config.train, run.state
    order = np.random.default_rng([t.seed, state.epoch]).permutation(run.data.query_rows)
    if t.queries_per_epoch:
        order = order[:t.queries_per_epoch]
    chunks = plan_chunks(order, run.config.mining.cache_refresh)
    losses: list[float] = []
    stopped = False
    with tqdm(total=sum(math.ceil(len(c) / run.world.size) for c in chunks), desc=f"epoch {state.epoch + 1}",
              disable=not (run.progress and run.world.main), unit="query", leave=False) as bar:
        while state.chunk < len(chunks) and not stopped:
            if not state.tuples:
                start_chunk(run, chunks[state.chunk])
            stopped = train_steps(run, bar, losses)
            # a chunk is done when every planned step ran; else a resume continues inside it
            if not stopped or state.chunk_step >= state.chunk_steps:
                state.next_chunk()
    if stopped:
        state.stop_reason = f"max_steps = {t.max_steps} reached"
    return EpochProgress(losses, stopped, complete=state.chunk >= len(chunks))


def start_chunk(run: TrainingRun, chunk: np.ndarray) -> None:
    """Mine the chunk's tuples from a fresh cache and fix the number of steps every rank runs; checkpointed, so
    that a resume trains on exactly these tuples."""
    state = run.state
    state.tuples, state.skipped = _mine_chunk(run.model, run.data, chunk, run.db_index, run.query_index, state,
                                              run.config, run.world, run.device, run.progress)
    steps = math.ceil(len(state.tuples[run.world.rank]) / run.config.train.batch_size)
    if run.world.distributed:
        steps = min(gather_objects(run.world, steps))  # DDP: every rank the same number of steps
    state.chunk_steps, state.chunk_step = steps, 0
    run.save("last.pt")


def train_steps(run: TrainingRun, bar: tqdm, epoch_losses: list[float]) -> bool:
    """The step loop: this rank's tuples of the current chunk from ``state.chunk_step`` on, with the log rows
    and periodic checkpoints. True when train.max_steps stopped it."""
    t, state = run.config.train, run.state
    own_tuples = [TrainingTuple(r[0], r[1], tuple(r[2:])) for r in state.tuples[run.world.rank]]
    start, end = state.chunk_step * t.batch_size, min(len(own_tuples), state.chunk_steps * t.batch_size)
    tuples = TupleDataset(run.data.dataset, own_tuples[start:end], Augment(t.augment_shift_px, t.augment_drop),
                          seed=[t.seed, state.epoch, state.chunk, run.world.rank], first=start)
    loader = DataLoader(tuples, batch_size=t.batch_size, shuffle=False, num_workers=t.num_workers,
                        collate_fn=collate_tuples)
    run.train_model.train()
    fetch_start = time.perf_counter()
    for tuple_batch in loader:
        run.throughput.data_wait += time.perf_counter() - fetch_start
        loss = train_step(run, tuple_batch)
        state.step += 1
        state.chunk_step += 1
        bar.update(len(tuple_batch.negatives))
        epoch_losses.append(loss)
        run.throughput.add(loss, tuple_batch.batch.batch_size)
        if run.metrics is not None and state.step % t.log_every == 0:
            run.metrics.write({"kind": "train", "step": state.step, "epoch": state.epoch + 1,
                               "lr": run.optimiser.param_groups[0]["lr"], "tuples": len(own_tuples),
                               "skipped_queries": state.skipped, "elapsed_s": time.perf_counter() - run.started,
                               **run.throughput.row(run.world.size)})
            run.throughput = Throughput()
        if t.checkpoint_every and state.step % t.checkpoint_every == 0:
            run.save("last.pt")
        if t.max_steps and state.step >= t.max_steps:
            return True
        fetch_start = time.perf_counter()
    return False


def train_step(run: TrainingRun, tuple_batch: TupleBatch) -> float:
    """One optimiser step on a batch of tuples (bfloat16 autocast on CUDA with train.amp); returns its loss."""
    t, mining = run.config.train, run.config.mining
    batch = tuple_batch.batch.to(run.device)
    with torch.autocast(device_type=run.device.type, dtype=torch.bfloat16, enabled=t.amp and run.device.type == "cuda"):
        descriptors = run.train_model(batch)
    loss = batch_loss(descriptors.float(), tuple_batch.negatives, mining.margin, mining.distance)
    run.optimiser.zero_grad(set_to_none=True)
    loss.backward()
    # checked after backward: under DDP the gradients are all-reduced, so every rank sees a NaN gradient;
    # a loss is each rank's own, so whether any rank's loss is not finite is agreed on before anyone stops
    grads = [p.grad for p in run.model.parameters() if p.grad is not None]
    if t.grad_clip > 0:
        grad_norm = torch.nn.utils.clip_grad_norm_(run.model.parameters(), t.grad_clip)
    else:
        grad_norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])) \
            if grads else torch.zeros(())
    value = float(loss.detach())
    if any_rank(run.world, not math.isfinite(value), run.device):
        run.diverged(f"the loss is {value}" if not math.isfinite(value) else "the loss of another rank is not finite",
                     run.state.step + 1)
    if not bool(torch.isfinite(grad_norm)):
        run.diverged(f"the gradient norm is {float(grad_norm)}", run.state.step + 1)
    run.optimiser.step()
    return value


def end_of_epoch(run: TrainingRun, losses: list[float]) -> None:
    """Scheduler step, validation, early stopping, best.pt and last.pt, and the epoch's line in the log."""
    t, state = run.config.train, run.state
    run.scheduler.step()
    epoch_loss = float(np.mean(losses)) if losses else float("nan")
    recalls = _validate(run.model, run.data, run.config, run.world, run.device, run.progress)
    state.epoch += 1
    state.chunk = 0
    lr = run.scheduler.get_last_lr()[0]
    line = f"epoch {state.epoch}/{t.epochs}: step {state.step}, loss {epoch_loss:.4f}, lr {lr:.2e}"
    if recalls is not None:
        line += ", val " + " ".join(f"R@{n} {v:.2f}" for n, v in recalls.items())
        record_validation(run, recalls, lr)
    else:
        run.save("best.pt")  # without validation the latest epoch is the best we know
    if state.epoch >= t.epochs and not state.finished:
        state.finished, state.stop_reason = True, f"{t.epochs} epochs done"
    run.save("last.pt")
    run.log(line)
    if state.finished:
        run.log(state.stop_reason)


def record_validation(run: TrainingRun, recalls: dict[int, float], lr: float) -> None:
    """Log the recalls; best.pt when R@5 improved, an early stop after train.patience epochs without."""
    t, state = run.config.train, run.state
    improved = recalls[5] > state.best_r5
    if improved:
        state.best_r5, state.best_epoch, state.bad_epochs = recalls[5], state.epoch, 0
    else:
        state.bad_epochs += 1
    if run.metrics is not None:
        run.metrics.write({"kind": "val", "step": state.step, "epoch": state.epoch, "lr": lr,
                           **{f"R@{n}": v for n, v in recalls.items()},
                           "elapsed_s": time.perf_counter() - run.started})
    if t.patience and state.bad_epochs >= t.patience:
        state.finished, state.stop_reason = True, f"early stop: no better R@5 for {t.patience} epochs"
    if improved:
        run.save("best.pt")


# -- cache, mining and validation ---------------------------------------------------------------------
def sharded_descriptors(model: nn.Module, dataset: ShardDataset, rows: np.ndarray, world: World, config: Config,
                        device: torch.device, progress: bool, desc: str) -> np.ndarray:
    """Descriptors of ``rows``, each rank computing rows[rank::world], gathered back into order."""
    sync_buffers(model, world)
    own_rows = rows[world.rank::world.size]
    part = compute_descriptors(model, dataset, own_rows, batch_size=config.train.cache_batch_size, device=device,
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


def _mine_chunk(model: nn.Module, data: TrainData, chunk: np.ndarray, db_index: dict[int, int],
                query_index: dict[int, int], state: RunState, config: Config, world: World, device: torch.device,
                progress: bool) -> tuple[list[list[list[int]]], int]:
    """Refresh the cache (training database + this chunk's queries), mine this rank's part of the chunk and
    gather everyone's tuples and previous hard negatives. Returns (tuples per rank, queries without a violating
    negative, summed over ranks)."""
    mining = config.mining
    assert mining.random_negatives is not None and mining.hard_negatives is not None
    db_desc = sharded_descriptors(model, data.dataset, data.db_rows, world, config, device, progress, "cache: database")
    own_queries = chunk[world.rank::world.size]
    q_desc = compute_descriptors(model, data.dataset, own_queries, batch_size=config.train.cache_batch_size,
                                 device=device, num_workers=config.train.num_workers,
                                 progress=progress and world.main, desc="cache: queries", amp=config.train.amp)
    positions = [query_index[int(r)] for r in own_queries]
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
    row = table.overall
    return {n: float(row[f"R@{n}"]) for n in (1, 5, 10, 20)}
