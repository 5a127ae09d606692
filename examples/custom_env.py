"""Train SAC on an environment of your own, then evaluate and reload it.

The env lives in a module (here this file's folder, put on sys.path) so that helmsman can build it
again for evaluation and resume: a module-level factory is stored by its import path.

    python examples/custom_env.py            # 10,000 env steps
    HELMSMAN_EXAMPLE_STEPS=500 python examples/custom_env.py
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

STEPS = int(os.environ.get("HELMSMAN_EXAMPLE_STEPS", "10000"))


class Drive(gym.Env):
    """Drive a point to a target: obs (position, target), action a velocity in [-1, 1]."""

    def __init__(self, target: float = 0.5, render_mode: str | None = None) -> None:
        self.target, self.render_mode = float(target), render_mode
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.x = 0.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-1.0, 1.0))
        return self._obs(), {}

    def step(self, action):
        self.x += 0.1 * float(np.clip(action[0], -1.0, 1.0))
        return self._obs(), -abs(self.x - self.target), False, False, {}

    def _obs(self) -> np.ndarray:
        return np.array([self.x, self.target], np.float32)


def make_drive() -> gym.Env:
    """The factory helmsman stores (``custom_env:make_drive``) and calls again to evaluate."""
    return gym.wrappers.TimeLimit(Drive(target=0.5), max_episode_steps=100)


def main() -> None:
    from custom_env import make_drive as factory  # by module path, not as __main__

    import helmsman

    run = helmsman.train("sac", factory, steps=STEPS, run_dir="runs/example-drive",
                         learning_starts=min(1_000, STEPS // 2), eval_every=max(STEPS // 5, 1))
    result = run.evaluate(episodes=5)
    print(f"mean return over 5 episodes: {result['mean_return']:.2f}")
    again = helmsman.load("runs/example-drive", trust_env_code=True)  # the best checkpoint
    print("reloaded; action at x = 0:", again.act(np.array([0.0, 0.5], np.float32)))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
