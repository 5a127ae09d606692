"""Tests for :mod:`helmsman.core.returns`: GAE and Monte-Carlo returns keep terminated and truncated
apart."""

from __future__ import annotations

import pytest
import torch

from helmsman.core.returns import discounted_returns, gae

# One env, four steps: an episode that terminates at t=1, then one truncated at t=3.
#   next_values[t] = V(s_{t+1}): V(s1) = 1.0 at t=0; ignored at the termination (t=1, set to 99);
#   V(s3) = 2.0 at t=2; V(true final obs) = 3.0 at the truncation (t=3).
REWARDS = torch.tensor([[1.0], [2.0], [3.0], [4.0]])
VALUES = torch.tensor([[0.5], [1.0], [1.5], [2.0]])
NEXT_VALUES = torch.tensor([[1.0], [99.0], [2.0], [3.0]])
TERMINATED = torch.tensor([[0.0], [1.0], [0.0], [0.0]])
TRUNCATED = torch.tensor([[0.0], [0.0], [0.0], [1.0]])


def test_gae_hand_computed_with_a_termination_and_a_truncation():
    adv, ret = gae(REWARDS, VALUES, NEXT_VALUES, TERMINATED, TRUNCATED, gamma=0.9, gae_lambda=0.5)
    # deltas: 1 + .9*1 - .5 = 1.4 | 2 - 1 = 1.0 (no bootstrap) | 3 + .9*2 - 1.5 = 3.3 | 4 + .9*3 - 2
    # = 4.7
    # A3 = 4.7 (truncation bootstraps from V(final obs), then the recursion is cut)
    # A2 = 3.3 + .45 * 4.7 = 5.415;  A1 = 1.0 (cut at the termination);  A0 = 1.4 + .45 * 1.0 = 1.85
    expected = torch.tensor([[1.85], [1.0], [5.415], [4.7]])
    torch.testing.assert_close(adv, expected)
    torch.testing.assert_close(ret, expected + VALUES)


def test_discounted_returns_hand_computed():
    ret = discounted_returns(REWARDS, NEXT_VALUES, TERMINATED, TRUNCATED, gamma=0.9)
    # G3 = 4 + .9 * 3 = 6.7 (bootstrap at the truncation); G2 = 3 + .9 * 6.7 = 9.03
    # G1 = 2 (terminated); G0 = 1 + .9 * 2 = 2.8
    torch.testing.assert_close(ret, torch.tensor([[2.8], [2.0], [9.03], [6.7]]))


def test_rollout_end_bootstraps_from_the_next_value():
    r, v = torch.ones(2, 1), torch.zeros(2, 1)
    nv = torch.tensor([[0.0], [10.0]])  # the episode runs on after the rollout: V(next obs) = 10
    zeros = torch.zeros(2, 1)
    assert discounted_returns(r, nv, zeros, zeros, 0.5)[:, 0].tolist() == [
        1 + 0.5 * (1 + 5.0),
        1 + 5.0,
    ]
    adv, _ = gae(r, v, nv, zeros, zeros, 0.5, 1.0)
    assert adv[:, 0].tolist() == [4.0, 6.0]


@pytest.mark.parametrize("seed", [0, 1])
def test_gae_with_lambda_one_equals_monte_carlo_returns(seed):
    g = torch.Generator().manual_seed(seed)
    T, N = 30, 3
    rewards, values, next_values = (torch.randn(T, N, generator=g) for _ in range(3))
    u = torch.rand(T, N, generator=g)
    terminated, truncated = (u < 0.1).float(), ((u >= 0.1) & (u < 0.2)).float()
    # inside an episode V(s_{t+1}) is the next row's value (as the training loop builds it)
    inside = (terminated + truncated)[:-1] == 0
    next_values[:-1] = torch.where(inside, values[1:], next_values[:-1])
    _, ret = gae(rewards, values, next_values, terminated, truncated, 0.97, 1.0)
    torch.testing.assert_close(
        ret, discounted_returns(rewards, next_values, terminated, truncated, 0.97)
    )


def test_gae_independent_per_env_column():
    g = torch.Generator().manual_seed(3)
    x = [torch.randn(8, 2, generator=g) for _ in range(3)]
    term, trunc = torch.zeros(8, 2), torch.zeros(8, 2)
    term[3, 0] = 1.0
    adv, _ = gae(*x, term, trunc, 0.99, 0.95)
    adv1, _ = gae(*(t[:, 1:] for t in x), term[:, 1:], trunc[:, 1:], 0.99, 0.95)
    torch.testing.assert_close(adv[:, 1:], adv1)
