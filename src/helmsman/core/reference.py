"""A float64 NumPy reference of the seed article's squashed Gaussian policy.

It rebuilds the seed's network and random stream exactly (``np.random.seed(seed)``, then the
trunk, mean-head and log-std-head weights drawn in that order, then one ``randn`` for the
sample), so that :func:`run_seed_demo` reproduces the seed's printed output digit for digit.
:mod:`helmsman.tools.demo` recomputes the same numbers with
:class:`helmsman.core.distributions.SquashedGaussian` so the two implementations vouch for each
other.

This module is a conformance target, not a building block: training code uses
:mod:`helmsman.core.distributions` and :mod:`helmsman.core.nets`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0
EPSILON = 1e-6  # the seed's delta in log(1 - tanh(u)^2 + delta)


@dataclass(frozen=True)
class ReferenceSample:
    """One draw of the reference policy; every array is float64 ``[action_dim]``."""

    mu: np.ndarray
    log_std: np.ndarray
    u: np.ndarray
    action: np.ndarray
    gaussian_log_prob: float
    log_det_jacobian: float
    log_prob: float


class ReferencePolicy:
    """The seed's ``SquashedGaussianPolicy``: one ReLU layer of 32 units, two linear heads."""

    def __init__(
        self, state_dim: int = 3, action_dim: int = 2, action_scale: float = 2.0, seed: int = 42
    ):
        # The seed seeds NumPy's global stream and draws from it; a RandomState seeded the same
        # way yields the same numbers without touching global state.
        self.rng = np.random.RandomState(seed)
        self.action_scale = float(action_scale)
        self.W1 = self.rng.randn(state_dim, 32) * 0.1
        self.b1 = np.zeros(32)
        self.W_mu = self.rng.randn(32, action_dim) * 0.1
        self.b_mu = np.zeros(action_dim)
        self.W_log_std = self.rng.randn(32, action_dim) * 0.1
        self.b_log_std = np.zeros(action_dim)

    def forward(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and clamped log-std for one state ``[state_dim]``."""
        h = np.maximum(0.0, state @ self.W1 + self.b1)
        mu = h @ self.W_mu + self.b_mu
        log_std = np.clip(h @ self.W_log_std + self.b_log_std, LOG_STD_MIN, LOG_STD_MAX)
        return mu, log_std

    def sample(self, state: np.ndarray, deterministic: bool = False) -> ReferenceSample:
        """Draw (or take the mean), squash, and score with the seed's epsilon Jacobian."""
        mu, log_std = self.forward(state)
        std = np.exp(log_std)
        u = mu if deterministic else mu + std * self.rng.randn(*mu.shape)
        gaussian = -0.5 * np.sum(((u - mu) / std) ** 2 + 2.0 * log_std + np.log(2.0 * np.pi))
        a_unit = np.tanh(u)
        log_det = np.sum(np.log(self.action_scale) + np.log(1.0 - a_unit**2 + EPSILON))
        return ReferenceSample(mu=mu, log_std=log_std, u=u, action=a_unit * self.action_scale,
                               gaussian_log_prob=float(gaussian), log_det_jacobian=float(log_det),
                               log_prob=float(gaussian - log_det))


SEED_STATE = np.array([1.0, -0.5, 0.2])


def run_seed_demo() -> tuple[ReferenceSample, ReferenceSample]:
    """The seed's ``run_continuous_demo``: a stochastic then a deterministic sample."""
    policy = ReferencePolicy(state_dim=3, action_dim=2, action_scale=2.0, seed=42)
    stochastic = policy.sample(SEED_STATE, deterministic=False)
    deterministic = policy.sample(SEED_STATE, deterministic=True)
    return stochastic, deterministic
