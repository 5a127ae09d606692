"""Pixel SAC's cost on this machine: seconds per update at batch 256 of 84x84 frames stacked 3
(9 uint8 channels) with DrQ's random shift, beside Stable-Baselines3's SAC with ``CnnPolicy``,
and the replay buffer's bytes per transition: the frame buffer's (each uint8 frame once,
``helmsman.core.frames.FrameReplayBuffer``) measured on episodes of ``--episode-steps`` (125:
DMC's 1,000 steps at action repeat 8), beside the earlier layout's (each obs stack and next_obs's
newest frame).

helmsman's update is the one the training loop runs (``sac.build``'s: the critic step through the
shared DrQ encoder, the actor and temperature steps on its detached features, the Polyak step),
fed random frames; a 1-d action (Pendulum's shapes). Its settings (``--settings``):

- ``default``: what a pixel run does: ``--precision auto`` (bf16 on CPUs with bf16 units) and
  freed memory kept by malloc (:mod:`helmsman.training.memory`);
- ``float32``: the same in float32; ``system-malloc``: float32 with glibc's own malloc
  (``HELMSMAN_MALLOC=system``), what pixel runs did before;
- ``sb3``: Stable-Baselines3's SAC ``CnnPolicy`` (a Nature CNN per actor and critic, its
  default) on the same frames, one ``train(gradient_steps=1)``.

Each setting is a fresh process (malloc's setting lasts for the process); the repetitions
alternate the settings, and each reports the median of ``--updates`` after 3 untimed ones.

    python -m benchmarks.pixel_update --updates 10 --reps 2
    python -m benchmarks.pixel_update --memory-only
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import tyro

from helmsman.algos import ALGORITHMS
from helmsman.core.buffers import FrameStackReplayBuffer, ReplayBuffer
from helmsman.core.frames import FrameReplayBuffer
from helmsman.training.memory import keep_freed_memory
from helmsman.training.pixels import augment_batch
from helmsman.training.precision import autocast, resolve_precision

SETTINGS = ("default", "float32", "system-malloc", "sb3")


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
    augment: str = "shift"
    """helmsman's augmentation: shift (DrQ's) or none."""
    settings: tuple[str, ...] = SETTINGS
    """What to time (see the module docstring)."""
    reps: int = 1
    """Repetitions of every setting, alternating."""
    one: str = ""
    """internal: time one setting in this process and print its seconds per update."""


def seconds_per_update(args: Args, setting: str) -> float:
    """helmsman's update under ``setting`` (not sb3), median seconds, in this process."""
    torch.manual_seed(0)
    precision = "float32" if setting in ("float32", "system-malloc") else "auto"
    if setting != "system-malloc":
        keep_freed_memory()  # as a pixel run does
    cfg = ALGORITHMS["sac"].make_config(
        "Pendulum-v1", None, pixels="on", pixels_size=args.size, frame_stack=args.frame_stack,
        augment=args.augment, batch_size=args.batch_size, buffer_size=1_000,
        threads=args.threads, precision=precision)
    device = torch.device("cpu")
    resolved = resolve_precision(precision, device, cfg.hidden, images=True)
    obs_dim = args.size * args.size * 3 * args.frame_stack
    algo = ALGORITHMS["sac"].build(cfg, obs_dim, 1, np.array([-2.0]), np.array([2.0]), device)
    buffer = ReplayBuffer(1_000, obs_dim, 1, obs_dtype=torch.uint8)
    frames = torch.randint(0, 256, (1_000, obs_dim), dtype=torch.uint8)
    buffer.obs[:], buffer.next_obs[:], buffer.size = frames, frames.roll(1, 0), 1_000
    times = []
    for index in range(args.updates + 3):
        t = time.perf_counter()
        batch = augment_batch(buffer.sample(args.batch_size), cfg)
        with autocast(resolved, device):
            algo.update(batch, index)
        times.append(time.perf_counter() - t)
    return float(np.median(times[3:]))


def sb3_seconds_per_update(args: Args) -> float:
    """Stable-Baselines3's SAC ``CnnPolicy`` on the same frames: median seconds of one
    ``train(gradient_steps=1)`` (sample, critic, actor and temperature steps, Polyak step)."""
    import gymnasium as gym
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import configure

    shape = (args.size, args.size, 3 * args.frame_stack)

    class Frames(gym.Env):
        observation_space = gym.spaces.Box(0, 255, shape, np.uint8)
        action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)

        def reset(self, *, seed: Any = None, options: Any = None) -> Any:
            return self.observation_space.sample(), {}

        def step(self, action: Any) -> Any:
            return self.observation_space.sample(), 0.0, False, False, {}

    torch.manual_seed(0)
    model = SAC("CnnPolicy", Frames(), buffer_size=1_000, batch_size=args.batch_size,
                learning_starts=0, device="cpu", seed=0)
    model.set_logger(configure(None, []))
    rb = model.replay_buffer
    rng = np.random.default_rng(0)
    rb.observations[:] = rng.integers(0, 256, rb.observations.shape, dtype=np.uint8)
    rb.next_observations[:] = np.roll(rb.observations, 1, 0)
    rb.actions[:] = rng.uniform(-1, 1, rb.actions.shape)
    rb.full = True
    times = []
    for _ in range(args.updates + 3):
        t = time.perf_counter()
        model.train(gradient_steps=1, batch_size=args.batch_size)
        times.append(time.perf_counter() - t)
    return float(np.median(times[3:]))


def timed(args: Args, setting: str) -> float:
    """One setting's seconds per update, in a fresh process."""
    env = {**os.environ, "HELMSMAN_MALLOC": "system" if setting == "system-malloc" else ""}
    cmd = [sys.executable, "-m", "benchmarks.pixel_update", "--one", setting,
           "--updates", str(args.updates), "--threads", str(args.threads),
           "--batch-size", str(args.batch_size), "--size", str(args.size),
           "--frame-stack", str(args.frame_stack), "--augment", args.augment]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise SystemExit(f"pixel_update --one {setting} failed:\n{done.stderr[-2000:]}")
    return float(done.stdout.strip().splitlines()[-1])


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
    if args.one:
        print(sb3_seconds_per_update(args) if args.one == "sb3"
              else seconds_per_update(args, args.one))
        return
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
        unknown = set(args.settings) - set(SETTINGS)
        if unknown:
            raise SystemExit(f"unknown --settings {sorted(unknown)}; choose from {SETTINGS}")
        reps: dict[str, list[float]] = {s: [] for s in args.settings}
        for _ in range(args.reps):
            for setting in args.settings:
                reps[setting].append(timed(args, setting))
                print(f"{setting}: {reps[setting][-1]:.3f} s per update", file=sys.stderr)
        out.update(batch_size=args.batch_size, threads=args.threads, augment=args.augment,
                   auto_precision=resolve_precision("auto", torch.device("cpu"), [], True),
                   s_per_update={s: float(np.median(v)) for s, v in reps.items()},
                   reps=reps)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(tyro.cli(Args))
