"""Policy distributions over real-valued actions: exact, batched and stateless.

Two distributions cover continuous control:

- :class:`DiagGaussian` -- ``N(mean, diag(exp(log_std)^2))`` over ``[..., action_dim]``, used
  by the score-function family (REINFORCE, PPO, TRPO).
- :class:`SquashedGaussian` -- ``a = c + s * tanh(u)`` with ``u ~ DiagGaussian``, mapped onto
  per-dimension (possibly asymmetric) bounds ``[low, high]``, with ``c = (high + low) / 2`` and
  ``s = (high - low) / 2``. Its log-density carries the change-of-variables correction
  ``log pi(a) = log p(u) - sum_i log |da_i / du_i|`` (SAC, Haarnoja et al. 2018, arXiv 1812.05905,
  appendix C).

Both hold only their parameters: nothing is cached between calls, so the same object can be
sampled, scored and differentiated in any order. Every method works on any batch shape, in
float32 and float64, on CPU and CUDA; the dtype and device follow ``mean``.

Shapes: ``mean, log_std: [..., A]``; ``log_prob`` and ``entropy`` sum over the last (action)
dimension and return ``[...]``.
"""

from __future__ import annotations

import math
from typing import Literal

import torch

LOG_STD_MIN: float = -20.0
LOG_STD_MAX: float = 2.0
_LOG_2PI = math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)

Jacobian = Literal["exact", "epsilon", "none"]
JACOBIAN_EPSILON: float = 1e-6
"""The seed's delta in ``log(1 - tanh(u)^2 + delta)``."""

SampleShape = torch.Size | tuple[int, ...]


class DiagGaussian:
    """Diagonal Gaussian ``N(mean, diag(sigma^2))`` with ``sigma = exp(clamp(log_std))``.

    ``log_std`` is clamped to ``[log_std_min, log_std_max]`` (default ``[-20, 2]``): the lower
    end keeps a non-zero exploration scale (``sigma >= 2e-9``), the upper stops the variance
    from exploding. Pass ``log_std_min=-inf, log_std_max=inf`` to switch the clamp off (the
    entropy-collapse study does). The clamp passes no gradient outside its range, as in the
    seed's ``np.clip``.

    Args:
        mean: ``[..., A]``.
        log_std: ``[..., A]`` or anything that broadcasts to it (a state-independent
            ``[A]`` parameter, say).
    """

    def __init__(
        self,
        mean: torch.Tensor,
        log_std: torch.Tensor,
        log_std_min: float = LOG_STD_MIN,
        log_std_max: float = LOG_STD_MAX,
    ) -> None:
        if log_std_min > log_std_max:
            raise ValueError(f"log_std_min ({log_std_min}) must not exceed log_std_max ({log_std_max}).")
        self.mean = mean
        self.log_std = torch.clamp(log_std, log_std_min, log_std_max).expand_as(mean)
        self.std = torch.exp(self.log_std)

    @property
    def mode(self) -> torch.Tensor:
        """The most likely value, ``mean``: ``[..., A]``."""
        return self.mean

    def rsample(self, sample_shape: SampleShape = (), generator: torch.Generator | None = None) -> torch.Tensor:
        """Reparameterized sample ``mean + std * eps``, ``eps ~ N(0, I)``: ``[*sample_shape, ..., A]``.

        Gradients flow to ``mean`` and ``log_std`` (the pathwise estimator).
        """
        shape = torch.Size(sample_shape) + self.mean.shape
        eps = torch.randn(shape, dtype=self.mean.dtype, device=self.mean.device, generator=generator)
        return self.mean + self.std * eps

    def sample(self, sample_shape: SampleShape = (), generator: torch.Generator | None = None) -> torch.Tensor:
        """Like :meth:`rsample` but detached from the graph."""
        with torch.no_grad():
            return self.rsample(sample_shape, generator)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """``log N(x; mean, sigma^2)`` summed over the action dimension: ``[...]``.

        ``-1/2 sum_i [((x_i - mu_i) / sigma_i)^2 + 2 log sigma_i + log 2 pi]``; the square is taken
        of the standardized residual so that it stays finite for tiny sigma and large x.
        """
        z = (x - self.mean) / self.std
        return (-0.5 * z.square() - self.log_std - 0.5 * _LOG_2PI).sum(-1)

    def entropy(self) -> torch.Tensor:
        """Analytic differential entropy ``sum_i (1/2 + 1/2 log 2 pi + log sigma_i)``: ``[...]``."""
        return (0.5 + 0.5 * _LOG_2PI + self.log_std).sum(-1)

    def kl(self, other: DiagGaussian) -> torch.Tensor:
        """Analytic ``KL(self || other)`` summed over the action dimension: ``[...]``.

        ``sum_i log(s_o / s_i) + (s_i^2 + (m_i - m_o)^2) / (2 s_o^2) - 1/2`` (TRPO's constraint).
        """
        # 1/2 (v - 1 - log v) with v = s_i^2 / s_o^2, as expm1(d) - d (d = log v): never negative,
        # where the plain sum cancels to -3e-8 in float32 for nearly equal Gaussians.
        d = 2.0 * (self.log_std - other.log_std)
        t = ((self.mean - other.mean) / other.std).square()
        return (0.5 * (torch.expm1(d) - d).clamp_min(0.0) + 0.5 * t).sum(-1)

    def score(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Analytic score ``(d log p / d mean, d log p / d log_std)`` at ``x``, each ``[..., A]``.

        ``(x - mu) / sigma^2`` and ``(x - mu)^2 / sigma^2 - 1``, as in the seed. The derivative
        is taken with respect to the clamped ``log_std``.
        """
        diff = x - self.mean
        z = diff / self.std
        return z / self.std, z.square() - 1.0


class SquashedGaussian:
    """Tanh-squashed Gaussian on ``[low, high]``: ``a = c + s * tanh(u)``, ``u ~ DiagGaussian``.

    ``c = (high + low) / 2`` and ``s = (high - low) / 2`` per dimension; ``low`` and ``high`` are
    scalars or tensors broadcastable to ``[..., A]`` and may be asymmetric. The log-density is
    ``log pi(a) = log p(u) - sum_i [log s_i + log(1 - tanh(u_i)^2)]``. **The affine term
    ``log s_i = log((high_i - low_i) / 2)`` is included in every mode**, so the density
    integrates to one over ``[low, high]``, not only over ``[-1, 1]``.

    ``jacobian`` picks how ``log(1 - tanh(u)^2)`` is computed:

    - ``"exact"`` (default): ``2 (log 2 - u - softplus(-2u))`` (computed in ``|u|``), an
      identity that stays exact for any ``|u|`` (in float32 ``1 - tanh(u)^2`` rounds to 0 from ``|u| ~ 9`` on).
    - ``"epsilon"``: the seed's ``log(1 - tanh(u)^2 + 1e-6)``. It is biased upward: by
      ``+3.7e-5`` at ``|u| = 2.5``, ``+5.5e-3`` at ``|u| = 5``, ``+4.8`` at ``|u| = 10``, and without bound beyond, where it
      floors at ``log(1e-6) = -13.8`` while the true value falls like ``2 log 2 - 2|u|``.
    - ``"none"``: drops the tanh term (keeps ``log s``). This is *wrong* on purpose, for the
      missing-Jacobian study only.
    """

    def __init__(
        self,
        mean: torch.Tensor,
        log_std: torch.Tensor,
        low: float | torch.Tensor = -1.0,
        high: float | torch.Tensor = 1.0,
        jacobian: Jacobian = "exact",
        log_std_min: float = LOG_STD_MIN,
        log_std_max: float = LOG_STD_MAX,
    ) -> None:
        if jacobian not in ("exact", "epsilon", "none"):
            raise ValueError(f"jacobian must be 'exact', 'epsilon' or 'none', not {jacobian!r}.")
        self.base = DiagGaussian(mean, log_std, log_std_min, log_std_max)
        if not isinstance(low, torch.Tensor) and not isinstance(high, torch.Tensor) and not high > low:
            raise ValueError(f"high ({high}) must be strictly greater than low ({low}).")
        # Tensor bounds are not checked here: a check would cost a device sync on every call
        # in the training loop. helmsman.envs validates an environment's bounds once.
        low_t = torch.as_tensor(low, dtype=mean.dtype, device=mean.device)
        high_t = torch.as_tensor(high, dtype=mean.dtype, device=mean.device)
        self.low, self.high = low_t, high_t
        self.loc = (high_t + low_t) / 2.0
        self.scale = (high_t - low_t) / 2.0
        self.jacobian: Jacobian = jacobian
        # Python-float bounds of [-1, 1] (what every actor uses): the affine map is the identity
        # and log s = 0, so squash and the log-det skip those operations (fewer kernels per
        # update; the values are the same, since tanh already lies in [-1, 1]).
        self._unit = not isinstance(low, torch.Tensor) and not isinstance(high, torch.Tensor) \
            and float(low) == -1.0 and float(high) == 1.0

    # -- the transform ---------------------------------------------------------------------
    def squash(self, u: torch.Tensor) -> torch.Tensor:
        """Map a pre-tanh ``u: [..., A]`` onto the bounds: ``c + s * tanh(u)``, clamped to them.

        ``c`` and ``s`` are rounded separately, so ``c - s`` can miss ``low`` by one ulp for
        asymmetric bounds; the clamp keeps saturated actions exactly inside ``[low, high]``.
        """
        if self._unit:
            return torch.tanh(u)
        return torch.clamp(self.loc + self.scale * torch.tanh(u), self.low, self.high)

    def unsquash(self, action: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`squash` for actions from outside, with a clamped atanh.

        ``y = (a - c) / s`` is clamped to ``[-(1 - eps), 1 - eps]`` with ``eps`` the dtype's
        machine epsilon, so an action exactly at a bound maps to a large but finite ``u``
        (about 8.3 in float32, 18.7 in float64) and the gradient stays finite.
        """
        bound = 1.0 - torch.finfo(action.dtype).eps
        y = torch.clamp((action - self.loc) / self.scale, -bound, bound)
        return torch.atanh(y)

    def log_abs_det_jacobian(self, u: torch.Tensor) -> torch.Tensor:
        """Per-dimension ``log |da/du| = log s + log(1 - tanh(u)^2)``: ``[..., A]`` (see class doc)."""
        if self.jacobian == "exact":
            # 2 (log 2 - u - softplus(-2u)), written in |u| so that no softplus threshold
            # (torch switches to the linear branch at 20) drops a term for u < -10.
            a = u.abs()
            tanh_term = 2.0 * (_LOG_2 - a - torch.log1p(torch.exp(-2.0 * a)))
        elif self.jacobian == "epsilon":
            tanh_term = torch.log(1.0 - torch.tanh(u).square() + JACOBIAN_EPSILON)
        else:
            tanh_term = torch.zeros_like(u)
        return tanh_term if self._unit else torch.log(self.scale) + tanh_term

    # -- densities -------------------------------------------------------------------------
    def log_prob_latent(self, u: torch.Tensor) -> torch.Tensor:
        """``log pi`` of the action ``squash(u)``, evaluated at the pre-tanh ``u``: ``[...]``."""
        return self.base.log_prob(u) - self.log_abs_det_jacobian(u).sum(-1)

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        """``log pi(action)`` for an action from outside (replay buffer, dataset, rollout): ``[...]``.

        Inverts with :meth:`unsquash`. For actions drawn here, prefer the log-probability that
        :meth:`rsample` returns: it is scored on the very ``u`` that was drawn, with no
        round trip through atanh (which loses all precision once ``tanh(u)`` rounds to 1).
        """
        return self.log_prob_latent(self.unsquash(action))

    # -- sampling --------------------------------------------------------------------------
    def rsample(
        self, sample_shape: SampleShape = (), generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterized ``(action, log_prob)``: ``[*S, ..., A]`` and ``[*S, ...]``.

        ``u = mean + std * eps`` is drawn once; the action is ``squash(u)`` and its
        log-probability is ``log_prob_latent(u)`` of that same ``u``. Both carry gradients.
        """
        _, action, log_prob = self.rsample_latent(sample_shape, generator)
        return action, log_prob

    def rsample_latent(
        self, sample_shape: SampleShape = (), generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Like :meth:`rsample`, also returning the pre-tanh ``u``: ``(u, action, log_prob)``.

        The Gaussian term is scored on the standard normal draw ``eps`` itself,
        ``-eps^2 / 2 - log sigma - log(2 pi) / 2``, which is ``log p(u)`` without recomputing
        ``(u - mu) / sigma`` (exact, and fewer operations in SAC's hot loop).
        """
        base = self.base
        shape = torch.Size(sample_shape) + base.mean.shape
        eps = torch.randn(shape, dtype=base.mean.dtype, device=base.mean.device, generator=generator)
        u = base.mean + base.std * eps
        log_prob = (-0.5 * eps.square() - base.log_std - 0.5 * _LOG_2PI - self.log_abs_det_jacobian(u)).sum(-1)
        return u, self.squash(u), log_prob

    def sample(
        self, sample_shape: SampleShape = (), generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Like :meth:`rsample` but detached: ``(action, log_prob)``."""
        with torch.no_grad():
            return self.rsample(sample_shape, generator)

    @property
    def mode(self) -> torch.Tensor:
        """The deterministic action ``squash(mean)``: ``[..., A]``.

        This is the image of the latent mode; the density of the squashed variable can peak
        elsewhere, but ``squash(mean)`` is what SAC evaluates and deploys.
        """
        return self.squash(self.base.mean)

    def entropy(self, n_samples: int = 1, generator: torch.Generator | None = None) -> torch.Tensor:
        """Monte-Carlo entropy ``-E[log pi(a)]`` from ``n_samples`` reparameterized draws: ``[...]``.

        There is no closed form. The estimate is unbiased and differentiable; its standard
        error falls as ``1 / sqrt(n_samples)``.
        """
        _, log_prob = self.rsample((n_samples,), generator)
        return -log_prob.mean(0)
