"""Running observation normalization and return-based reward scaling (as in SB3's VecNormalize).

- :class:`ObsNormalizer` is a module: its statistics are buffers, so they travel in the policy's
  ``state_dict`` (checkpoints) and a loaded policy normalizes raw observations by itself. The
  training loop calls :meth:`ObsNormalizer.update` on every batch of observations it receives;
  evaluation and deployment only apply it.
- :class:`RewardScaler` divides rewards by the running standard deviation of the discounted
  return (not of the reward: Engstrom et al. 2020, arXiv 2005.12729, "reward scaling"). It only
  shapes what the learner sees; logged and evaluated returns are always the env's own.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

EPS = 1e-8


class ObsNormalizer(nn.Module):
    """``clip((obs - mean) / sqrt(var + eps), -clip, clip)``; the identity when disabled.

    ``forward(obs: [..., obs_dim]) -> [..., obs_dim]`` (float32). Statistics are float64 buffers,
    merged batch by batch with the parallel-variance formula (Chan et al.).
    """

    def __init__(self, obs_dim: int, enabled: bool = True, clip: float = 10.0) -> None:
        super().__init__()
        self.enabled, self.clip = enabled, clip
        self.register_buffer("mean", torch.zeros(obs_dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(obs_dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(EPS, dtype=torch.float64))

    @torch.no_grad()
    def update(self, obs: torch.Tensor) -> None:
        """Fold a batch ``[B, obs_dim]`` of raw observations into the statistics."""
        if not self.enabled:
            return
        x = obs.to(torch.float64).reshape(-1, self.mean.shape[0])
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, total = batch_mean - self.mean, self.count + n
        self.mean += delta * n / total
        self.var.copy_((self.var * self.count + batch_var * n + delta.square() * self.count * n / total) / total)
        self.count.copy_(total)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return obs.to(torch.float32)
        z = (obs.to(torch.float64) - self.mean) / torch.sqrt(self.var + EPS)
        return torch.clamp(z, -self.clip, self.clip).to(torch.float32)


class RewardScaler:
    """Scales rewards of ``N`` parallel envs by the running std of their discounted return.

    ``scale(reward: [N], done: [N]) -> [N]``: updates ``R <- gamma R + r`` per env, folds ``R``
    into the running variance, returns ``clip(r / sqrt(var + eps))`` and zeroes ``R`` where an
    episode ended. Disabled, it returns the rewards unchanged.
    """

    def __init__(self, num_envs: int, gamma: float, enabled: bool = True, clip: float = 10.0) -> None:
        self.enabled, self.gamma, self.clip = enabled, gamma, clip
        self.ret = np.zeros(num_envs, dtype=np.float64)
        self.mean, self.var, self.count = 0.0, 1.0, EPS

    def scale(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        reward = np.asarray(reward, dtype=np.float64)
        if not self.enabled:
            return reward
        self.ret = self.ret * self.gamma + reward
        batch_mean, batch_var, n = float(self.ret.mean()), float(self.ret.var()), self.ret.size
        delta, total = batch_mean - self.mean, self.count + n
        self.mean += delta * n / total
        self.var = (self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total
        self.count = total
        self.ret[np.asarray(done, dtype=bool)] = 0.0
        return np.clip(reward / np.sqrt(self.var + EPS), -self.clip, self.clip)

    def state_dict(self) -> dict:
        return {"ret": torch.as_tensor(self.ret), "mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.ret = state["ret"].numpy().astype(np.float64).copy()
        self.mean, self.var, self.count = float(state["mean"]), float(state["var"]), float(state["count"])
