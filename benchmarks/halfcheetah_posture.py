"""How a trained HalfCheetah runs: upright, nose-down, or flipped on its back.

A return alone does not say which gait a run settled in; this reads the root's pitch
(``qpos[2]``) along the policy's deterministic episodes (resets seeded 1,000,000 + i), for
helmsman run folders and the SB3 / sb3-contrib job folders of ``benchmarks.sample_efficiency``
(``sb3-ALGO-ENV-sN``, their latest saved model).

    python -m benchmarks.halfcheetah_posture benchmarks/out/sample_efficiency/helmsman-crossq-HalfCheetah-v5-s*/run
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import gymnasium as gym
import numpy as np
import tyro

import helmsman
from benchmarks.common import run_main
from benchmarks.sample_efficiency import sb3_class, sb3_latest
from helmsman.errors import HelmsmanError
from helmsman.lifecycle import torch_threads
from helmsman.report import markdown_table
from helmsman.runs import EVAL_SEED_OFFSET


@dataclass(frozen=True)
class Args:
    runs: tyro.conf.Positional[tuple[str, ...]]
    """HalfCheetah-v5 run folders (helmsman) or sb3-* job folders."""
    episodes: int = 3
    """Deterministic episodes per policy."""
    checkpoint: Literal["last", "best"] = "last"
    """Which checkpoint of a helmsman run folder."""


def policy(folder: str, checkpoint: str) -> tuple[Callable[[np.ndarray], np.ndarray], int]:
    """The deterministic action function and the env step of a helmsman or an SB3 job's policy."""
    if (ckpt := sb3_latest(Path(folder))) is not None:  # sample_efficiency's sb3-ALGO-ENV-sN folder
        model = sb3_class(Path(folder).name.split("-")[1]).load(ckpt / "model.zip", device="cpu")
        return (lambda obs: model.predict(obs, deterministic=True)[0]), int(model.num_timesteps)
    run = helmsman.load(folder, checkpoint=checkpoint)
    return run.act, run.step


def posture(folder: str, episodes: int, checkpoint: str) -> list[str]:
    act, step = policy(folder, checkpoint)
    env = gym.make("HalfCheetah-v5")
    returns, pitch, speed = [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED_OFFSET + i)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            data = env.unwrapped.data
            pitch.append(float(data.qpos[2]))
            speed.append(float(data.qvel[0]))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    cos = np.cos(pitch)
    return [folder, str(step), f"{np.mean(returns):.0f}", f"{np.mean(cos):+.2f}",
            f"{np.degrees(np.median(np.abs(pitch))):.0f}", f"{np.mean(cos < 0):.2f}", f"{np.mean(speed):.2f}"]


def main() -> None:
    args = tyro.cli(Args, description=__doc__, prog="python -m benchmarks.halfcheetah_posture")
    if not args.runs:
        raise HelmsmanError("name at least one run folder or sb3-* job folder.")
    with torch_threads(1):
        rows = [posture(r, args.episodes, args.checkpoint) for r in args.runs]
    header = ["run", "step", "return", "mean cos(pitch)", "median abs(pitch) deg", "share of steps flipped", "mean forward speed m/s"]
    print(markdown_table(header, rows))


if __name__ == "__main__":
    run_main(main)
