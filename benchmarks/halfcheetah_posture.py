"""How a trained HalfCheetah runs: upright, nose-down, or flipped on its back.

HalfCheetah's return is mostly forward speed, and a run can settle in a gait that is a local
optimum: the body pitched far forward or flipped over, at a fraction of an upright gait's speed.
A return alone does not say which; this reads the root's pitch (``qpos[2]``) along the
policy's deterministic episodes (resets seeded 1_000_000 + i).
It reads helmsman run folders and the SB3 / sb3-contrib job folders of
``sample_efficiency.py`` (``sb3-ALGO-ENV-sN``, their latest saved model).

    python benchmarks/halfcheetah_posture.py benchmarks/out/sample_efficiency/helmsman-crossq-HalfCheetah-v5-s*/run
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from common import markdown_table
from sample_efficiency import sb3_class, sb3_latest

import helmsman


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
        obs, _ = env.reset(seed=1_000_000 + i)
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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="HalfCheetah-v5 run folders (helmsman) or sb3-* job folders")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--checkpoint", choices=("last", "best"), default="last")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = [posture(r, args.episodes, args.checkpoint) for r in args.runs]
    header = ["run", "step", "return", "mean cos(pitch)", "median |pitch| deg", "share of steps flipped", "mean forward speed m/s"]
    print(markdown_table(header, rows))


if __name__ == "__main__":
    main()
