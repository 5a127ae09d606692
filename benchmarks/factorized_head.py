"""What dqn-grid's joint ``K^m`` head and its factorized ``K·m`` head (``--factorized``) cost:
milliseconds per update and microseconds per greedy action at HalfCheetah-v5's sizes.

Random transitions of HalfCheetah's shapes (17-d observations, 6-d actions on the grid), batch
256, hidden 256x256, the eager update the training loop calls (loss, backward, Adam, Polyak);
warm-up updates first, then the timed ones. A joint grid over ``--max-actions`` is refused by
dqn-grid itself and left out of the table.

    python -m benchmarks.factorized_head --updates 100
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
import tyro

from helmsman.algos import dqn_grid
from helmsman.core.buffers import Batch
from helmsman.errors import HelmsmanError

OBS_DIM, ACTION_DIM = 17, 6  # HalfCheetah-v5


@dataclass(frozen=True)
class Args:
    bins: tuple[int, ...] = (3, 5, 11)
    """The K values to time, each with the joint and the factorized head."""
    updates: int = 100
    """Timed updates per head (after 10 of warm-up)."""
    batch_size: int = 256
    threads: int = 2


def batches(bins: int, n: int, batch_size: int) -> list[Batch]:
    g = torch.Generator().manual_seed(0)
    values = torch.linspace(-1.0, 1.0, bins)

    def one() -> Batch:
        action = values[torch.randint(bins, (batch_size, ACTION_DIM), generator=g)]
        return Batch(torch.randn(batch_size, OBS_DIM, generator=g), action,
                     torch.randn(batch_size, generator=g),
                     torch.randn(batch_size, OBS_DIM, generator=g), torch.zeros(batch_size),
                     torch.zeros(batch_size))

    return [one() for _ in range(n)]


def time_head(bins: int, factorized: bool, args: Args) -> str:
    """One table row: the head's outputs, ms per update, us per greedy action (one obs)."""
    cfg = dqn_grid.DQNGridConfig(env="HalfCheetah-v5", bins=bins, factorized=factorized,
                                 batch_size=args.batch_size, hidden=(256, 256))
    low, high = -np.ones(ACTION_DIM, np.float32), np.ones(ACTION_DIM, np.float32)
    torch.manual_seed(0)
    try:
        algo = dqn_grid.build(cfg, OBS_DIM, ACTION_DIM, low, high, torch.device("cpu"))
    except HelmsmanError:
        return f"| {bins} | joint | {bins**ACTION_DIM:,} | refused | refused |"
    data = batches(bins, 20, args.batch_size)
    for i in range(10):
        algo.update(data[i], i)
    start = time.perf_counter()
    for i in range(args.updates):
        algo.update(data[i % len(data)], i)
    update_ms = (time.perf_counter() - start) / args.updates * 1e3
    obs = torch.randn(1, OBS_DIM)
    with torch.no_grad():
        start = time.perf_counter()
        for _ in range(500):
            algo.agent.policy.greedy(obs)
        greedy_us = (time.perf_counter() - start) / 500 * 1e6
    head = "factorized" if factorized else "joint"
    outputs = algo.agent.policy.q[-1].out_features
    return f"| {bins} | {head} | {outputs:,} | {update_ms:,.1f} ms | {greedy_us:,.0f} us |"


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    print("| K | head | Q outputs | update | greedy, one observation |")
    print("| ---: | --- | ---: | ---: | ---: |")
    for bins in args.bins:
        for factorized in (False, True):
            print(time_head(bins, factorized, args), flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
