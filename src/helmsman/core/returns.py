"""Advantage and return estimators: pure functions over ``[T, N]`` tensors (steps x envs).

Every function keeps the two ways an episode can end apart (Gymnasium's ``terminated`` and
``truncated``):

- ``terminated[t] = 1``: the MDP reached a terminal state; nothing follows, so no bootstrap.
- ``truncated[t] = 1``: a time limit cut the episode; the state was not terminal, so the target
  bootstraps from ``next_values[t] = V(true final observation)`` -- never from the first
  observation of the next episode, which is what a vector env returns in its place.

Either way the recursion over ``t`` is cut at the end of an episode: the next row belongs to a new
episode. ``next_values[t]`` is ``V(s_{t+1})`` of the very transition at row ``t``: the value of the
following row's observation inside an episode, of the true final observation at an episode end,
and of the observation after the rollout at ``t = T - 1``. Its value where ``terminated`` is set
is ignored.
"""

from __future__ import annotations

import torch


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalized advantage estimation (Schulman et al. 2016, arXiv 1506.02438).

    ``delta_t = r_t + gamma (1 - terminated_t) V(s_{t+1}) - V(s_t)`` and
    ``A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}`` with ``done = terminated or truncated``.

    Args:
        rewards, values, next_values, terminated, truncated: ``[T, N]`` (flags as 0/1 floats or
        bools).

    Returns:
        ``(advantages, returns)``, each ``[T, N]``; ``returns = advantages + values`` (the value
        targets, TD(lambda) returns).
    """
    terminated, truncated = terminated.to(rewards.dtype), truncated.to(rewards.dtype)
    not_done = 1.0 - torch.maximum(terminated, truncated)
    deltas = rewards + gamma * (1.0 - terminated) * next_values - values
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])  # A_{T} = 0: the rollout's end is covered by next_values
    for t in range(rewards.shape[0] - 1, -1, -1):
        last = deltas[t] + gamma * gae_lambda * not_done[t] * last
        advantages[t] = last
    return advantages, advantages + values


def discounted_returns(rewards: torch.Tensor, next_values: torch.Tensor, terminated: torch.Tensor,
                       truncated: torch.Tensor, gamma: float) -> torch.Tensor:
    """Monte-Carlo returns ``G_t = r_t + gamma G_{t+1}`` inside each episode: ``[T, N]``.

    Where the sum cannot be completed it bootstraps: at a truncation from ``next_values[t]``
    (the true final observation's value) and at the end of the rollout (``t = T - 1``, episode
    still running) from ``next_values[T - 1]``. At a termination it stops (``G_t = r_t``).
    REINFORCE's return; it equals :func:`gae`'s returns with ``gae_lambda = 1``.

    Args:
        rewards, next_values, terminated, truncated: ``[T, N]``.
    """
    terminated, truncated = terminated.to(rewards.dtype), truncated.to(rewards.dtype)
    not_done = 1.0 - torch.maximum(terminated, truncated)
    returns = torch.zeros_like(rewards)
    following = next_values[-1]  # what continues after the last row: V of the next observation
    for t in range(rewards.shape[0] - 1, -1, -1):
        # inside an episode continue with G_{t+1}; at a truncation with V(final obs); at a
        # termination with nothing
        continuation = (
            not_done[t] * following + truncated[t] * (1.0 - terminated[t]) * next_values[t]
        )
        returns[t] = rewards[t] + gamma * continuation
        following = returns[t]
    return returns
