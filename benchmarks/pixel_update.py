"""Pixel SAC's cost on this machine: seconds per update at batch 256 of 84x84 frames stacked 3
(9 uint8 channels), with and without DrQ's random shift, and the replay buffer's bytes per
transition: the frame buffer's (each uint8 frame once, ``helmsman.core.frames.FrameReplayBuffer``)
measured on episodes of ``--episode-steps`` (125: DMC's 1,000 steps at action repeat 8), beside
the earlier layout's (each obs stack and next_obs's newest frame).

The update is the one the training loop runs (``sac.build``'s: the critic step through the shared
DrQ encoder, the actor and temperature steps on its detached features, the Polyak step), fed
random frames; a 1-d action (Pendulum's shapes).

    python -m benchmarks.pixel_update --updates 20 --threads 2
    python -m benchmarks.pixel_update --memory-only
"""

from __future__ import annotations

import json
import resource
import time
from dataclasses import dataclass

import numpy as np
import torch
import tyro

from helmsman.algos import ALGORITHMS
from helmsman.core.buffers import FrameStackReplayBuffer, ReplayBuffer
from helmsman.core.frames import FrameReplayBuffer
from helmsman.training.pixels import augment_batch


@dataclass(frozen=True)
class Args:
    updates: int = 20
    """Timed updates per setting (after 3 untimed ones)."""
    memory_only: bool = False
    """Measure the buffer's bytes only, no updates."""
    episode_steps: int = 125
    """Steps per episode of the transitions the buffer's bytes are measured on."""
    transitions: int = 4_000
    """The measured buffer's capacity (filled twice over); 100000 gives the resident size of a
    100k-step run's buffer."""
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


def frame_buffer_bytes(shape: tuple[int, int, int], episode_steps: int, count: int = 4_000
                       ) -> float:
    """Bytes per transition of a full :class:`FrameReplayBuffer` of ``count`` transitions, fed
    1.5 ``count`` transitions of episodes of ``episode_steps`` from one env (frames repeated at a
    reset, as FrameStack stacks them): its frame ring and its records."""
    rng = np.random.default_rng(0)
    n = shape[2] // 3
    buffer = FrameReplayBuffer(count, shape, 1)

    def frame() -> np.ndarray:
        return rng.integers(0, 256, (*shape[:2], 3), dtype=np.uint8)

    stack = [frame()] * n
    for t in range(count + count // 2):
        obs = np.concatenate(stack, -1).reshape(-1)
        stack = stack[1:] + [frame()]
        end = (t + 1) % episode_steps == 0
        buffer.add(obs, np.zeros(1), 0.0, np.concatenate(stack, -1).reshape(-1), False, end)
        if end:
            stack = [frame()] * n
    held = sum(getattr(buffer, f).element_size() * getattr(buffer, f).numel()
               for f in FrameReplayBuffer.FIELDS) + buffer.frames.numel()
    return held / count


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    shape = (args.size, args.size, 3 * args.frame_stack)
    stacks = FrameStackReplayBuffer(1_000, shape, 1)  # the layout before the frame buffer
    per_stacks = sum(getattr(stacks, f).element_size() * getattr(stacks, f)[0].numel()
                     for f in ReplayBuffer.FIELDS)
    per_frame = frame_buffer_bytes(shape, args.episode_steps, args.transitions)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 2**30  # Linux: KiB
    out = {
        "frame": list(shape),
        "episode_steps": args.episode_steps,
        "buffer_bytes_per_transition": per_frame,
        "buffer_gib_100k": per_frame * 100_000 / 2**30,
        "stacks_layout_bytes_per_transition": per_stacks,
        "stacks_layout_gib_100k": per_stacks * 100_000 / 2**30,
        "transitions": args.transitions,
        "peak_resident_gib": rss,
    }
    if not args.memory_only:
        out.update(batch_size=args.batch_size, threads=args.threads,
                   s_per_update={aug: seconds_per_update(args, aug) for aug in ("none", "shift")})
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(tyro.cli(Args))
