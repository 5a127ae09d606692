"""Action smoothness measures (``helmsman.training.evaluation.action_smoothness``) on hand-made
sequences.

Every expected value is computed by hand from the definitions: jerk and flips in the normalized
units ``[-1, 1]``, and the high-frequency share as a share of variance (Parseval).
"""

from __future__ import annotations

import numpy as np
import pytest

from helmsman.training.envs import make_env
from helmsman.training.evaluation import (
    HIGH_FREQ_CUTOFF,
    action_smoothness,
    evaluate_policy,
    high_freq_power,
)

UNIT = (np.array([-1.0]), np.array([1.0]))


def smooth(actions, low=-1.0, high=1.0, **kw) -> dict[str, float]:
    actions = np.asarray(actions, dtype=np.float64)
    dim = actions.shape[1] if actions.ndim == 2 else 1
    return action_smoothness(actions, np.full(dim, low), np.full(dim, high), **kw)


def bang_bang(T: int, amplitude: float = 1.0) -> np.ndarray:
    """``+a, -a, +a, ...``: all its power sits at the Nyquist frequency."""
    return amplitude * (-1.0) ** np.arange(T)


def sine(T: int, period: float, amplitude: float = 1.0, phase: float = 0.3) -> np.ndarray:
    return amplitude * np.sin(2.0 * np.pi * np.arange(T) / period + phase)


def test_default_cutoff_is_a_quarter_of_nyquist():
    assert HIGH_FREQ_CUTOFF == 0.25


def test_constant_sequence_is_perfectly_smooth():
    for value in (0.0, 0.37, -1.0, 1.0):
        m = smooth(np.full((200, 1), value))
        assert m == {"action_jerk": 0.0, "sign_flip_rate": 0.0, "high_freq_power": 0.0}
    # a value whose mean is not exact in floating point still gives exactly 0, not rounding noise
    assert smooth(np.full((333, 3), 0.1234567))["high_freq_power"] == 0.0


def test_bang_bang_is_maximal_chatter():
    m = smooth(bang_bang(200)[:, None])
    assert m["action_jerk"] == pytest.approx(2.0)
    assert m["sign_flip_rate"] == 1.0
    assert m["high_freq_power"] == pytest.approx(1.0)
    # odd length: no exact Nyquist bin, the power sits near the bin just below it
    assert smooth(bang_bang(201)[:, None])["high_freq_power"] == pytest.approx(1.0, abs=5e-3)


def test_measures_are_in_normalized_units():
    # Pendulum-like bounds [-2, 2]: +-2 is full scale, so the jerk is 2, not 4.
    assert smooth(2.0 * bang_bang(50)[:, None], -2.0, 2.0)["action_jerk"] == pytest.approx(2.0)
    # Asymmetric bounds [0, 10]: signs are taken about the centre 5.
    m = smooth(np.where(bang_bang(50) > 0, 10.0, 0.0)[:, None], 0.0, 10.0)
    assert m["action_jerk"] == pytest.approx(2.0) and m["sign_flip_rate"] == 1.0
    assert smooth(np.full((50, 1), 5.0), 0.0, 10.0)["action_jerk"] == 0.0


def test_slow_sine_has_no_high_frequency_power():
    assert smooth(sine(1000, 100)[:, None])["high_freq_power"] == pytest.approx(0.0, abs=1e-12)
    # not a whole number of periods: only leakage, a few tenths of a percent
    assert smooth(sine(1037, 100)[:, None])["high_freq_power"] < 0.005


def test_mixture_splits_power_by_variance():
    # sin of period 100 (variance 1/2) plus 0.5 * (-1)^t (variance 1/4), 2 whole periods:
    # the high-frequency share is 0.25 / 0.75 = 1/3.
    x = sine(200, 100) + bang_bang(200, 0.5)
    assert smooth(x[:, None])["high_freq_power"] == pytest.approx(1.0 / 3.0, rel=1e-9)
    # a constant offset changes nothing (the mean is removed)
    assert smooth((x + 0.2)[:, None] / 2)["high_freq_power"] == pytest.approx(1.0 / 3.0, rel=1e-9)


def test_cutoff_is_strict_and_adjustable():
    period_8 = sine(400, 8)  # exactly 0.125 cycles/step = 0.25 of Nyquist
    assert high_freq_power(period_8) == pytest.approx(0.0, abs=1e-12)
    assert high_freq_power(sine(399, 7)) > 0.99  # 0.143 cycles/step: above the cutoff
    assert high_freq_power(period_8, cutoff=0.2) == pytest.approx(1.0)
    assert smooth(period_8[:, None], cutoff=0.2)["high_freq_power"] == pytest.approx(1.0)
    assert high_freq_power(bang_bang(10), cutoff=1.0) == 0.0  # nothing lies above Nyquist
    with pytest.raises(ValueError, match="Nyquist"):
        high_freq_power(period_8, cutoff=1.5)


def test_white_noise_spreads_power_evenly():
    # Flat spectrum: the share above a quarter of Nyquist is three quarters.
    x = np.random.default_rng(0).standard_normal((8192, 2))
    assert high_freq_power(x) == pytest.approx(0.75, abs=0.02)


def test_dimensions_are_pooled_by_power():
    # dim 0: slow sine (variance 0.5, no hf power); dim 1: bang-bang of amplitude 0.1 (variance
    # 0.01, all hf): pooled share 0.01 / 0.51, not the unweighted 0.5.
    x = np.stack([sine(200, 100), bang_bang(200, 0.1)], axis=1)
    m = smooth(x)
    assert m["high_freq_power"] == pytest.approx(0.01 / 0.51, rel=1e-9)
    # jerk and flips are means over steps and dimensions
    jerk_0 = np.abs(np.diff(sine(200, 100))).mean()
    assert m["action_jerk"] == pytest.approx((jerk_0 + 0.2) / 2)
    assert m["sign_flip_rate"] == pytest.approx((4 / 199 + 1.0) / 2)  # 2 periods, 4 crossings
    # a constant dimension adds no power and leaves the share of the others
    y = np.concatenate([x, np.full((200, 1), 0.5)], axis=1)
    assert smooth(y)["high_freq_power"] == pytest.approx(m["high_freq_power"], rel=1e-9)


def test_one_dimensional_input_is_one_action_dimension():
    assert smooth(bang_bang(20)) == smooth(bang_bang(20)[:, None])


@pytest.mark.parametrize("actions", [np.zeros((1, 3)), np.array([[0.7]]), np.zeros((0, 2))])
def test_episodes_shorter_than_two_steps_give_zeros(actions):
    assert smooth(actions) == {"action_jerk": 0.0, "sign_flip_rate": 0.0, "high_freq_power": 0.0}


def test_two_steps():
    m = smooth(np.array([[1.0], [-1.0]]))
    assert m == {"action_jerk": 2.0, "sign_flip_rate": 1.0, "high_freq_power": 1.0}


class ScriptedPolicy:
    """Holds the centre for the first ``calm`` calls, then bangs between Pendulum's bounds."""

    def __init__(self, calm: int) -> None:
        self.calm, self.calls = calm, 0

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        self.calls += 1
        if self.calls <= self.calm:
            return np.array([0.5], dtype=np.float32)
        return np.array([2.0 if self.calls % 2 else -2.0], dtype=np.float32)


def test_evaluate_policy_averages_smoothness_over_episodes():
    env = make_env("Pendulum-v1")  # 200-step episodes, torque in [-2, 2]
    try:
        calm_then_chatter = evaluate_policy(ScriptedPolicy(calm=200), env, episodes=2, seed=0)
        chatter = evaluate_policy(ScriptedPolicy(calm=0), env, episodes=1, seed=0)
    finally:
        env.close()
    assert chatter["action_jerk"] == pytest.approx(2.0)
    assert chatter["sign_flip_rate"] == 1.0
    assert chatter["high_freq_power"] == pytest.approx(1.0)
    # one calm episode (all zeros) and one of chatter: each episode weighs the same
    assert calm_then_chatter["action_jerk"] == pytest.approx(1.0)
    assert calm_then_chatter["sign_flip_rate"] == pytest.approx(0.5)
    assert calm_then_chatter["high_freq_power"] == pytest.approx(0.5)
