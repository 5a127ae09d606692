"""Replay storage, preallocated as torch tensors on the training device."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class Batch(NamedTuple):
    """A sampled minibatch; ``B`` is the batch size."""

    obs: torch.Tensor  # [B, obs_dim]
    action: torch.Tensor  # [B, A], normalized to [-1, 1]
    reward: torch.Tensor  # [B]
    next_obs: torch.Tensor  # [B, obs_dim], the true next observation, also at episode ends
    terminated: torch.Tensor  # [B], 1.0 where the MDP ended: no bootstrap
    truncated: torch.Tensor  # [B], 1.0 where a time limit cut the episode: bootstrap anyway


class ReplayBuffer:
    """A ring buffer of transitions, all fields preallocated at ``capacity``.

    ``terminated`` and ``truncated`` are kept apart: a Bellman target bootstraps through a
    time-limit truncation (the state was not terminal, only the episode was cut) and not
    through a termination. ``next_obs`` is always the observation the step returned, so at an
    episode end it is the true final observation, never the first one of the next episode.
    """

    FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated")

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, device: str | torch.device = "cpu") -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}.")
        self.capacity = capacity
        self.device = torch.device(device)
        f32 = dict(dtype=torch.float32, device=self.device)
        self.obs = torch.zeros(capacity, obs_dim, **f32)
        self.action = torch.zeros(capacity, action_dim, **f32)
        self.reward = torch.zeros(capacity, **f32)
        self.next_obs = torch.zeros(capacity, obs_dim, **f32)
        self.terminated = torch.zeros(capacity, **f32)
        self.truncated = torch.zeros(capacity, **f32)
        self.pos = 0  # where the next transition goes
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray | torch.Tensor,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
    ) -> None:
        """Store one transition (overwriting the oldest once full)."""
        i = self.pos
        self.obs[i] = torch.as_tensor(obs, dtype=torch.float32)
        self.action[i] = torch.as_tensor(action, dtype=torch.float32)
        self.reward[i] = float(reward)
        self.next_obs[i] = torch.as_tensor(next_obs, dtype=torch.float32)
        self.terminated[i] = float(terminated)
        self.truncated[i] = float(truncated)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """``batch_size`` transitions drawn uniformly with replacement."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer.")
        idx = torch.randint(0, self.size, (batch_size,), device=self.device, generator=generator)
        return Batch(*(getattr(self, name)[idx] for name in self.FIELDS))

    def state_dict(self) -> dict:
        """The filled part of the buffer (CPU tensors) and its ring position."""
        return {
            "capacity": self.capacity,
            "pos": self.pos,
            "size": self.size,
            **{name: getattr(self, name)[: self.size].cpu().clone() for name in self.FIELDS},
        }

    def load_state_dict(self, state: dict) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(f"buffer capacity differs: saved {state['capacity']}, this buffer {self.capacity}.")
        self.pos, self.size = int(state["pos"]), int(state["size"])
        for name in self.FIELDS:
            getattr(self, name)[: self.size] = state[name].to(self.device)
