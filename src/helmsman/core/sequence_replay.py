"""Replay of whole sequences for a recurrent off-policy learner (R2D2, Kapturowski et al. 2019).

A recurrent SAC acts through a memory whose state it carries from step to step, so its update
must replay what the memory read: runs of consecutive steps of one env, each from the state the
memory held when the run's first step was collected. :class:`SequenceReplayBuffer` is the
transition ring of :class:`~helmsman.core.buffers.ReplayBuffer` with two more fields per step:
``state``, the memory's state before it read that step's observation (zero at an episode's
first step), and ``start``, 1 at an episode's first step. Its ``sample_sequences`` draws ``B``
runs of ``T`` steps uniformly among those fully collected: the update warms the stored state up
over the first ``burn_in`` steps (R2D2's answer to states stored by an older network) and trains
on the rest. A run may cross an episode's end: the state is zeroed where ``start`` is 1, inside
the update as while acting, so no episode reads another's past.

Parallel envs are kept apart by position, as in :mod:`helmsman.core.nstep`: the loop adds one
transition per env per step, env 0 first, and the capacity is a multiple of the env count, so an
env's consecutive steps lie ``num_envs`` rows apart modulo the capacity.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from helmsman.core.buffers import ReplayBuffer


class Sequence(NamedTuple):
    """What a memory reads over a run of ``T`` steps of ``B`` envs."""

    obs: torch.Tensor  # [T, B, obs_dim]
    start: torch.Tensor  # [T, B], 1.0 at an episode's first step (the state is zeroed first)
    state: torch.Tensor  # [B, S], the state before the first step


class SequenceBatch(NamedTuple):
    """``B`` sampled runs of ``T`` consecutive transitions: :class:`~helmsman.core.buffers.Batch`'s
    fields with a time axis first, ``obs`` the :class:`Sequence` the memory reads."""

    obs: Sequence
    action: torch.Tensor  # [T, B, A], normalized to [-1, 1]
    reward: torch.Tensor  # [T, B]
    next_obs: torch.Tensor  # [T, B, obs_dim], the true next observation, also at episode ends
    terminated: torch.Tensor  # [T, B]
    truncated: torch.Tensor  # [T, B]


class SequenceReplayBuffer(ReplayBuffer):
    """A :class:`ReplayBuffer` that also stores the memory's state and the episode starts, and
    samples runs of ``burn_in + seq_len`` consecutive steps (see the module docstring):
    :meth:`sample` of a batch size gives ``batch_size // seq_len`` of them, as many steps with a
    loss as the batch size. ``capacity`` is rounded up to a multiple of ``num_envs``."""

    FIELDS = (*ReplayBuffer.FIELDS, "state", "start")

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, state_size: int,
                 seq_len: int, burn_in: int = 0, num_envs: int = 1,
                 device: str | torch.device = "cpu") -> None:
        if seq_len < 1 or burn_in < 0:
            raise ValueError(f"seq_len must be at least 1 and burn_in 0 or more, got {seq_len} "
                             f"and {burn_in}.")
        capacity = -(-capacity // num_envs) * num_envs
        super().__init__(capacity, obs_dim, action_dim, device)
        self.seq_len, self.length, self.num_envs = seq_len, burn_in + seq_len, num_envs
        self.state = torch.zeros(capacity, state_size, device=self.device)
        self.start = torch.zeros(capacity, device=self.device)

    def add(self, obs: np.ndarray, action: np.ndarray | torch.Tensor, reward: float,  # type: ignore[override]
            next_obs: np.ndarray, terminated: bool, truncated: bool, *,
            state: torch.Tensor, start: float) -> None:
        """Store one transition with the memory's ``state`` before it read ``obs`` (zero where
        ``start``, the episode-start flag, is 1)."""
        i = self.pos
        self.state[i] = state
        self.start[i] = float(start)
        super().add(obs, action, reward, next_obs, terminated, truncated)

    def sample(self, batch_size: int,  # type: ignore[override]  # runs, not transitions
               generator: torch.Generator | None = None) -> SequenceBatch:
        """``batch_size // seq_len`` runs (at least one) of ``burn_in + seq_len`` steps."""
        return self.sample_sequences(max(1, batch_size // self.seq_len), self.length, generator)

    def sample_sequences(self, batch_size: int, length: int,
                         generator: torch.Generator | None = None) -> SequenceBatch:
        """``batch_size`` runs of ``length`` consecutive steps of one env each, their first steps
        drawn uniformly (with replacement) among the runs fully collected."""
        span = (length - 1) * self.num_envs
        if self.size <= span:
            raise ValueError(
                f"a run of {length} steps needs {span + 1} transitions in the buffer, it holds "
                f"{self.size}."
            )
        # by age (0: the newest row): a run's last row is `span` rows younger than its first
        age = torch.randint(span, self.size, (batch_size,), device=self.device,
                            generator=generator)
        first = (self.pos - 1 - age) % self.capacity
        offsets = torch.arange(length, device=self.device) * self.num_envs
        rows = (first.unsqueeze(0) + offsets.unsqueeze(1)) % self.capacity  # [T, B]
        return SequenceBatch(Sequence(self.obs[rows], self.start[rows], self.state[first]),
                             self.action[rows], self.reward[rows], self.next_obs[rows],
                             self.terminated[rows], self.truncated[rows])
