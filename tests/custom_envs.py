"""A user's own package of envs, as a robotics user would bring one: importing it registers
``HelmsmanDrive-v0`` and the goal-conditioned ``HelmsmanReach-v0`` (not registered by conftest, so
only ``custom_envs:HelmsmanDrive-v0`` finds them from the CLI)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class Drive(gym.Env):
    """Drive a 1-D cart to ``target`` with a bounded, asymmetric throttle."""

    def __init__(
        self, target: float = 0.0, gain: float = 0.5, render_mode: str | None = None
    ) -> None:
        self.target, self.gain, self.render_mode = float(target), float(gain), render_mode
        self.observation_space = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(
            np.array([-1.0], np.float32), np.array([2.0], np.float32)
        )
        self.x = 0.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-1.0, 1.0))
        return self._obs(), {}

    def step(self, action):
        self.x = float(
            np.clip(self.x + self.gain * float(np.asarray(action).reshape(-1)[0]), -10.0, 10.0)
        )
        return self._obs(), -abs(self.x - self.target), False, False, {}

    def _obs(self) -> np.ndarray:
        return np.array([self.x, self.target], np.float32)


def make_drive() -> gym.Env:
    """A factory, as a user writes one for their wrappers."""
    return gym.wrappers.TimeLimit(Drive(target=1.0), max_episode_steps=30)


if "HelmsmanDrive-v0" not in gym.registry:
    gym.register("HelmsmanDrive-v0", entry_point=Drive, max_episode_steps=30)


class Reach(gym.Env):
    """A goal-conditioned point in the plane, in Gymnasium-Robotics' ``GoalEnv`` form: a ``Dict``
    observation (``observation``, ``achieved_goal``, ``desired_goal``), a sparse reward (0 within
    ``tolerance`` of the goal, else -1) from a vectorized ``compute_reward``, and ``is_success``."""

    def __init__(self, tolerance: float = 0.1, render_mode: str | None = None) -> None:
        self.tolerance, self.render_mode = float(tolerance), render_mode
        box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict(
            {"observation": box, "achieved_goal": box, "desired_goal": box}
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.x, self.goal = np.zeros(2), np.zeros(2)

    def compute_reward(self, achieved_goal, desired_goal, info):
        distance = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(distance > self.tolerance).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.5, 0.5, 2)
        self.goal = self.np_random.uniform(-0.8, 0.8, 2)
        return self._obs(), {}

    def step(self, action):
        self.x = np.clip(
            self.x + 0.15 * np.clip(np.asarray(action, np.float64), -1.0, 1.0), -1.0, 1.0
        )
        reward = float(self.compute_reward(self.x, self.goal, {}))
        return self._obs(), reward, False, False, {"is_success": float(reward == 0.0)}

    def _obs(self) -> dict[str, np.ndarray]:
        x = self.x.astype(np.float32)
        return {
            "observation": x,
            "achieved_goal": x.copy(),
            "desired_goal": self.goal.astype(np.float32),
        }


if "HelmsmanReach-v0" not in gym.registry:
    gym.register("HelmsmanReach-v0", entry_point=Reach, max_episode_steps=20)
