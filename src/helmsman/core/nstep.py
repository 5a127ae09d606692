"""n-step returns from a replay buffer: the buffer that builds them as it samples.

The n-step target of a transition ``(s_t, a_t)`` (Sutton & Barto, ch. 7; Rainbow, Hessel et al.
2018, arXiv 1710.02298; DrQ-v2 and FastTD3 use n = 3) is

    y = sum_{i<k} gamma^i r_{t+i} + gamma^k (1 - terminated_{t+k-1}) Q(s_{t+k})

with ``k <= n`` the steps actually taken: the walk stops early at an episode's end, where a
termination cuts the bootstrap (its ``terminated`` is 1) and a truncation bootstraps from the true
final observation (the ``next_obs`` the step returned), exactly as the one-step target does; it
also stops at the newest transition of its env, whose successors are not collected yet (a
shorter return, bootstrapped from that transition's ``next_obs``). The buffer stores one-step
transitions, as :class:`~helmsman.core.buffers.ReplayBuffer` does, and sums at sampling time, so
nothing is stored twice and the target sees rewards and flags as stored.

Parallel envs are kept apart by position: the off-policy loop adds one transition per env per step,
env 0 first, so env ``i``'s transitions lie ``num_envs`` apart in the ring (modulo its capacity),
and a transition's age (additions since it, from the ring position) says which of its successors
exist. The ring position is what a checkpoint holds already, so a resumed run samples the same
returns.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from helmsman.core.buffers import ReplayBuffer


class NStepBatch(NamedTuple):
    """A sampled minibatch of n-step returns: :class:`~helmsman.core.buffers.Batch`'s fields, the
    sums in ``reward`` and the state ``k`` steps on in ``next_obs``, and their discounts."""

    obs: torch.Tensor  # [B, obs_dim]
    action: torch.Tensor  # [B, A], normalized to [-1, 1]
    reward: torch.Tensor  # [B], sum_{i<k} gamma^i r_{t+i}
    next_obs: torch.Tensor  # [B, obs_dim], the true observation after step t+k-1
    terminated: torch.Tensor  # [B], 1.0 where the return ended at a termination: no bootstrap
    truncated: torch.Tensor  # [B], 1.0 where it ended at a truncation: bootstrap anyway
    discount: torch.Tensor  # [B], gamma^k


class NStepReplayBuffer(ReplayBuffer):
    """A :class:`ReplayBuffer` whose :meth:`sample` returns ``n``-step returns with their
    discounts ``gamma^k`` (an :class:`NStepBatch`), for ``num_envs`` envs added in turn."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, n: int, gamma: float,
                 num_envs: int = 1, device: str | torch.device = "cpu") -> None:
        if n < 1:
            raise ValueError(f"n must be at least 1, got {n}.")
        super().__init__(capacity, obs_dim, action_dim, device)
        self.n, self.gamma, self.num_envs = n, gamma, num_envs

    def sample(  # type: ignore[override]  # a Batch with discounts; continuation() takes both
        self, batch_size: int, generator: torch.Generator | None = None
    ) -> NStepBatch:
        """``batch_size`` start transitions drawn uniformly with replacement (the draw of the plain
        buffer), each with its return of up to ``n`` steps of its own env."""
        return self.sample_rows(batch_size, generator)[2]

    def sample_rows(self, batch_size: int, generator: torch.Generator | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor, NStepBatch]:
        """``(start rows, last rows, batch)``: the batch's ``obs`` is the start rows', its
        ``next_obs`` the last rows' (where each return bootstraps)."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer.")
        idx = torch.randint(0, self.size, (batch_size,), device=self.device, generator=generator)
        last, ret, discount = returns(self, idx, self.n, self.gamma, self.num_envs)
        return idx, last, NStepBatch(self.obs[idx], self.action[idx], ret, self.next_obs[last],
                                     self.terminated[last], self.truncated[last], discount)

    def cut_episode(self) -> None:
        """A resume into fresh episodes: each env's newest transition ends its episode as a
        truncation (it bootstraps from its true next observation, as it did), so no return runs
        on into the next episode of that env."""
        end_episodes(self, self.num_envs)


def returns(buffer: ReplayBuffer, idx: torch.Tensor, n: int, gamma: float, num_envs: int
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(last, return, discount)`` of the start transitions ``idx: [B]`` of ``buffer`` (one-step
    transitions of ``num_envs`` envs added in turn): the row whose ``next_obs`` the return
    bootstraps from, ``sum_{i<k} gamma^i r_{t+i}`` and ``gamma^k``, ``k <= n`` steps taken (see
    the module's docstring)."""
    batch_size, device = len(idx), buffer.device
    age = (buffer.pos - 1 - idx) % buffer.capacity  # 0: the newest transition
    ret = torch.zeros(batch_size, dtype=torch.float64, device=device)
    steps = torch.zeros(batch_size, dtype=torch.long, device=device)
    last = idx.clone()
    alive = torch.ones(batch_size, dtype=torch.bool, device=device)
    for k in range(n):
        if k:  # the k-th successor exists only if it was collected
            alive &= age >= k * num_envs
        j = (idx + k * num_envs) % buffer.capacity  # [B], env-wise successor
        ret += torch.where(alive, gamma**k * buffer.reward[j].double(), 0.0)
        last = torch.where(alive, j, last)
        steps += alive.long()
        alive &= (buffer.terminated[j] + buffer.truncated[j]) == 0  # the episode goes on
    discount = torch.pow(torch.full_like(ret, gamma), steps.double())
    return last, ret.float(), discount.float()


def end_episodes(buffer: ReplayBuffer, num_envs: int) -> None:
    """Each env's newest transition ends its episode as a truncation (a resume into fresh
    episodes: no return runs on into the next episode of that env)."""
    newest = min(num_envs, buffer.size)
    last = (buffer.pos - 1 - torch.arange(newest, device=buffer.device)) % buffer.capacity
    buffer.truncated[last] = torch.maximum(buffer.truncated[last], 1.0 - buffer.terminated[last])
