"""Networks: ``mlp()``, the squashed-Gaussian actor and a critic ensemble run as one batched matmul.

Actors work in the *normalized* action space ``[-1, 1]^A``: the actor's distribution is a
:class:`~helmsman.distributions.SquashedGaussian` on ``[-1, 1]``, critics and replay buffers see
normalized actions, and only :meth:`SquashedGaussianActor.act` maps onto the environment's own
bounds ``c + s * a`` (asymmetric ones included). Working on ``[-1, 1]`` makes entropy (and so SAC's
default target entropy ``-dim(A)``) mean the same thing on every environment, whatever its units.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from helmsman.distributions import LOG_STD_MAX, LOG_STD_MIN, Jacobian, SquashedGaussian


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int | None, activation: type[nn.Module] = nn.ReLU) -> nn.Sequential:
    """``Linear -> activation`` for each hidden width, then a final ``Linear`` to ``out_dim``.

    With ``out_dim=None`` the stack ends on the last hidden activation (a feature trunk).
    """
    layers: list[nn.Module] = []
    last = in_dim
    for width in hidden:
        layers += [nn.Linear(last, width), activation()]
        last = width
    if out_dim is not None:
        layers.append(nn.Linear(last, out_dim))
    return nn.Sequential(*layers)


class SquashedGaussianActor(nn.Module):
    """State-dependent squashed Gaussian policy: a trunk and one head for mean and log-std.

    ``forward(obs: [B, obs_dim]) -> (mean, log_std)``, each ``[B, A]``; the log-std is clamped
    by the distribution to ``[log_std_min, log_std_max]``.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        low: np.ndarray,
        high: np.ndarray,
        hidden: Sequence[int] = (256, 256),
        jacobian: Jacobian = "exact",
        log_std_min: float = LOG_STD_MIN,
        log_std_max: float = LOG_STD_MAX,
    ) -> None:
        super().__init__()
        self.trunk = mlp(obs_dim, hidden, None)
        self.head = nn.Linear(hidden[-1], 2 * action_dim)
        self.action_dim = action_dim
        self.jacobian: Jacobian = jacobian
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        low_t = torch.as_tensor(np.asarray(low, dtype=np.float64), dtype=torch.float32)
        high_t = torch.as_tensor(np.asarray(high, dtype=np.float64), dtype=torch.float32)
        self.register_buffer("action_loc", (high_t + low_t) / 2.0)
        self.register_buffer("action_scale", (high_t - low_t) / 2.0)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.head(self.trunk(obs)).chunk(2, dim=-1)
        return mean, log_std

    def dist(self, obs: torch.Tensor) -> SquashedGaussian:
        """The policy at ``obs`` on the normalized action space ``[-1, 1]``."""
        mean, log_std = self(obs)
        return SquashedGaussian(mean, log_std, -1.0, 1.0, self.jacobian, self.log_std_min, self.log_std_max)

    def to_env(self, action_unit: torch.Tensor) -> torch.Tensor:
        """Map normalized actions ``[-1, 1]`` onto the environment's bounds."""
        return self.action_loc + self.action_scale * action_unit

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """One action (or a batch) in the environment's units, from raw observations."""
        obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=self.action_loc.device)
        single = obs_t.ndim == 1
        if single:
            obs_t = obs_t.unsqueeze(0)
        dist = self.dist(obs_t)
        action = dist.mode if deterministic else dist.sample()[0]
        out = self.to_env(action).cpu().numpy()
        return out[0] if single else out


class CriticEnsemble(nn.Module):
    """``n`` independent Q networks evaluated together: ``forward(obs, action) -> [n, B]``.

    The members' weights are stacked (``[n, in, out]`` per layer) so a forward pass is one
    batched matmul per layer instead of ``n`` modules called in turn. Each member is
    initialised like an ``nn.Linear`` stack (uniform in ``+-1/sqrt(fan_in)``), independently.
    """

    def __init__(self, obs_dim: int, action_dim: int, hidden: Sequence[int] = (256, 256), n: int = 2) -> None:
        super().__init__()
        self.n = n
        dims = [obs_dim + action_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(n, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs: torch.Tensor, action: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """Q-values ``[n, B]`` for ``obs: [B, obs_dim]`` and ``action: [B, A]`` (normalized).

        With ``detach=True`` the parameters enter the graph detached: gradients reach the
        action (SAC's and TD3's actor losses need them) but never the critic's weights.
        """
        x = torch.cat([obs, action], dim=-1)  # [B, D], the same input for every member
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if detach:
                w, b = w.detach(), b.detach()
            # [B, D] @ [n, D, H] broadcasts to [n, B, H] on the first layer.
            x = torch.baddbmm(b, x, w) if x.ndim == 3 else torch.matmul(x, w) + b
            if i < last:
                x = torch.relu(x)
        return x.squeeze(-1)
