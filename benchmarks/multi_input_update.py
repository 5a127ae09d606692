"""Multi-input SAC's cost beside pixel SAC's: seconds per step (sample, DrQ's shift, update) at
batch 256 of 84x84 frames stacked 3, for ``--pixels on`` (the frames alone, a
``FrameStackReplayBuffer``) and ``--pixels keep-state`` (the frames and an 11-d state vector, a
``MultiInputReplayBuffer`` whose batches are the flat float32 vectors), and both buffers' bytes
per transition.

The update is the training loop's (``sac.build``'s), fed random frames; a 1-d action.

    PYTHONPATH=src:. python -m benchmarks.multi_input_update --updates 5 --threads 2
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
from helmsman.core.multi_input import InputKey, InputLayout, MultiInputReplayBuffer
from helmsman.training.pixels import augment_batch

STATE = 11
"""The state vector's width beside the frames (InvertedDoublePendulum-v5's is 9, Hopper's 11)."""


@dataclass(frozen=True)
class Args:
    updates: int = 5
    """Timed steps per setting (after 2 untimed ones)."""
    size: int = 84
    """Frame side."""
    frame_stack: int = 3
    """Stacked frames."""
    batch_size: int = 256
    """Transitions per update."""
    threads: int = 2
    """Torch CPU threads."""
    capacity: int = 1_000
    """Transitions in the (random) buffer sampled from."""


def _filled(args: Args, keep_state: bool) -> tuple[ReplayBuffer, int, tuple[str, ...]]:
    """A buffer of random transitions, its observation width and the run's layout."""
    shape = (args.size, args.size, 3 * args.frame_stack)
    frames = int(np.prod(shape))
    if not keep_state:
        buffer: ReplayBuffer = FrameStackReplayBuffer(args.capacity, shape, 1)
        texts: tuple[str, ...] = ()
        obs_dim = frames
    else:
        layout = InputLayout((InputKey("pixels", "image", shape, "hwc", args.frame_stack),
                              InputKey("state", "vector", (STATE,))))
        buffer, texts, obs_dim = MultiInputReplayBuffer(args.capacity, layout, 1), \
            layout.texts(), frames + STATE
    rng = np.random.default_rng(0)
    for _ in range(args.capacity):
        obs = rng.integers(0, 256, obs_dim).astype(np.uint8 if not keep_state else np.float32)
        buffer.add(obs, np.zeros(1, np.float32), 0.0, obs, False, False)
    return buffer, obs_dim, texts


def seconds_per_step(args: Args, keep_state: bool) -> tuple[float, int]:
    """Median seconds per (sample, shift, update), and the buffer's bytes per transition."""
    torch.manual_seed(0)
    buffer, obs_dim, texts = _filled(args, keep_state)
    cfg = ALGORITHMS["sac"].make_config(
        "InvertedPendulum-v5", None, pixels="keep-state" if keep_state else "on",
        pixels_size=args.size, frame_stack=args.frame_stack, augment="shift",
        batch_size=args.batch_size, buffer_size=args.capacity, threads=args.threads,
        obs_layout=texts)
    algo = ALGORITHMS["sac"].build(cfg, obs_dim, 1, np.array([-3.0]), np.array([3.0]),
                                   torch.device("cpu"))
    times = []
    for index in range(args.updates + 2):
        t = time.perf_counter()
        algo.update(augment_batch(buffer.sample(args.batch_size), cfg), index)
        times.append(time.perf_counter() - t)
    stored = sum(getattr(buffer, name)[0].numel() * getattr(buffer, name).element_size()
                 for name in buffer.FIELDS)
    return float(np.median(times[2:])), int(stored)


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    out = {}
    for name, keep in (("pixels on", False), ("pixels keep-state", True)):
        seconds, stored = seconds_per_step(args, keep)
        out[name] = {"seconds_per_step": seconds, "bytes_per_transition": stored}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main(tyro.cli(Args))
