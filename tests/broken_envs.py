"""Envs that break one rule each, as users' envs do, for ``helmsman check-env``: importing this
module registers ``Broken<Rule>-v0`` for each (``broken_envs:BrokenNaNReward-v0`` from the CLI)."""

from __future__ import annotations

import random

import gymnasium as gym
import numpy as np


class Fine(gym.Env):
    """A 2-D point pushed by a bounded action, seeded as Gymnasium asks: every rule kept."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.x, self.t = np.zeros(2), 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = self.np_random.uniform(-1.0, 1.0, 2), 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        self.x = np.clip(self.x + 0.1 * np.asarray(action, np.float64), -10.0, 10.0)
        return self._obs(), self._reward(), False, self.t >= 40, {}

    def render(self):
        return np.full((16, 24, 3), 128, np.uint8)

    def _obs(self) -> np.ndarray:
        return self.x.astype(np.float32)

    def _reward(self) -> float:
        return -float(np.square(self.x).sum())


class NaNReward(Fine):
    def _reward(self) -> float:
        return float("nan") if self.t == 7 else super()._reward()


class WrongDtype(Fine):
    def _obs(self) -> np.ndarray:
        return self.x.copy()  # float64, where the space says float32


class OutOfBounds(Fine):
    def _obs(self) -> np.ndarray:
        return (self.x + 20.0).astype(np.float32)


class InfiniteBounds(Fine):
    def __init__(self, render_mode: str | None = None) -> None:
        super().__init__(render_mode)
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)


class IntegerActions(Fine):
    def __init__(self, render_mode: str | None = None) -> None:
        super().__init__(render_mode)
        self.action_space = gym.spaces.Box(-3, 3, (2,), np.int64)


class RandomReset(Fine):
    """Draws its start from Python's global ``random``, not from ``self.np_random``."""

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = np.array([random.uniform(-1, 1), random.uniform(-1, 1)]), 0
        return self._obs(), {}


class RandomStep(Fine):
    """Adds noise from NumPy's global generator in step."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self.x = self.x + np.random.normal(0.0, 0.01, 2)
        return self._obs(), reward, terminated, truncated, info


class OldReset(Fine):
    """Gym's old API: reset returns the observation alone."""

    def reset(self, *, seed=None, options=None):
        return super().reset(seed=seed)[0]


class FourTuple(Fine):
    """Gym's old API: step returns (obs, reward, done, info)."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated or truncated, info


class FloatFrames(Fine):
    def render(self):
        return np.full((16, 24, 3), 0.5, np.float32)


class Reach(Fine):
    """A goal env whose ``compute_reward`` agrees with ``step`` and is vectorized."""

    def __init__(self, render_mode: str | None = None) -> None:
        super().__init__(render_mode)
        box = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict(
            {"observation": box, "achieved_goal": box, "desired_goal": box})
        self.goal = np.zeros(2)

    def compute_reward(self, achieved_goal, desired_goal, info):
        return -np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed)
        self.goal = self.np_random.uniform(-1.0, 1.0, 2)
        return self._obs(), info

    def _obs(self):
        x = self.x.astype(np.float32)
        return {"observation": x, "achieved_goal": x.copy(),
                "desired_goal": self.goal.astype(np.float32)}

    def _reward(self) -> float:
        return float(self.compute_reward(self.x.astype(np.float32),
                                         self.goal.astype(np.float32), {}))


class ScalarComputeReward(Reach):
    """``compute_reward`` that only takes one goal (float() of a batch fails)."""

    def compute_reward(self, achieved_goal, desired_goal, info):
        return -float(np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal)))


class DisagreeingComputeReward(Reach):
    """``compute_reward`` of a sparse reward while ``step`` pays a dense one."""

    def compute_reward(self, achieved_goal, desired_goal, info):
        distance = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(distance > 0.05).astype(np.float32)

    def _reward(self) -> float:
        return -float(np.linalg.norm(self.x - self.goal))


class NoDesiredGoal(Fine):
    def __init__(self, render_mode: str | None = None) -> None:
        super().__init__(render_mode)
        box = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict({"observation": box, "achieved_goal": box})

    def _obs(self):
        x = self.x.astype(np.float32)
        return {"observation": x, "achieved_goal": x.copy()}


class DiscreteEntry(Fine):
    def __init__(self, render_mode: str | None = None) -> None:
        super().__init__(render_mode)
        self.observation_space = gym.spaces.Dict({
            "position": gym.spaces.Box(-10.0, 10.0, (2,), np.float32),
            "mode": gym.spaces.Discrete(3)})

    def _obs(self):
        return {"position": self.x.astype(np.float32), "mode": 1}


BROKEN = {
    "Fine": Fine, "NaNReward": NaNReward, "WrongDtype": WrongDtype, "OutOfBounds": OutOfBounds,
    "InfiniteBounds": InfiniteBounds, "IntegerActions": IntegerActions,
    "RandomReset": RandomReset, "RandomStep": RandomStep, "OldReset": OldReset,
    "FourTuple": FourTuple, "FloatFrames": FloatFrames, "Reach": Reach,
    "ScalarComputeReward": ScalarComputeReward,
    "DisagreeingComputeReward": DisagreeingComputeReward, "NoDesiredGoal": NoDesiredGoal,
    "DiscreteEntry": DiscreteEntry,
}

for _name, _cls in BROKEN.items():
    if f"Broken{_name}-v0" not in gym.registry:
        gym.register(f"Broken{_name}-v0", entry_point=_cls)


def make_fine() -> gym.Env:
    """A factory, for --env-factory."""
    return gym.wrappers.TimeLimit(Fine(), max_episode_steps=30)
