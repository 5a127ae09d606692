"""Running observation normalization and return-based reward scaling (as in SB3's VecNormalize).

- :class:`ObsNormalizer` is a module: its statistics are buffers, so they travel in the policy's
  ``state_dict`` (checkpoints) and a loaded policy normalizes raw observations by itself. In
  training, the collector's view of the observations (:mod:`helmsman.training.collector`) calls
  :meth:`ObsNormalizer.update` on the observations it collects and applies the statistics where
  the loop's networks read them; evaluation and deployment only apply them.
- :class:`RewardScaler` divides rewards by the running standard deviation of the discounted
  return (not of the reward: Engstrom et al. 2020, arXiv 2005.12729, "reward scaling"). It only
  shapes what the learner sees; logged and evaluated returns are always the env's own.
"""

from __future__ import annotations

from typing import cast

import numpy as np
import torch
from torch import nn

EPS = 1e-8


class ObsNormalizer(nn.Module):
    """``clip((obs - mean) / sqrt(var + eps), -clip, clip)``; the identity when disabled.

    ``forward(obs: [..., obs_dim]) -> [..., obs_dim]`` (float32). Statistics are float64 buffers,
    merged batch by batch with the parallel-variance formula (Chan et al.).
    """

    mean: torch.Tensor  # buffers (register_buffer), declared for the type checker
    var: torch.Tensor
    count: torch.Tensor

    def __init__(self, obs_dim: int, enabled: bool = True, clip: float = 10.0) -> None:
        super().__init__()
        self.enabled, self.clip = enabled, clip
        self.register_buffer("mean", torch.zeros(obs_dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(obs_dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(EPS, dtype=torch.float64))

    def update(self, obs: torch.Tensor | np.ndarray) -> None:
        """Fold a batch ``[B, obs_dim]`` of raw observations into the statistics."""
        if not self.enabled:
            return
        views = self._cpu_views()
        one = (obs.numel() if isinstance(obs, torch.Tensor) else np.size(obs)) == self.mean.shape[0]
        if views is not None and one:
            # One observation on CPU (the on-policy loop's every step with one env): in numpy on the
            # buffers' memory, several times faster than a dozen torch calls on [obs_dim] vectors,
            # and the arithmetic below in the same order (the batch mean of one row is the row, its
            # variance 0), so the same bits.
            mean, var, count = views
            x = obs.detach().numpy() if isinstance(obs, torch.Tensor) else np.asarray(obs)
            x = x.astype(np.float64).reshape(-1)
            delta, total = x - mean, count + 1
            mean += delta / total
            var[:] = (var * count + np.square(delta) * count / total) / total
            count[...] = total
            return
        self._update_batch(torch.as_tensor(obs, device=self.mean.device))

    @torch.no_grad()
    def _update_batch(self, obs: torch.Tensor) -> None:
        x = obs.to(torch.float64).reshape(-1, self.mean.shape[0])
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, total = batch_mean - self.mean, self.count + n
        self.mean += delta * n / total
        spread = self.var * self.count + batch_var * n + delta.square() * self.count * n / total
        self.var.copy_(spread / total)
        self.count.copy_(total)

    def _cpu_views(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """numpy views of the statistics (``mean``, ``var``, ``count``) where they live on CPU, else
        None; kept while the buffers stay the same tensors (``load_state_dict`` copies into them,
        ``.to(device)`` replaces them)."""
        buffers = cast(dict[str, torch.Tensor], self._buffers)  # all three are set in __init__
        key = (buffers["mean"], buffers["var"], buffers["count"])
        if key[0].device.type != "cpu":
            return None
        cached = self.__dict__.get("_views")
        if (
            cached is None
            or cached[0][0] is not key[0]
            or cached[0][1] is not key[1]
            or cached[0][2] is not key[2]
        ):
            cached = self.__dict__["_views"] = (key, tuple(t.numpy() for t in key))
        return cast(tuple[np.ndarray, np.ndarray, np.ndarray], cached[1])

    def normalized(self, raw: np.ndarray, device: torch.device) -> torch.Tensor:
        """``forward(raw as float32)`` of raw numpy observations, on ``device`` in torch's own
        memory (see :class:`helmsman.training.collector.NormalizedObservations`). On CPU it is
        computed in numpy: the same elementwise float64 operations (min and max for the clamp), so
        the same bits, without a torch call per operation."""
        views = self._cpu_views()
        if views is None:
            return self(torch.tensor(np.asarray(raw), dtype=torch.float32, device=device))
        x = np.asarray(raw, dtype=np.float32)
        if self.enabled:
            mean, var, _ = views
            z = (x.astype(np.float64) - mean) / np.sqrt(var + EPS)
            x = np.minimum(np.maximum(z, -self.clip), self.clip).astype(np.float32)
        moved = torch.from_numpy(x).to(device)
        return moved.clone() if device.type == "cpu" else moved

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

    def __init__(
        self, num_envs: int, gamma: float, enabled: bool = True, clip: float = 10.0
    ) -> None:
        self.enabled, self.gamma, self.clip = enabled, gamma, clip
        self.ret = np.zeros(num_envs, dtype=np.float64)
        self.mean, self.var, self.count = 0.0, 1.0, EPS

    def scale(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        reward = np.asarray(reward, dtype=np.float64)
        if not self.enabled:
            return reward
        self.ret = self.ret * self.gamma + reward
        n = self.ret.size
        # one env: its return is the batch's mean, with variance 0 (numpy's mean and var of one
        # value give the same, at several times the cost per env step)
        if n == 1:
            batch_mean, batch_var = float(self.ret[0]), 0.0
        else:
            batch_mean, batch_var = float(self.ret.mean()), float(self.ret.var())
        delta, total = batch_mean - self.mean, self.count + n
        self.mean += delta * n / total
        self.var = (
            self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        ) / total
        self.count = total
        self.ret[np.asarray(done, dtype=bool)] = 0.0
        return np.clip(reward / np.sqrt(self.var + EPS), -self.clip, self.clip)

    def state_dict(self) -> dict:
        return {
            "ret": torch.as_tensor(self.ret),
            "mean": self.mean,
            "var": self.var,
            "count": self.count,
        }

    def load_state_dict(self, state: dict) -> None:
        self.ret = state["ret"].numpy().astype(np.float64).copy()
        self.mean, self.var = float(state["mean"]), float(state["var"])
        self.count = float(state["count"])
