"""Every action a helmsman path hands to an env lies inside the env's own bounds, in its dtype
(issue 42, item 7): a float64 Box whose bounds are not float32 numbers."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from conftest import SMALL

from helmsman.algos import ALGORITHMS
from helmsman.training.evaluation import clamp_to_space

LOW = np.array([-0.3, 0.1], np.float64)  # neither is a float32 number
HIGH = np.array([0.7, 2.3], np.float64)


class Float64BoxEnv(gym.Env):
    """A 2-D action task on a float64, asymmetric Box; records every action it receives."""

    received: list[np.ndarray] = []

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-5.0, 5.0, (3,), np.float32)
        self.action_space = gym.spaces.Box(LOW, HIGH, dtype=np.float64)
        self.x = np.zeros(3, np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-1.0, 1.0, 3).astype(np.float32)
        return self.x.copy(), {}

    def step(self, action):
        Float64BoxEnv.received.append(np.array(action, copy=True))
        self.x = np.clip(self.x + 0.1 * np.resize(action, 3), -5.0, 5.0).astype(np.float32)
        return self.x.copy(), -float(np.sum(self.x**2)), False, False, {}


ENV_ID = "HelmsmanTestFloat64Box-v0"
gym.register(ENV_ID, entry_point=Float64BoxEnv, max_episode_steps=40)


def test_clamp_to_space_keeps_the_env_dtype_and_bounds():
    space = gym.spaces.Box(LOW, HIGH, dtype=np.float64)
    action = clamp_to_space(np.array([[-0.3, 2.4], [-1.0, 9.0]], np.float32), space)
    assert action.dtype == np.float64
    assert (action == np.array([[-0.3, 2.3], [-0.3, 2.3]])).all()
    assert all(space.contains(a) for a in action)
    f32 = gym.spaces.Box(LOW.astype(np.float32), HIGH.astype(np.float32), dtype=np.float32)
    inside = np.array([np.float32(-0.3), np.float32(1.0)], np.float32)
    assert (clamp_to_space(inside, f32) == inside).all()  # a float32 Box: nothing changes


@pytest.mark.parametrize(
    "name, extra",
    [
        # a wide Gaussian saturates often: the clipped samples sit on the bounds
        ("ppo", {"n_steps": 64, "init_log_std": 1.5, "batch_size": 32}),
        ("sac", {}),
        ("td3", {"exploration_noise": 2.0}),
    ],
)
def test_every_action_lies_inside_a_float64_box(tmp_path, name, extra):
    Float64BoxEnv.received = []
    overrides = {**SMALL, "eval_every": 200, "eval_episodes": 2, **extra}
    if name == "ppo":
        del overrides["learning_starts"]
    cfg = ALGORITHMS[name].make_config(ENV_ID, None, run_dir=str(tmp_path), steps=400, **overrides)
    ALGORITHMS[name].train(cfg)
    actions = np.stack(Float64BoxEnv.received)
    assert len(actions) >= 400
    assert all(a.dtype == np.float64 for a in Float64BoxEnv.received)
    outside = int(np.sum(np.any((actions < LOW) | (actions > HIGH), axis=1)))
    assert outside == 0, f"{outside} of {len(actions)} actions outside [{LOW}, {HIGH}]"
    on_bound = np.sum((actions == LOW) | (actions == HIGH))
    if name != "sac":  # the saturated ones reached the bounds themselves
        assert on_bound > 0
