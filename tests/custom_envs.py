"""A user's own package of envs, as a robotics user would bring one: importing it registers
``HelmsmanDrive-v0`` (not registered by conftest, so only ``custom_envs:HelmsmanDrive-v0`` finds it)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class Drive(gym.Env):
    """Drive a 1-D cart to ``target`` with a bounded, asymmetric throttle."""

    def __init__(self, target: float = 0.0, gain: float = 0.5, render_mode: str | None = None) -> None:
        self.target, self.gain, self.render_mode = float(target), float(gain), render_mode
        self.observation_space = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(np.array([-1.0], np.float32), np.array([2.0], np.float32))
        self.x = 0.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-1.0, 1.0))
        return self._obs(), {}

    def step(self, action):
        self.x = float(np.clip(self.x + self.gain * float(np.asarray(action).reshape(-1)[0]), -10.0, 10.0))
        return self._obs(), -abs(self.x - self.target), False, False, {}

    def _obs(self) -> np.ndarray:
        return np.array([self.x, self.target], np.float32)


def make_drive() -> gym.Env:
    """A factory, as a user writes one for their wrappers."""
    return gym.wrappers.TimeLimit(Drive(target=1.0), max_episode_steps=30)


if "HelmsmanDrive-v0" not in gym.registry:
    gym.register("HelmsmanDrive-v0", entry_point=Drive, max_episode_steps=30)
