"""Pixel SAC's cost on this machine: seconds per update at batch 256 of 84x84 frames stacked 3
(9 uint8 channels), with and without DrQ's random shift, and the replay buffer's bytes per
transition (uint8 frames: the stacked obs and next_obs's newest frame).

The update is the one the training loop runs (``sac.build``'s: the critic step through the shared
DrQ encoder, the actor and temperature steps on its detached features, the Polyak step), fed
random frames; a 1-d action (Pendulum's shapes).

    python -m benchmarks.pixel_update --updates 20 --threads 2
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np
import torch
import tyro

from helmsman.algos import ALGORITHMS
from helmsman.core.buffers import FrameStackReplayBuffer, ReplayBuffer
from helmsman.training.pixels import augment_batch


@dataclass(frozen=True)
class Args:
    updates: int = 20
    """Timed updates per setting (after 3 untimed ones)."""
    size: int = 84
    """Frame side."""
    frame_stack: int = 3
    """Stacked frames."""
    batch_size: int = 256
    """Transitions per update."""
    threads: int = 2
    """Torch CPU threads."""


def seconds_per_update(args: Args, augment: str) -> float:
    torch.manual_seed(0)
    cfg = ALGORITHMS["sac"].make_config(
        "Pendulum-v1", None, pixels="on", pixels_size=args.size, frame_stack=args.frame_stack,
        augment=augment, batch_size=args.batch_size, buffer_size=1_000, threads=args.threads)
    obs_dim = args.size * args.size * 3 * args.frame_stack
    algo = ALGORITHMS["sac"].build(cfg, obs_dim, 1, np.array([-2.0]), np.array([2.0]),
                                   torch.device("cpu"))
    buffer = ReplayBuffer(1_000, obs_dim, 1, obs_dtype=torch.uint8)
    frames = torch.randint(0, 256, (1_000, obs_dim), dtype=torch.uint8)
    buffer.obs[:], buffer.next_obs[:], buffer.size = frames, frames.roll(1, 0), 1_000
    times = []
    for index in range(args.updates + 3):
        t = time.perf_counter()
        algo.update(augment_batch(buffer.sample(args.batch_size), cfg), index)
        times.append(time.perf_counter() - t)
    return float(np.median(times[3:]))


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    shape = (args.size, args.size, 3 * args.frame_stack)
    buffer = FrameStackReplayBuffer(1_000, shape, 1)  # what a pixel run stores
    per_transition = sum(getattr(buffer, f).element_size() * getattr(buffer, f)[0].numel()
                         for f in ReplayBuffer.FIELDS)
    out = {
        "frame": list(shape),
        "batch_size": args.batch_size,
        "threads": args.threads,
        "s_per_update": {aug: seconds_per_update(args, aug) for aug in ("none", "shift")},
        "buffer_bytes_per_transition": per_transition,
        "buffer_gib_100k": per_transition * 100_000 / 2**30,
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(tyro.cli(Args))
