"""`evprep prepare --scheduler` against a real Dask cluster of separate processes on 127.0.0.1 (a scheduler
and two workers), a worker killed mid-run, and a run interrupted with Ctrl-C and resumed."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.evprep.prepare.conftest import COPIES, Sample, shard_checksums

pytestmark = pytest.mark.slow(seconds=12)  # per test, measured under the 2-worker suite
REPO = Path(__file__).resolve().parents[3]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")  # workers import this checkout
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(procs: list[subprocess.Popen]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
    for proc in procs:
        proc.wait(timeout=30)


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[tuple[str, list[subprocess.Popen]]]:
    """``dask scheduler`` + two ``dask worker --no-nanny`` (one task at a time each): the worker PIDs are
    the processes that run the tasks, so killing one loses its task."""
    from distributed import Client

    address = f"tcp://127.0.0.1:{_free_port()}"
    logs = tmp_path / "cluster-logs"
    logs.mkdir()
    procs: list[subprocess.Popen] = []
    try:
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
             address.rsplit(":", 1)[1], "--no-dashboard"],
            env=_env(), stdout=subprocess.DEVNULL, stderr=open(logs / "scheduler.log", "w")))  # noqa: SIM115
        for k in range(2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1", "--no-nanny",
                 "--host", "127.0.0.1", "--name", f"w{k}", "--no-dashboard"],
                env=_env(), cwd=tmp_path, stdout=subprocess.DEVNULL,
                stderr=open(logs / f"worker{k}.log", "w")))  # noqa: SIM115
        with Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
        yield address, procs[1:]
    finally:
        _stop(procs)


def _prepare_process(args: list[object]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "evprep", "prepare", *map(str, args), "-q"], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_ledger(out: Path, proc: subprocess.Popen, timeout_s: float = 240) -> dict:
    """The ledger once it lists a converted recording (the run is then between recordings, or in one)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"prepare ended early ({proc.returncode}): {proc.communicate()}")
        try:
            ledger = json.loads((out / "prepare.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            ledger = {}
        if ledger.get("recordings"):
            return ledger
        time.sleep(0.05)
    pytest.fail("no recording converted in time")


def _check_complete(out: Path, sample: Sample, reference) -> None:
    names = sorted(f"day-{n}" for n in COPIES["robotcar"])
    ledger = json.loads((out / "prepare.json").read_text())
    assert sorted(ledger["recordings"]) == names
    assert ledger["failed"] == {}
    # Nothing lost, nothing twice, no temporary file of a killed attempt left behind.
    assert sorted(p.name for p in (out / "recordings").iterdir()) == [f"{n}.h5" for n in names]
    assert shard_checksums(out / "shards") == reference("robotcar")


def test_external_cluster_survives_a_killed_worker(cluster, sample: Sample, reference, tmp_path: Path):
    """Slow because: it starts a real Dask scheduler and two worker processes and kills one with SIGKILL mid-run;
    only a real worker process can die holding a task."""
    address, workers = cluster
    out = tmp_path / "out"
    proc = _prepare_process(["robotcar", sample.root("robotcar"), "-o", out, "--config", sample.config,
                             "--scheduler", address])
    try:
        ledger = _wait_for_ledger(out, proc)
        # The worker that finished first is now busy with its next traversal: kill it by its PID.
        first = next(iter(ledger["recordings"].values()))
        pid = int(first["worker"].rsplit(":", 1)[1])
        assert pid in [w.pid for w in workers]
        os.kill(pid, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stdout + stderr
    assert stdout.splitlines()[0].startswith(f"prepared {out}: {len(COPIES['robotcar'])} converted (")
    assert [w.poll() is not None for w in workers].count(True) == 1
    _check_complete(out, sample, reference)
    ran_on = {entry["worker"] for entry in json.loads((out / "prepare.json").read_text())["recordings"].values()}
    assert len(ran_on) == 2  # both workers converted something


def test_interrupted_run_resumes_to_the_same_result(sample: Sample, reference, tmp_path: Path):
    """Slow because: a real `python -m evprep prepare` process with its LocalCluster gets SIGINT mid-run and is
    rerun; only a real process shows exit 130 and a ledger that the rerun can trust."""
    out = tmp_path / "out"
    args = ["robotcar", sample.root("robotcar"), "-o", out, "--config", sample.config, "--workers", "1"]
    proc = _prepare_process(args)
    try:
        _wait_for_ledger(out, proc)
        proc.send_signal(signal.SIGINT)  # Ctrl-C between or during recordings
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    # The ledger is published after every recording, so the interrupt names the last complete output (or none).
    assert "Interrupted; partial output was removed." in stderr or "was complete; it is kept." in stderr, stderr
    done = json.loads((out / "prepare.json").read_text())["recordings"]
    assert 1 <= len(done) < len(COPIES["robotcar"])
    assert not (out / "shards" / "manifest.json").exists()

    rerun = _prepare_process(args)
    stdout, stderr = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, stdout + stderr
    first = stdout.splitlines()[0]
    assert first.startswith(f"prepared {out}: {len(COPIES['robotcar']) - len(done)} converted (")
    assert first.endswith(f", {len(done)} up to date, 0 failed")
    _check_complete(out, sample, reference)
