"""Transition storage, preallocated as torch tensors: replay ring buffers (HER too) and rollouts."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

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


def continuation(batch: Batch, gamma: float) -> torch.Tensor:
    """``[B]``: the weight of the bootstrap ``Q(next_obs)`` in a Bellman target,
    ``gamma^k (1 - terminated)``: ``gamma`` for a one-step :class:`Batch`, the ``discount`` field
    ``[B]`` of an n-step batch (:class:`helmsman.core.nstep.NStepBatch`). A truncation
    bootstraps; a termination does not."""
    discount = getattr(batch, "discount", None)
    return (gamma if discount is None else discount) * (1.0 - batch.terminated)


class ReplayBuffer:
    """A ring buffer of transitions, all fields preallocated at ``capacity``.

    ``terminated`` and ``truncated`` are kept apart: a Bellman target bootstraps through a
    time-limit truncation (the state was not terminal, only the episode was cut) and not
    through a termination. ``next_obs`` is always the observation the step returned, so at an
    episode end it is the true final observation, never the first one of the next episode.
    """

    FIELDS: tuple[str, ...] = ("obs", "action", "reward", "next_obs", "terminated", "truncated")

    def __init__(
        self, capacity: int, obs_dim: int, action_dim: int, device: str | torch.device = "cpu",
        obs_dtype: torch.dtype = torch.float32, next_obs_dim: int | None = None,
    ) -> None:
        """``obs_dtype`` is the observations' storage (``torch.uint8`` for pixel frames: a
        quarter of float32's bytes, and the encoder scales them itself); ``next_obs_dim`` the
        width of what is stored for ``next_obs`` (:class:`FrameStackReplayBuffer`: one frame)."""
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}.")
        self.capacity = capacity
        self.device = torch.device(device)
        f32: dict[str, Any] = dict(dtype=torch.float32, device=self.device)
        self.obs = torch.zeros(capacity, obs_dim, dtype=obs_dtype, device=self.device)
        self.action = torch.zeros(capacity, action_dim, **f32)
        self.reward = torch.zeros(capacity, **f32)
        width = obs_dim if next_obs_dim is None else next_obs_dim
        self.next_obs = torch.zeros(capacity, width, dtype=obs_dtype, device=self.device)
        self.terminated = torch.zeros(capacity, **f32)
        self.truncated = torch.zeros(capacity, **f32)
        self.pos = 0  # where the next transition goes
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, action: np.ndarray | torch.Tensor, reward: float,
            next_obs: np.ndarray, terminated: bool, truncated: bool) -> None:
        """Store one transition (overwriting the oldest once full)."""
        i = self.pos
        self.obs[i] = torch.as_tensor(obs, dtype=self.obs.dtype)
        self.action[i] = torch.as_tensor(action, dtype=torch.float32)
        self.reward[i] = float(reward)
        self.next_obs[i] = torch.as_tensor(next_obs, dtype=self.next_obs.dtype)
        self.terminated[i] = float(terminated)
        self.truncated[i] = float(truncated)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """``batch_size`` transitions drawn uniformly with replacement."""
        return self.sample_rows(batch_size, generator)[2]

    def sample_rows(self, batch_size: int, generator: torch.Generator | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor, Any]:
        """``(rows, next_rows, batch)``: :meth:`sample`'s batch with the rows whose ``obs`` and
        whose ``next_obs`` it holds, each ``[batch_size]`` (the same rows here; an n-step
        return's last row for its ``next_obs``): a multi-input buffer reads its frames there."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer.")
        idx = torch.randint(0, self.size, (batch_size,), device=self.device, generator=generator)
        return idx, idx, Batch(*(getattr(self, name)[idx] for name in ReplayBuffer.FIELDS))

    def cut_episode(self) -> None:
        """The running episode ends here without a last step (a resume that starts fresh
        episodes): a plain buffer keeps no episodes, so nothing changes."""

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
            raise ValueError(
                f"buffer capacity differs: saved {state['capacity']}, this buffer {self.capacity}."
            )
        self.pos, self.size = int(state["pos"]), int(state["size"])
        for name in self.FIELDS:
            getattr(self, name)[: self.size] = state[name].to(self.device)


class FrameStackReplayBuffer(ReplayBuffer):
    """A replay buffer of stacked ``uint8`` frames that stores each ``next_obs`` as its newest
    frame alone.

    A frame stack's next observation is its observation shifted by one frame with the new frame
    last (``next[..., C:] == obs[..., C:]`` shifted: the oldest frame drops out), and a
    transition's ``next_obs`` is always the true next observation of the same episode (the final
    one at an episode's end), so ``next_obs`` is rebuilt exactly at sampling from ``obs`` and the
    stored frame, with no episode bookkeeping. Per transition that is ``n + 1`` frames instead
    of ``2n`` (``n`` frames stacked, flat HWC ``[H * W * n * C]`` observations). The sampled
    indices are drawn as :class:`ReplayBuffer` draws them."""

    def __init__(self, capacity: int, shape: tuple[int, int, int], action_dim: int,
                 device: str | torch.device = "cpu", channels: int = 3) -> None:
        h, w, stacked = shape
        super().__init__(capacity, h * w * stacked, action_dim, device, torch.uint8,
                         next_obs_dim=h * w * channels)
        self.shape, self.channels = (h, w, stacked), channels

    def add(self, obs: np.ndarray, action: np.ndarray | torch.Tensor, reward: float,
            next_obs: np.ndarray, terminated: bool, truncated: bool) -> None:
        newest = np.asarray(next_obs).reshape(self.shape)[..., -self.channels:].reshape(-1)
        super().add(obs, action, reward, newest, terminated, truncated)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer.")
        idx = torch.randint(0, self.size, (batch_size,), device=self.device, generator=generator)
        obs = self.obs[idx]
        h, w, _ = self.shape
        frames = obs.view(batch_size, *self.shape)[..., self.channels:]
        newest = self.next_obs[idx].view(batch_size, h, w, self.channels)
        next_obs = torch.cat([frames, newest], dim=-1).reshape(batch_size, -1)
        return Batch(obs, self.action[idx], self.reward[idx], next_obs, self.terminated[idx],
                     self.truncated[idx])


HER_STRATEGIES = ("future", "final", "episode")
"""Where HER's relabelled goals come from (see :class:`HerReplayBuffer`)."""


@dataclass(frozen=True)
class HerSpec:
    """What Hindsight Experience Replay relabels with: where the goals sit in a flat observation,
    how the env rewards one, and how many relabelled goals per real one come from where."""

    achieved: slice
    """The achieved goal's entries in an observation."""
    desired: slice
    """The desired goal's entries in an observation."""
    compute_reward: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
    """The env's ``compute_reward(achieved_goal: [R, G], desired_goal: [R, G], infos: [R])``,
    ``[R]`` rewards."""
    k: int = 4
    """Relabelled goals per real one: a sampled transition is relabelled with probability
    k/(k+1)."""
    strategy: str = "future"
    """One of :data:`HER_STRATEGIES`."""

    def __post_init__(self) -> None:
        if self.strategy not in HER_STRATEGIES:
            raise ValueError(
                f"unknown HER strategy {self.strategy!r}; use one of {', '.join(HER_STRATEGIES)}."
            )
        if self.k < 0:
            raise ValueError(f"HER's k must be 0 or more, got {self.k}.")


class HerReplayBuffer(ReplayBuffer):
    """A replay buffer that relabels goals as it samples: Hindsight Experience Replay
    (Andrychowicz et al. 2017, arXiv 1707.01495), with online sampling as Stable-Baselines3 does.

    Observations are the flat vectors of :class:`~helmsman.training.envs.FlatDictObservation`;
    ``achieved`` and ``desired`` are the slices of the achieved and desired goal in them. A sampled
    transition is relabelled with probability ``k / (k + 1)`` (``k`` relabelled goals per real one):
    its desired goal, in ``obs`` and ``next_obs`` alike, becomes a goal achieved in the same
    episode, and its reward is recomputed by the env's ``compute_reward(achieved_goal, desired_goal,
    infos)`` (vectorized over the batch, as Gymnasium-Robotics' envs are; ``infos`` is an array of
    empty dicts, since infos are not stored). Strategies:

    - ``future``: the goal achieved after a uniformly drawn step ``t' >= t`` of the episode (the
      transition's own next state included);
    - ``final``: the goal achieved after the episode's last step;
    - ``episode``: the goal achieved after a uniformly drawn step of the whole episode.

    An episode still running counts up to its newest transition; one cut by a resume that starts
    fresh episodes is closed there (:meth:`cut_episode`). ``terminated`` is kept as stored.
    Episodes are kept as absolute transition counts (``t``: the transition's, ``episode_start``,
    ``episode_end``: -1 while it runs), so when the ring has overwritten the start of an episode,
    only its transitions still stored are drawn from.
    """

    FIELDS = ReplayBuffer.FIELDS + ("t", "episode_start", "episode_end")
    STRATEGIES = HER_STRATEGIES
    t: torch.Tensor  # the three set in __init__'s loop, declared for the type checker
    episode_start: torch.Tensor
    episode_end: torch.Tensor

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, her: HerSpec,
                 device: str | torch.device = "cpu") -> None:
        super().__init__(capacity, obs_dim, action_dim, device)
        self.achieved, self.desired = her.achieved, her.desired
        self.compute_reward, self.k, self.strategy = her.compute_reward, her.k, her.strategy
        for name in ("t", "episode_start", "episode_end"):
            setattr(self, name, torch.zeros(capacity, dtype=torch.long, device=self.device))
        self.added = 0  # transitions ever added: the absolute count of the next one
        self.current_start = 0  # the absolute count where the running episode began

    def add(self, obs: np.ndarray, action: np.ndarray | torch.Tensor, reward: float,
            next_obs: np.ndarray, terminated: bool, truncated: bool) -> None:
        i, t = self.pos, self.added
        super().add(obs, action, reward, next_obs, terminated, truncated)
        self.t[i], self.episode_start[i], self.episode_end[i] = t, self.current_start, -1
        self.added += 1
        if terminated or truncated:
            self._close(t)

    def _close(self, last: int) -> None:
        """End the running episode at the absolute transition ``last``; the next one starts."""
        first = max(self.current_start, self.added - self.size)  # the part still stored
        self.episode_end[torch.arange(first, last + 1, device=self.device) % self.capacity] = last
        self.current_start = self.added

    def cut_episode(self) -> None:
        """Close the running episode at the newest transition: a resume that starts fresh
        episodes (``--no-env-snapshot``, async envs) cut it, and the next transitions belong to
        another episode, whose goals must not relabel this one's. Its transitions keep their flags
        (the newest is neither terminated nor truncated, and it bootstraps from its true next
        observation, as it did)."""
        if self.current_start < self.added:
            self._close(self.added - 1)

    def sample_rows(self, batch_size: int, generator: torch.Generator | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor, Any]:
        idx, _, batch = super().sample_rows(batch_size, generator)
        dev = self.device
        relabel = torch.rand(batch_size, device=dev, generator=generator) < self.k / (self.k + 1)
        u = torch.rand(batch_size, device=dev, generator=generator)
        rows = torch.nonzero(relabel).squeeze(1)
        if len(rows) == 0:
            return idx, idx, batch
        drawn, (idx, u) = idx, (idx[rows], u[rows])
        end = self.episode_end[idx]
        end = torch.where(end < 0, torch.full_like(end, self.added - 1), end)
        if self.strategy == "future":
            first = self.t[idx]
        elif self.strategy == "episode":
            first = self.episode_start[idx].clamp(min=self.added - self.size)
        else:
            first = end
        span = end - first + 1
        source = (first + (u * span).long().clamp(max=span - 1)) % self.capacity
        goal = self.next_obs[source, self.achieved]  # [R, goal_dim]
        obs, next_obs, reward = batch.obs, batch.next_obs, batch.reward
        obs[rows, self.desired] = goal
        next_obs[rows, self.desired] = goal
        achieved = next_obs[rows, self.achieved].cpu().numpy()
        infos = np.array([{} for _ in range(len(rows))])
        new = self.compute_reward(achieved, goal.cpu().numpy(), infos)
        reward[rows] = torch.as_tensor(np.asarray(new, dtype=np.float32).reshape(-1), device=dev)
        return drawn, drawn, batch

    def state_dict(self) -> dict:
        return {**super().state_dict(), "added": self.added, "current_start": self.current_start}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.added, self.current_start = int(state["added"]), int(state["current_start"])


class RolloutRow(NamedTuple):
    """One row of a rollout: a step of the ``N`` envs (:class:`RolloutBuffer` says each field)."""

    obs: torch.Tensor | np.ndarray  # [N, obs_dim]
    sample: torch.Tensor | np.ndarray  # [N, A]
    log_prob: torch.Tensor | np.ndarray  # [N]
    reward: torch.Tensor | np.ndarray  # [N]
    value: torch.Tensor | np.ndarray  # [N]
    terminated: torch.Tensor | np.ndarray  # [N]
    truncated: torch.Tensor | np.ndarray  # [N]
    final_value: torch.Tensor | np.ndarray  # [N]
    next_obs: torch.Tensor | np.ndarray  # [N, obs_dim]


class RolloutBuffer:
    """One on-policy rollout over ``[T, N]`` (``T`` steps of ``N`` parallel envs), preallocated.

    Row ``t`` holds the transition taken from ``obs[t]``:

    - ``obs: [T, N, obs_dim]``: the observation the policy saw (normalized, when observation
      normalization is on, with the statistics of that moment, so the stored ``log_prob`` can be
      recomputed exactly).
    - ``sample: [T, N, A]``: the stored action sample in normalized units: the *unclipped*
      Gaussian sample (the env got it clipped to the bounds); for the squashed policy, the
      pre-tanh ``u`` (so the likelihood ratio needs no atanh); for the Beta policy, the latent
      ``x`` in ``(0, 1)`` whose action on ``[-1, 1]`` is ``2x - 1`` (``x`` keeps its precision near
      the lower bound, where ``2x - 1`` would round to -1).
    - ``log_prob, reward, value, terminated, truncated: [T, N]``.
    - ``final_value: [T, N]``: ``V`` of the true final observation where the episode ended at row
      ``t`` (bootstrapped where ``truncated``), 0 elsewhere.
    - ``next_obs: [T, N, obs_dim]``: the observation the step returned, normalized as ``obs[t + 1]``
      is (which it equals inside an episode); at an episode's end the true final observation, not
      the next episode's first (CAPS's temporal term reads it).
    """

    FIELDS = RolloutRow._fields
    # the fields __init__'s loop sets, declared for the type checker
    log_prob: torch.Tensor
    reward: torch.Tensor
    value: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    final_value: torch.Tensor

    def __init__(self, n_steps: int, num_envs: int, obs_dim: int, action_dim: int,
                 device: str | torch.device = "cpu",
                 obs_dtype: torch.dtype = torch.float32) -> None:
        """``obs_dtype`` stores ``obs`` and ``next_obs`` (``torch.uint8`` for pixel frames: a
        quarter of float32's memory, and the same values, which the encoders scale)."""
        if n_steps < 1 or num_envs < 1:
            raise ValueError(
                f"n_steps and num_envs must be at least 1, got {n_steps} and {num_envs}."
            )
        self.n_steps, self.num_envs = n_steps, num_envs
        self.device = torch.device(device)
        f32: dict[str, Any] = dict(dtype=torch.float32, device=self.device)
        self.obs = torch.zeros(n_steps, num_envs, obs_dim, dtype=obs_dtype, device=self.device)
        self.sample = torch.zeros(n_steps, num_envs, action_dim, **f32)
        for name in self.FIELDS[2:-1]:
            setattr(self, name, torch.zeros(n_steps, num_envs, **f32))
        self.next_obs = torch.zeros_like(self.obs)
        self.pos = 0  # rows filled
        on_cpu = self.device.type == "cpu"
        self._views = [getattr(self, name).numpy() for name in self.FIELDS] if on_cpu else None

    def __len__(self) -> int:
        return self.pos

    @property
    def full(self) -> bool:
        return self.pos == self.n_steps

    def add(self, row: RolloutRow) -> None:
        """Store one row: tensors or arrays ``[N, ...]`` (flags as 0/1 or bools)."""
        if self.full:
            raise ValueError("the rollout buffer is full; reset() it after the update.")
        t = self.pos
        if self._views is not None:  # CPU: numpy writes into the tensors' memory, a torch call less
            for view, x in zip(self._views, row, strict=True):
                view[t] = x.detach().numpy() if isinstance(x, torch.Tensor) else x
        else:
            for name, x in zip(self.FIELDS, row, strict=True):
                store = getattr(self, name)
                store[t] = torch.as_tensor(x, dtype=store.dtype, device=self.device)
        self.pos += 1

    def reset(self) -> None:
        self.pos = 0

    def rows(self) -> dict[str, torch.Tensor]:
        """The filled rows, ``{field: [pos, N, ...]}`` (views, not copies)."""
        return {name: getattr(self, name)[: self.pos] for name in self.FIELDS}

    def state_dict(self) -> dict:
        return {
            "n_steps": self.n_steps,
            "num_envs": self.num_envs,
            "pos": self.pos,
            **{name: t.cpu().clone() for name, t in self.rows().items()},
        }

    def load_state_dict(self, state: dict) -> None:
        if (state["n_steps"], state["num_envs"]) != (self.n_steps, self.num_envs):
            saved = f"[{state['n_steps']}, {state['num_envs']}]"
            raise ValueError(
                f"rollout shape differs: saved {saved}, "
                f"this buffer [{self.n_steps}, {self.num_envs}]."
            )
        self.pos = int(state["pos"])
        for name in self.FIELDS:
            # Checkpoints from before CAPS have no next_obs; their runs have CAPS off, which never
            # reads it.
            if name in state:
                getattr(self, name)[: self.pos] = state[name].to(self.device)
