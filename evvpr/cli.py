"""The ``evvpr`` command line: train, eval, embed (thin commands over the library)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from evprep.cli.common import ErrorReportingGroup, quiet_option
from evvpr import __version__


def config_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """``--config FILE.toml`` and repeatable ``--set SECTION.KEY=VALUE``, shared by train and init."""
    f = click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
                     help="Override one configuration value (repeatable), e.g. --set train.lr=1e-5.")(f)
    return click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path),
                        help="TOML configuration (e.g. pipelines/event_vpr.toml).")(f)


device_option = click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True,
                             help="Where the network runs (under torchrun: one process per GPU).")


def _shard_dir(path: Path) -> Path:
    from evprep.errors import ShardError

    if not path.is_dir():
        raise ShardError("no such shard directory", path=path)
    return path


def _torch_device(name: str):  # -> torch.device
    import torch

    from evprep.errors import ConfigError

    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda, but torch sees no CUDA device")
    return torch.device(name)


@click.group(cls=ErrorReportingGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="evvpr")
def main() -> None:
    """Train and evaluate Event-VPR on evprep shard directories."""


@main.command()
@click.argument("shards", type=click.Path(path_type=Path))
@click.option("--out", "run_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Run directory (config.toml, metrics.csv, last.pt, best.pt).")
@config_options
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last.pt.")
@device_option
@quiet_option
def train(shards: Path, run_dir: Path, config_file: Path | None, overrides: tuple[str, ...], resume: bool,
          device: str, quiet: bool) -> None:
    """Train Event-VPR on the train split of SHARDS."""
    from evprep.errors import ConfigError
    from evvpr.config import load_config, parse_override

    if resume and config_file is not None:
        raise ConfigError("--config cannot be combined with --resume: a resumed run keeps its own configuration "
                          "(only train.epochs and train.max_steps may be changed with --set)")
    changes: dict[str, object] = {}
    if resume:
        for text in overrides:
            section, key, value = parse_override(text)
            if (section, key) not in (("train", "epochs"), ("train", "max_steps")):
                raise ConfigError(f"--resume keeps the run's configuration; only train.epochs and train.max_steps "
                                  f"may be changed, not {section}.{key}")
            changes[key] = value
        config = None
    else:
        config = load_config(config_file, overrides)
    from evvpr.train import fit

    shard_dir = _shard_dir(shards)
    result = fit(shard_dir, run_dir, config, resume=resume, resume_changes=changes, device_name=device,
                 progress=not quiet, log=click.echo)
    if os.environ.get("RANK", "0") != "0":
        return  # under torchrun, rank 0 reports
    best = f", best val R@5 {result.best_r5:.2f}" if result.best_r5 >= 0 else ""
    click.echo(f"{result.run_dir}: {result.steps} steps, {result.epochs_done} epochs{best} ({result.stop_reason})")


@main.command("eval")
@click.argument("run", type=click.Path(path_type=Path))
@click.argument("shards", type=click.Path(path_type=Path))
@click.option("--split", type=click.Choice(["test", "train"]), default="test", show_default=True)
@click.option("-o", "--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Folder for recalls.csv, recalls.json, recall_at_n.png (default RUN/eval-SPLIT).")
@click.option("--phi", type=float, help="True-positive radius φ in metres (default: the run's, from the manifest).")
@click.option("--no-positive", type=click.Choice(["keep", "drop"]),
              help="Queries without a database bin within φ: keep as misses or drop (default: the run's).")
@click.option("--batch-size", type=click.IntRange(min=1), help="Bins per forward pass.")
@click.option("--database", type=click.Choice(["union", "per-recording"]), default="union", show_default=True,
              help="Retrieve among the whole split's database, or among the query recording's own database bins.")
@click.option("--exclude-same-recording", "exclude_s", type=click.FloatRange(min=0), metavar="SECONDS",
              help="Also report recalls with the database bins of the query's own recording within ±SECONDS "
                   "excluded (beside the paper's protocol).")
@device_option
@quiet_option
def eval_cmd(run: Path, shards: Path, split: str, out_dir: Path | None, phi: float | None, no_positive: str | None,
             batch_size: int | None, database: str, exclude_s: float | None, device: str, quiet: bool) -> None:
    """Recall@N, PR-AUC and R@100P of a trained run (RUN directory or checkpoint file) on a split of SHARDS."""
    from evprep.errors import ConfigError
    from evprep.shards import ShardSet
    from evvpr.evaluate import evaluate_shards_protocols, load_model, write_protocol_recalls

    torch_device = _torch_device(device)
    shard_set = ShardSet(_shard_dir(shards))
    model, config, ckpt = load_model(run, shard_set.sensor_size, torch_device)
    phi_m = phi if phi is not None else config.eval.phi_m
    if phi_m is None:
        phi_m = float(shard_set.thresholds["phi_m"])
    if phi_m <= 0:
        raise ConfigError(f"--phi must be positive, got {phi_m}")
    rule = no_positive or config.eval.no_positive
    results = evaluate_shards_protocols(model, shard_set, split, phi_m=phi_m, ns=config.eval.recall_n,
                                        no_positive=rule, batch_size=batch_size or config.eval.batch_size,
                                        device=torch_device, frames=config.model.representation == "frames",
                                        num_workers=config.train.num_workers, progress=not quiet,
                                        database=database, exclude_same_recording_s=exclude_s)
    if out_dir is None:
        out_dir = (run if run.is_dir() else ckpt.parent) / f"eval-{split}"
    write_protocol_recalls(results, out_dir, phi_m, rule)
    for result in results:
        if len(results) > 1:
            click.echo(f"-- {result.name}")
        click.echo(result.table.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    overall = results[0].table[results[0].table["recording"] == "all"].iloc[0]
    handling = "counted as misses" if rule == "keep" else "left out"
    click.echo(f"{ckpt} on {split}: {int(overall['queries'])} queries, {int(overall['without_positive'])} without a "
               f"database bin within {phi_m:g} m ({handling}); wrote {out_dir}")


@main.command()
@click.argument("run", type=click.Path(path_type=Path))
@click.argument("shards", type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="HDF5 file to write (descriptors.h5).")
@click.option("--split", type=click.Choice(["all", "train", "test"]), default="all", show_default=True)
@click.option("--batch-size", type=click.IntRange(min=1), help="Bins per forward pass.")
@click.option("--overwrite", is_flag=True, help="Replace the output if it exists.")
@device_option
@quiet_option
def embed(run: Path, shards: Path, output: Path, split: str, batch_size: int | None, overwrite: bool, device: str,
          quiet: bool) -> None:
    """Descriptors of every bin of SHARDS (with ids, positions, roles) for other tools."""
    from evprep.errors import ConfigError
    from evprep.shards import ShardSet
    from evvpr.config import to_toml
    from evvpr.data import ShardDataset
    from evvpr.evaluate import compute_descriptors, load_model, split_rows, write_embeddings

    if output.exists() and not overwrite:
        raise ConfigError("output exists; pass --overwrite to replace it", path=output)
    torch_device = _torch_device(device)
    shard_set = ShardSet(_shard_dir(shards))
    model, config, ckpt = load_model(run, shard_set.sensor_size, torch_device)
    rows = split_rows(shard_set.bins, split)
    dataset = ShardDataset(shard_set, frames=config.model.representation == "frames")
    descriptors = compute_descriptors(model, dataset, rows, batch_size=batch_size or config.eval.batch_size,
                                      device=torch_device, num_workers=config.train.num_workers,
                                      progress=not quiet, desc="descriptors")
    write_embeddings(output, descriptors, shard_set.bins.iloc[rows], checkpoint=ckpt, crs=shard_set.crs,
                     config_toml=to_toml(config))
    click.echo(f"{output}: {len(rows)} descriptors of dimension {descriptors.shape[1] if len(rows) else 0} "
               f"({split} split{'s' if split == 'all' else ''}) from {ckpt}")


@main.command("init")
@click.argument("shards", type=click.Path(path_type=Path))
@click.option("--out", "run_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for init.pt (and config.toml).")
@config_options
@device_option
@quiet_option
def init_cmd(shards: Path, run_dir: Path, config_file: Path | None, overrides: tuple[str, ...], device: str,
             quiet: bool) -> None:
    """Write RUN/init.pt: the network as `evvpr train` starts it (the untrained baseline for `evvpr eval`)."""
    import torch

    from evprep.atomic import write_text_atomic
    from evprep.shards import ShardSet
    from evvpr.checkpoint import save_checkpoint
    from evvpr.config import load_config, resolve_from_manifest, to_toml
    from evvpr.train import build_model, init_netvlad, prepare_data

    torch_device = _torch_device(device)
    shard_set = ShardSet(_shard_dir(shards))
    config = resolve_from_manifest(load_config(config_file, overrides), shard_set.thresholds)
    data = prepare_data(shard_set, config)
    # The same seeding and order as the start of a training run, so init.pt equals its step-0 weights:
    # random backbone (or model.weights), NetVLAD initialised by k-means on training database bins.
    torch.manual_seed(config.train.seed)
    model = build_model(config, shard_set.sensor_size).to(torch_device)
    alpha = init_netvlad(model, data, config, torch_device, progress=not quiet)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(run_dir / "config.toml", to_toml(config))
    path = run_dir / "init.pt"
    save_checkpoint(path, {"config": config.to_dict(), "model": model.state_dict(),
                           "sensor_size": list(shard_set.sensor_size), "state": {"step": 0}})
    click.echo(f"{path}: untrained network (NetVLAD by k-means: K = {config.model.clusters}, alpha = {alpha:.2f})")


# the baselines and the comparison table live in their own module (evvpr/cli_baselines.py)
from evvpr.cli_baselines import baseline, compare_cmd  # noqa: E402

main.add_command(baseline)
main.add_command(compare_cmd)

if __name__ == "__main__":
    main()
