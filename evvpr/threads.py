"""How many CPU threads torch uses: ``--threads N`` / ``train.threads`` (0 = automatic).

Automatic [ours]: the cores this process may run on (its CPU affinity, which container limits and
``taskset`` narrow, unlike ``os.cpu_count``), divided among the processes of a ``torchrun`` launch on this
machine; one inter-op thread (the model runs one operator at a time, so more only compete for the cores).
The OpenMP runtime is told not to spin while waiting (``OMP_WAIT_POLICY=PASSIVE``, set by the ``evvpr``
command before torch is imported, unless the environment sets it): a spinning thread burns a core that
another job on a shared machine needs, and several jobs spinning on the same cores is what made trainings
side by side many times slower than alone (pipelines/bench/bench_threads.py measures it). The thread count
is fixed, never derived from the current load, so that a run's arithmetic does not depend on its neighbours.
"""

from __future__ import annotations

import contextlib
import os

import torch

from evprep.errors import ConfigError


def available_cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


def automatic_threads() -> int:
    """The cores of this process, shared among the torchrun processes on this machine."""
    local_processes = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1))
    return max(1, available_cores() // local_processes)


def set_threads(requested: int, where: str = "--threads") -> int:
    """Use ``requested`` intra-op threads (0 = :func:`automatic_threads`) and one inter-op thread; returns the
    intra-op count."""
    if requested < 0:
        raise ConfigError(f"must be 0 (automatic) or a number of threads, got {requested}", where=where)
    threads = requested or automatic_threads()
    torch.set_num_threads(threads)
    # torch allows it only before the process's first parallel work (not in a second run of one process)
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(1)
    return threads
