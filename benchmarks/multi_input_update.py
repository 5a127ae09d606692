"""Multi-input SAC's cost beside pixel SAC's: seconds per step (sample, DrQ's shift, update) at
batch 256 of 84x84 frames stacked 3, for ``--pixels on`` (the frames alone, a
``FrameReplayBuffer``) and ``--pixels keep-state`` (the frames and an 11-d state vector, a
``MultiInputReplayBuffer`` whose batches are the flat float32 vectors), and both buffers' bytes
per transition (each frame stored once in both; filled with episodes of ``--episode-steps``).

The update is the training loop's (``sac.build``'s), fed random frames; a 1-d action.

    PYTHONPATH=src:. python -m benchmarks.multi_input_update --updates 5 --threads 2
    PYTHONPATH=src:. python -m benchmarks.multi_input_update --updates 0 --capacity 20000
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import tyro

from helmsman.algos import ALGORITHMS
from helmsman.core.buffers import ReplayBuffer
from helmsman.core.frames import FrameReplayBuffer
from helmsman.core.multi_input import InputKey, InputLayout, MultiInputReplayBuffer
from helmsman.training.pixels import augment_batch

STATE = 11
"""The state vector's width beside the frames (InvertedDoublePendulum-v5's is 9, Hopper's 11)."""


@dataclass(frozen=True)
class Args:
    updates: int = 5
    """Timed steps per setting (after 2 untimed ones); 0 measures the bytes alone."""
    size: int = 84
    """Frame side."""
    frame_stack: int = 3
    """Stacked frames."""
    batch_size: int = 256
    """Transitions per update."""
    threads: int = 2
    """Torch CPU threads."""
    capacity: int = 2_000
    """Transitions in the (random) buffer sampled from."""
    episode_steps: int = 125
    """Steps per episode of its transitions (DMC's 1,000 env steps at action repeat 8)."""


def _filled(args: Args, keep_state: bool) -> tuple[Any, int, tuple[str, ...]]:
    """A full buffer of random frames in episodes of ``episode_steps`` (each stack the last
    ``frame_stack`` frames, the first repeated at a reset, as FrameStack makes them; 1.5
    ``capacity`` transitions, so the ring has wrapped), its observation width and the run's
    layout: ``--pixels on``'s :class:`FrameReplayBuffer`, or ``keep-state``'s
    :class:`MultiInputReplayBuffer` with a random state vector beside the frames."""
    shape = (args.size, args.size, 3 * args.frame_stack)
    frames = int(np.prod(shape))
    buffer: Any
    if not keep_state:
        buffer, texts, obs_dim = FrameReplayBuffer(args.capacity, shape, 1), (), frames
    else:
        layout = InputLayout((InputKey("pixels", "image", shape, "hwc", args.frame_stack),
                              InputKey("state", "vector", (STATE,))))
        buffer, texts, obs_dim = MultiInputReplayBuffer(args.capacity, layout, 1), \
            layout.texts(), frames + STATE
    rng = np.random.default_rng(0)

    def frame() -> np.ndarray:
        return rng.integers(0, 256, (args.size, args.size, 3), dtype=np.uint8)

    def observation(stack: list[np.ndarray], state: np.ndarray) -> np.ndarray:
        flat = np.concatenate(stack, -1).reshape(-1)
        return np.concatenate([flat.astype(np.float32), state]) if keep_state else flat

    stack, state = [frame()] * args.frame_stack, rng.normal(size=STATE).astype(np.float32)
    for t in range(args.capacity + args.capacity // 2):
        obs = observation(stack, state)
        stack, state = stack[1:] + [frame()], rng.normal(size=STATE).astype(np.float32)
        end = (t + 1) % args.episode_steps == 0
        buffer.add(obs, np.zeros(1, np.float32), 0.0, observation(stack, state), False, end)
        if end:
            stack = [frame()] * args.frame_stack
    return buffer, obs_dim, texts


def held_bytes(buffer: Any) -> int:
    """The bytes of every tensor a buffer holds (a multi-input buffer's vector buffer and frame
    rings among them)."""
    total = 0
    for value in vars(buffer).values():
        if isinstance(value, torch.Tensor):
            total += value.element_size() * value.numel()
        elif isinstance(value, (ReplayBuffer, MultiInputReplayBuffer)):
            total += held_bytes(value)
        elif isinstance(value, dict):
            total += sum(held_bytes(v) for v in value.values() if isinstance(v, ReplayBuffer))
    return total


def seconds_per_step(args: Args, keep_state: bool) -> tuple[float | None, float]:
    """Median seconds per (sample, shift, update) (None with ``--updates 0``), and the buffer's
    bytes per transition."""
    torch.manual_seed(0)
    buffer, obs_dim, texts = _filled(args, keep_state)
    cfg = ALGORITHMS["sac"].make_config(
        "InvertedPendulum-v5", None, pixels="keep-state" if keep_state else "on",
        pixels_size=args.size, frame_stack=args.frame_stack, augment="shift",
        batch_size=args.batch_size, buffer_size=args.capacity, threads=args.threads,
        obs_layout=texts)
    if args.updates == 0:  # the bytes alone
        return None, held_bytes(buffer) / args.capacity
    algo = ALGORITHMS["sac"].build(cfg, obs_dim, 1, np.array([-3.0]), np.array([3.0]),
                                   torch.device("cpu"))
    times = []
    for index in range(args.updates + 2):
        t = time.perf_counter()
        algo.update(augment_batch(buffer.sample(args.batch_size), cfg), index)
        times.append(time.perf_counter() - t)
    return float(np.median(times[2:])), held_bytes(buffer) / args.capacity


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    out = {}
    for name, keep in (("pixels on", False), ("pixels keep-state", True)):
        seconds, stored = seconds_per_step(args, keep)
        out[name] = {"seconds_per_step": seconds, "bytes_per_transition": stored}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main(tyro.cli(Args))
