"""EST forward + backward on 1 M events (CPU by default): the fast table formulation vs the direct one.

The direct formulation runs the kernel MLP once per event and time channel (N·C evaluations, as the EST
reference does); the table formulation evaluates the MLP on a dense grid over [−1, 1] and interpolates
linearly (evvpr/representations/est.py). Both run in the same process on the same events; the script prints
the median time of each and their ratio, plus the largest difference of the two grids.

    .venv/bin/python pipelines/bench/bench_est.py [--events 1000000] [--repeats 3] [--device cpu]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from evvpr.batch import EventBatch
from evvpr.representations.est import EST


def make_events(n: int, batch: int, width: int, height: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.stack([
        torch.randint(0, width, (n,), generator=g).float(),
        torch.randint(0, height, (n,), generator=g).float(),
        torch.rand(n, generator=g),
        torch.randint(0, 2, (n,), generator=g).float() * 2 - 1,
        torch.sort(torch.randint(0, batch, (n,), generator=g)).values.float(),
    ], dim=1)


def time_forward_backward(est: EST, batch: EventBatch, repeats: int) -> tuple[float, torch.Tensor]:
    times = []
    grid = torch.empty(0)
    for _ in range(repeats + 1):  # the first run warms up allocators and kernels
        est.zero_grad(set_to_none=True)
        if batch.events.is_cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        grid = est(batch)
        grid.square().mean().backward()
        if batch.events.is_cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:]), grid.detach()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--events", type=int, default=1_000_000)
    parser.add_argument("--batch", type=int, default=4, help="bins the events are spread over")
    parser.add_argument("--channels", type=int, default=9)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    width, height = 346, 260
    device = torch.device(args.device)
    batch = EventBatch(make_events(args.events, args.batch, width, height).to(device), args.batch)
    torch.manual_seed(0)
    # a random (not trilinear) MLP: its kinks fall anywhere, the general case for the table's accuracy
    direct = EST((width, height), args.channels, kernel="direct", init="random").to(device)
    table = EST((width, height), args.channels, kernel="table", init="random").to(device)
    table.load_state_dict(direct.state_dict())  # the same MLP in both
    t_direct, g_direct = time_forward_backward(direct, batch, args.repeats)
    t_table, g_table = time_forward_backward(table, batch, args.repeats)
    diff = float((g_direct - g_table).abs().max() / g_direct.abs().max())
    print(f"EST forward+backward, {args.events:,} events, {args.batch} bins, C = {args.channels}, {width}x{height}, "
          f"device {args.device}, torch threads {torch.get_num_threads()}")
    print(f"direct (MLP per event and channel): {t_direct * 1000:9.1f} ms")
    print(f"table  (interpolated MLP table):    {t_table * 1000:9.1f} ms")
    print(f"speed-up: {t_direct / t_table:.1f}x   max |grid difference| / max |grid| = {diff:.1e}")


if __name__ == "__main__":
    main()
