"""Deployment filters (``--action-filter lowpass:ALPHA``, ``ratelimit:MAX_DELTA``) against a
float64 reference."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import helmsman
from helmsman.core.filters import ActionFilter, parse_filter
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.training.runs import RunDir


class Recorder(gym.Env):
    """Records the actions it receives, on asymmetric bounds."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(
        np.array([-1.0, 0.0], np.float32), np.array([3.0, 0.5], np.float32)
    )

    def __init__(self) -> None:
        self.seen: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.seen.append(np.asarray(action, np.float64))
        return np.zeros(1, np.float32), 0.0, False, False, {}


def unit(a):  # onto [-1, 1] for the Recorder's bounds, in float64
    return (np.asarray(a, np.float64) - np.array([1.0, 0.25])) / np.array([2.0, 0.25])


@pytest.mark.parametrize("spec", ["lowpass:0.3", "ratelimit:0.2"])
def test_filters_match_a_float64_reference_and_restart_each_episode(spec):
    rng = np.random.default_rng(0)
    env = ActionFilter(Recorder(), spec)
    kind, value = parse_filter(spec)
    for _episode in range(2):
        env.reset(seed=0)
        start = len(env.unwrapped.seen)
        actions = rng.uniform(env.action_space.low, env.action_space.high, (20, 2))
        for a in actions:
            env.step(a.astype(np.float32))
        got = unit(np.array(env.unwrapped.seen[start:]))
        want, prev = [], None
        for a in unit(actions.astype(np.float32)):
            y = a if prev is None else (value * a + (1 - value) * prev if kind == "lowpass"
                                        else prev + np.clip(a - prev, -value, value))
            want.append(y)
            prev = y
        np.testing.assert_allclose(got, np.array(want), atol=1e-6)
        np.testing.assert_allclose(
            got[0], unit(actions[0].astype(np.float32)), atol=1e-6
        )  # a new episode starts afresh
        if kind == "ratelimit":
            assert np.abs(np.diff(got, axis=0)).max() <= value + 1e-6
        assert all(
            env.action_space.contains(np.asarray(a, np.float32)) for a in env.unwrapped.seen[start:]
        )


@pytest.mark.parametrize(
    "text", ["lowpass", "lowpass:0", "lowpass:1.5", "ratelimit:-1", "median:3", "ratelimit:x"]
)
def test_a_bad_filter_is_one_sentence(text):
    with pytest.raises(HelmsmanError, match="filter|ALPHA|rate limit"):
        parse_filter(text)


def test_a_filter_applies_in_training_evaluation_and_enjoy_and_smooths_the_actions(
    tmp_path, capsys
):
    small = dict(preset=None, learning_starts=50, hidden=(16, 16), batch_size=32, eval_every=200,
                 eval_episodes=2, tensorboard=False, threads=1)
    run = helmsman.train("td3", "Pendulum-v1", steps=200, run_dir=str(tmp_path / "r"),
                         action_filter="ratelimit:0.05", **small)
    assert (
        json.loads(RunDir(run.run_dir).config.read_text())["config"]["action_filter"]
        == "ratelimit:0.05"
    )
    loaded = helmsman.load(run.run_dir)
    filtered = loaded.evaluate(episodes=2)
    assert filtered["action_jerk"] <= 0.05 + 1e-6  # what the plant saw, on the [-1, 1] scale
    capsys.readouterr()
    assert (
        main(["evaluate", str(run.run_dir), "--episodes", "2", "--json", "--action-filter", "none"])
        == 0
    )
    plain = json.loads(capsys.readouterr().out)
    assert np.isfinite(plain["action_jerk"]) and plain["episodes"] == 2
    # the sentence names the smoothness the JSON holds, the filtered jerk within the rate limit
    assert main(["evaluate", str(run.run_dir), "--episodes", "2"]) == 0
    said = capsys.readouterr().out.strip().splitlines()
    assert (
        len(said) == 2 and said[0].startswith("TD3 on Pendulum-v1") and "over 2 episodes" in said[0]
    )
    jerk = float(said[1].split("mean |a_t - a_t-1| ")[1].split()[0])
    assert jerk == pytest.approx(filtered["action_jerk"], rel=1e-2) and jerk <= 0.05 + 1e-6
    assert "sign flips at" in said[1] and "above a quarter of Nyquist" in said[1]
    assert main(["enjoy", str(run.run_dir), "--action-filter", "lowpass:0.5"]) == 0
