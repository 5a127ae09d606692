"""Policy distributions over real-valued actions: exact, batched and stateless.

Three distributions cover continuous control:

- :class:`DiagGaussian` -- ``N(mean, diag(exp(log_std)^2))`` over ``[..., action_dim]``, used
  by the score-function family (REINFORCE, PPO, TRPO).
- :class:`SquashedGaussian` -- ``a = c + s * tanh(u)`` with ``u ~ DiagGaussian``, mapped onto
  per-dimension (possibly asymmetric) bounds ``[low, high]``, with ``c = (high + low) / 2`` and
  ``s = (high - low) / 2``. Its log-density carries the change-of-variables correction
  ``log pi(a) = log p(u) - sum_i log |da_i / du_i|`` (SAC, Haarnoja et al. 2018, arXiv 1812.05905,
  appendix C).
- :class:`Beta` -- ``a = low + (high - low) * x`` with ``x ~ Beta(alpha, beta)`` per dimension, a
  bounded policy without a squashing Jacobian (Chou, Maturana and Scherer 2017, "Improving
  Stochastic Policy Gradients in Continuous Control with Deep Reinforcement Learning using the
  Beta Distribution", ICML).

All three hold only their parameters: nothing is cached between calls, so the same object can be
sampled, scored and differentiated in any order. Every method works on any batch shape, in
float32 and float64, on CPU and CUDA; the dtype and device follow ``mean``.

Shapes: ``mean, log_std, alpha, beta: [..., A]``; ``log_prob`` and ``entropy`` sum over the last
(action) dimension and return ``[...]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import torch
from torch.autograd import Function

LOG_STD_MIN: float = -20.0
LOG_STD_MAX: float = 2.0
_LOG_2PI = math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * _LOG_2PI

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

    def __init__(self, mean: torch.Tensor, log_std: torch.Tensor, log_std_min: float = LOG_STD_MIN,
                 log_std_max: float = LOG_STD_MAX) -> None:
        if log_std_min > log_std_max:
            raise ValueError(
                f"log_std_min ({log_std_min}) must not exceed log_std_max ({log_std_max})."
            )
        self.mean = mean
        self.log_std = torch.clamp(log_std, log_std_min, log_std_max).expand_as(mean)
        self.std = torch.exp(self.log_std)

    @property
    def mode(self) -> torch.Tensor:
        """The most likely value, ``mean``: ``[..., A]``."""
        return self.mean

    def rsample(
        self, sample_shape: SampleShape = (), generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Reparameterized sample ``mean + std * eps``, ``eps ~ N(0, I)``: ``[*sample_shape, ...,
        A]``.

        Gradients flow to ``mean`` and ``log_std`` (the pathwise estimator).
        """
        shape = torch.Size(sample_shape) + self.mean.shape
        eps = torch.randn(
            shape, dtype=self.mean.dtype, device=self.mean.device, generator=generator
        )
        return self.mean + self.std * eps

    def sample(
        self, sample_shape: SampleShape = (), generator: torch.Generator | None = None
    ) -> torch.Tensor:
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
      identity that stays exact for any ``|u|`` (in float32 ``1 - tanh(u)^2`` rounds to 0 from ``|u|
      ~ 9`` on).
    - ``"epsilon"``: the seed's ``log(1 - tanh(u)^2 + 1e-6)``. It is biased upward: by
      ``+3.7e-5`` at ``|u| = 2.5``, ``+5.5e-3`` at ``|u| = 5``, ``+4.8`` at ``|u| = 10``, and
      without bound beyond, where it floors at ``log(1e-6) = -13.8`` while the true value falls like
      ``2 log 2 - 2|u|``.
    - ``"none"``: drops the tanh term (keeps ``log s``). This is *wrong* on purpose, for the
      missing-Jacobian study only.
    """

    def __init__(self, mean: torch.Tensor, log_std: torch.Tensor, low: float | torch.Tensor = -1.0,
                 high: float | torch.Tensor = 1.0, jacobian: Jacobian = "exact",
                 log_std_min: float = LOG_STD_MIN, log_std_max: float = LOG_STD_MAX) -> None:
        if jacobian not in ("exact", "epsilon", "none"):
            raise ValueError(f"jacobian must be 'exact', 'epsilon' or 'none', not {jacobian!r}.")
        self.base = DiagGaussian(mean, log_std, log_std_min, log_std_max)
        if (
            not isinstance(low, torch.Tensor)
            and not isinstance(high, torch.Tensor)
            and not high > low
        ):
            raise ValueError(f"high ({high}) must be strictly greater than low ({low}).")
        # Tensor bounds are not checked here: a check would cost a device sync on every call
        # in the training loop. helmsman.training.envs validates an environment's bounds once.
        low_t = torch.as_tensor(low, dtype=mean.dtype, device=mean.device)
        high_t = torch.as_tensor(high, dtype=mean.dtype, device=mean.device)
        self.low, self.high = low_t, high_t
        self.loc = (high_t + low_t) / 2.0
        self.scale = (high_t - low_t) / 2.0
        self.jacobian: Jacobian = jacobian
        # Python-float bounds of [-1, 1] (what every actor uses): the affine map is the identity
        # and log s = 0, so squash and the log-det skip those operations (fewer kernels per
        # update; the values are the same, since tanh already lies in [-1, 1]).
        self._unit = (
            not isinstance(low, torch.Tensor)
            and not isinstance(high, torch.Tensor)
            and float(low) == -1.0
            and float(high) == 1.0
        )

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
        """Per-dimension ``log |da/du| = log s + log(1 - tanh(u)^2)``: ``[..., A]`` (see class
        doc)."""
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
        """``log pi(action)`` for an action from outside (replay buffer, dataset, rollout):
        ``[...]``.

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
        eps = torch.randn(
            shape, dtype=base.mean.dtype, device=base.mean.device, generator=generator
        )
        u = base.mean + base.std * eps
        log_prob = (
            -0.5 * eps.square() - base.log_std - 0.5 * _LOG_2PI - self.log_abs_det_jacobian(u)
        ).sum(-1)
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
        """Monte-Carlo entropy ``-E[log pi(a)]`` from ``n_samples`` reparameterized draws:
        ``[...]``.

        There is no closed form. The estimate is unbiased and differentiable; its standard
        error falls as ``1 / sqrt(n_samples)``.
        """
        _, log_prob = self.rsample((n_samples,), generator)
        return -log_prob.mean(0)


# -- Beta -----------------------------------------------------------------------------------------
# The Stirling series of lgamma and digamma, used from x >= _STIRLING_FROM on, where their 7 terms
# are exact in float64 (the next ones are below 1e-16): the Beta's log-normalizer, entropy and KL
# are differences of lgamma and digamma values that grow like x log x, and their leading terms are
# cancelled by hand below instead of in rounded arithmetic.
_STIRLING_FROM = 10.0
# lgamma(x) = (x - 1/2) log x - x + log(2 pi) / 2 + delta(x), delta(x) = sum_n B_2n / (2n (2n-1)
# x^(2n-1))
_LGAMMA_CORRECTION = (1 / 12, -1 / 360, 1 / 1260, -1 / 1680, 1 / 1188, -691 / 360360, 1 / 156)
# digamma(x) = log x - 1/(2x) - sum_n B_2n / (2n x^2n)
_DIGAMMA_CORRECTION = (1 / 12, -1 / 120, 1 / 252, -1 / 240, 1 / 132, -691 / 32760, 1 / 12)


def _select(
    mask: torch.Tensor, if_true: Callable[[], torch.Tensor], if_false: Callable[[], torch.Tensor]
) -> torch.Tensor:
    """``torch.where(mask, if_true(), if_false())``, computing on CPU only the sides some element
    takes (the same values and gradients; a policy's concentrations mostly sit in one branch, and
    each side is dozens of small kernels). On an accelerator both are computed: asking
    ``mask.any()``
    would wait for the device."""
    if mask.device.type == "cpu":
        if not bool(mask.any()):
            return if_false()
        if bool(mask.all()):
            return if_true()
    return torch.where(mask, if_true(), if_false())


def _series(x: torch.Tensor, coefs: tuple[float, ...]) -> torch.Tensor:
    """``sum_n coefs[n] / x^(2n)`` by Horner's rule in ``1 / x^2``."""
    z = (x * x).reciprocal()
    out = torch.full_like(x, coefs[-1])
    for c in reversed(coefs[:-1]):
        out = out * z + c
    return out


def _lgamma_correction(x: torch.Tensor) -> torch.Tensor:
    """``delta(x) = lgamma(x) - [(x - 1/2) log x - x + log(2 pi) / 2]`` for ``x >= 10`` (any
    smaller ``x`` is evaluated at 10: the callers select another branch there)."""
    x = x.clamp_min(_STIRLING_FROM)
    return _series(x, _LGAMMA_CORRECTION) / x


def lbeta(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``log B(a, b) = lgamma(a) + lgamma(b) - lgamma(a + b)`` for ``a, b > 0``, elementwise.

    The plain sum cancels: at ``a = b = 1000`` in float32 it subtracts lgamma values near 1.3e4
    and keeps an error of about 1e-3 (a likelihood ratio off by 0.1% for the same policy). Past 10
    the Stirling forms are subtracted analytically instead (R's ``lbeta``, after TOMS 708): with ``p
    = min(a, b)``, ``q = max(a, b)``,

    - ``p >= 10``: ``-log(q)/2 + log(2 pi)/2 + delta(p) + delta(q) - delta(p+q)
      + (p - 1/2) log(p/(p+q)) + q log1p(-p/(p+q))``,
    - ``p < 10 <= q``: ``lgamma(p) + delta(q) - delta(p+q) + p - p log(p+q) + (q - 1/2)
      log1p(-p/(p+q))``,
    - else the plain sum, whose terms stay below lgamma(20) = 39.

    Every branch is computed on arguments clamped into its own range, so the branches not
    taken are finite and pass no NaN into the gradient.
    """
    p, q = torch.minimum(a, b), torch.maximum(a, b)
    s = p + q
    ps = p / s  # in (0, 1/2]

    def both_large() -> torch.Tensor:
        corr = _lgamma_correction(p) + _lgamma_correction(q) - _lgamma_correction(s)
        return (
            -0.5 * torch.log(q)
            + _HALF_LOG_2PI
            + corr
            + (p - 0.5) * torch.log(ps)
            + q * torch.log1p(-ps)
        )

    def one_large() -> torch.Tensor:
        p_small = p.clamp_max(_STIRLING_FROM)
        corr = _lgamma_correction(q) - _lgamma_correction(s)
        return torch.lgamma(p_small) + corr + p - p * torch.log(s) + (q - 0.5) * torch.log1p(-ps)

    def both_small() -> torch.Tensor:
        p_small, q_small = p.clamp_max(_STIRLING_FROM), q.clamp_max(_STIRLING_FROM)
        return torch.lgamma(p_small) + torch.lgamma(q_small) - torch.lgamma(p_small + q_small)

    return _select(
        p >= _STIRLING_FROM, both_large, lambda: _select(q >= _STIRLING_FROM, one_large, both_small)
    )


def _digamma_gap(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``digamma(x) - digamma(x + y)`` for ``x, y > 0``, elementwise, without the cancellation of
    two large digamma values: from ``x >= 10`` on it is
    ``log1p(-y / (x + y)) - 1/(2x) + 1/(2(x + y))`` plus the difference of the series' tails (``y``
    itself, not ``(x + y) - x``, which in float32 keeps only the bits of ``y`` that survive the
    rounding of ``x + y``)."""

    def large() -> torch.Tensor:
        xl = x.clamp_min(_STIRLING_FROM)
        sl = xl + y
        return (
            torch.log1p(-y / sl)
            - 0.5 / xl
            + 0.5 / sl
            - _series(xl, _DIGAMMA_CORRECTION) / (xl * xl)
            + _series(sl, _DIGAMMA_CORRECTION) / (sl * sl)
        )

    return _select(x >= _STIRLING_FROM, large, lambda: torch.digamma(x) - torch.digamma(x + y))


def _lgamma_bregman(c: torch.Tensor, dc: torch.Tensor) -> torch.Tensor:
    """``lgamma(c + dc) - lgamma(c) - digamma(c) dc`` for ``c, c + dc > 0``, elementwise, as a sum
    of non-negative terms (no cancellation of the large lgamma values).

    The recurrence ``lgamma(c) = lgamma(c + n) - sum_k log(c + k)`` shifts both arguments past 10,
    each shift adding ``u - log1p(u) >= 0`` with ``u = dc / (c + k)``; there ``lgamma = f - c +
    const + delta`` with ``f(c) = (c - 1/2) log c``, whose Bregman divergence is ``c [(1 + u)
    log1p(u) - u] + [u - log1p(u)] / 2`` (``u = dc / c``, both terms non-negative), and that of the
    small tail ``delta`` is added plainly.
    """
    shift = torch.ceil(_STIRLING_FROM - torch.minimum(c, c + dc)).clamp_min(0.0).detach()
    out = torch.zeros_like(c + dc)
    # concentrations > 0 need at most 10 shifts; on CPU only as many as the largest (no device to
    # wait for)
    shifts = (
        int(shift.max()) if shift.device.type == "cpu" and shift.numel() else int(_STIRLING_FROM)
    )
    for k in range(shifts):
        u = dc / (c + k)
        out = out + torch.where(k < shift, u - torch.log1p(u), torch.zeros_like(u))
    cs = c + shift  # >= 10, as is cs + dc
    u = dc / cs
    log1p_u = torch.log1p(u)
    f_part = cs * ((1.0 + u) * log1p_u - u) + 0.5 * (u - log1p_u)
    tail_slope = -_series(cs, _DIGAMMA_CORRECTION) / (cs * cs)  # d delta / dc
    tail = _lgamma_correction(cs + dc) - _lgamma_correction(cs) - tail_slope * dc
    return out + f_part + tail


class _BetaSample(Function):
    """``x ~ Beta(alpha, beta)`` as the first coordinate of a Dirichlet draw, with torch's implicit
    reparameterization gradient ``dx/dc = -(dF/dc)(x) / f(x)`` (F the CDF; Figurnov et al. 2018,
    arXiv 1805.08498): what ``torch.distributions.Beta.rsample`` computes, with a generator."""

    # forward and setup_context apart (and the whole draw an output, not differentiable): the form
    # torch.func transforms accept, so that --compile's traceable updates differentiate through it
    @staticmethod
    def forward(
        concentration: torch.Tensor, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        xy = torch._sample_dirichlet(concentration, generator)  # [..., 2]: (x, 1 - x)
        return xy[..., 0], xy

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple, output: tuple) -> None:
        ctx.save_for_backward(output[1], inputs[0])
        ctx.mark_non_differentiable(output[1])

    @staticmethod
    def backward(ctx: Any, grad_x: torch.Tensor, _: torch.Tensor) -> tuple[torch.Tensor, None]:
        xy, concentration = ctx.saved_tensors
        total = concentration.sum(-1, keepdim=True).expand_as(concentration)
        grad = torch._dirichlet_grad(xy, concentration, total)
        # torch.distributions.dirichlet's backward with the upstream gradient (grad_x, 0): only x is
        # returned
        upstream = torch.stack([grad_x, torch.zeros_like(grad_x)], -1)
        return grad * (upstream - (xy * upstream).sum(-1, keepdim=True)), None


def _log_ratio(num: torch.Tensor, den: torch.Tensor, diff: torch.Tensor) -> torch.Tensor:
    """``log(num / den)`` given ``diff = num - den`` as well: ``log1p(diff / den)`` near 1, where
    the quotient would round first, else the log of the quotient (``diff / den`` near -1 loses
    the digits of a small quotient)."""
    near = diff.abs() < 0.5 * den
    return torch.where(near, torch.log1p(diff / den), torch.log(num / den))


def _open_unit(x: torch.Tensor) -> torch.Tensor:
    """``x`` clamped to the dtype's open unit interval ``[tiny, 1 - eps/2]`` (the smallest normal
    number, the largest one below 1)."""
    info = torch.finfo(x.dtype)
    return x.clamp(info.tiny, 1.0 - info.eps / 2.0)


class Beta:
    """A Beta distribution per action dimension, mapped affinely onto ``[low, high]``:
    ``a = low + (high - low) * x``, ``x ~ Beta(alpha, beta)`` (Chou et al. 2017).

    The density ``x^(alpha-1) (1-x)^(beta-1) / B(alpha, beta)`` lives on the bounds themselves, so
    no clipping or squashing Jacobian is involved. ``alpha, beta > 0`` of shape ``[..., A]`` (or
    broadcastable to each other); ``low`` and ``high`` are scalars or tensors broadcastable to
    ``[..., A]`` and may be asymmetric. :meth:`unimodal` builds one from unconstrained network
    outputs with ``alpha, beta = 1 + softplus(.)``, the paper's choice: both above 1, the density is
    unimodal (a bell for ``alpha, beta > 1``) and finite at the bounds.

    **The affine term is included**: :meth:`log_prob` and :meth:`entropy` are those of the action
    ``a`` on ``[low, high]``, ``log pi(a) = log p(x) - sum_i log(high_i - low_i)``, as
    :class:`SquashedGaussian`'s are (KL is unchanged by the map). The latent ``x in [0, 1]`` is what
    a rollout stores: :meth:`log_prob_latent` scores it without the round trip through ``a``.

    Exactly at a bound (``x = 0`` or ``1``) :meth:`log_prob_latent` is the exact limit: finite where
    the concentration on that side is 1 (``xlogy(alpha - 1, x)`` is 0 there), ``-inf`` where it is
    above 1 (the density is 0), never NaN; gradients there are not finite. Draws never reach a
    bound: :meth:`rsample` clamps ``x`` to ``[tiny, 1 - eps/2]`` of its dtype (a move of at most
    6e-8 in float32, in an event of probability about ``alpha * 6e-8`` per draw at the upper bound),
    so the log-probability of every stored draw is finite.

    Numerics: ``log B``, the log-density, the entropy and the KL are differences of lgamma and
    digamma values that grow like ``c log c``; past ``c = 10`` they are evaluated through the
    Stirling series with the leading terms cancelled analytically (:func:`lbeta`,
    :meth:`log_prob_latent`,
    :meth:`entropy`, :meth:`kl`). Measured in float32 against a 40-digit mpmath reference at
    concentrations up to 3000: log-density within 1e-5, entropy 5e-6, KL 2e-5, where
    ``torch.distributions.Beta``'s plain formulas are 2e-3 to 5e-3 off (and its KL goes negative).
    """

    def __init__(self, alpha: torch.Tensor, beta: torch.Tensor, low: float | torch.Tensor = -1.0,
                 high: float | torch.Tensor = 1.0) -> None:
        if (
            not isinstance(low, torch.Tensor)
            and not isinstance(high, torch.Tensor)
            and not high > low
        ):
            raise ValueError(f"high ({high}) must be strictly greater than low ({low}).")
        self.alpha, self.beta = torch.broadcast_tensors(alpha, beta)
        # Tensor bounds are not checked (a device sync per call), as in SquashedGaussian.
        self.low = torch.as_tensor(low, dtype=self.alpha.dtype, device=self.alpha.device)
        self.high = torch.as_tensor(high, dtype=self.alpha.dtype, device=self.alpha.device)
        self.width = self.high - self.low

    @classmethod
    def unimodal(cls, raw_alpha: torch.Tensor, raw_beta: torch.Tensor,
                 low: float | torch.Tensor = -1.0, high: float | torch.Tensor = 1.0) -> Beta:
        """``Beta(1 + softplus(raw_alpha), 1 + softplus(raw_beta))`` on ``[low, high]`` (Chou et al.
        2017): concentrations of at least 1 for any network output, a unimodal density."""
        return cls(1.0 + torch.nn.functional.softplus(raw_alpha),
                   1.0 + torch.nn.functional.softplus(raw_beta), low, high)

    # -- the map -----------------------------------------------------------------------------
    def to_action(self, x: torch.Tensor) -> torch.Tensor:
        """``low + (high - low) * x`` for ``x: [..., A]`` in ``[0, 1]``, clamped to the bounds
        (rounding can otherwise leave them by one ulp)."""
        return torch.minimum(torch.maximum(self.low + self.width * x, self.low), self.high)

    def to_latent(self, action: torch.Tensor) -> torch.Tensor:
        """``(action - low) / (high - low)``, clamped to ``[0, 1]``: the inverse of
        :meth:`to_action`."""
        return ((action - self.low) / self.width).clamp(0.0, 1.0)

    def _from_centered(self, c: torch.Tensor) -> torch.Tensor:
        """The action ``(high + low)/2 + (high - low)/2 * c`` for ``c`` in ``[-1, 1]``, inside the
        bounds."""
        action = (self.high + self.low) / 2.0 + self.width / 2.0 * c
        return torch.minimum(torch.maximum(action, self.low), self.high)

    # -- moments -----------------------------------------------------------------------------
    @property
    def mean(self) -> torch.Tensor:
        """``E[a] = low + (high - low) alpha / (alpha + beta)``: ``[..., A]``. Always inside the
        open interval, smooth in the parameters: the deterministic action of the on-policy Beta
        actor. Computed as ``c + s (alpha - beta) / (alpha + beta)``, exact at the centre."""
        a, b = self.alpha, self.beta
        return self._from_centered((a - b) / (a + b))

    @property
    def mode(self) -> torch.Tensor:
        """The most likely action ``low + (high - low) (alpha - 1) / (alpha + beta - 2)`` for
        ``alpha, beta >= 1``: ``[..., A]`` (the centre where ``alpha = beta = 1``, a uniform density
        that has no single mode). It reaches a bound as a concentration falls to 1."""
        a, b = self.alpha, self.beta
        denominator = a + b - 2.0
        c = torch.where(denominator > 0, (a - b) / denominator.clamp_min(torch.finfo(a.dtype).tiny),
                        torch.zeros_like(a))
        return self._from_centered(c.clamp(-1.0, 1.0))

    @property
    def variance(self) -> torch.Tensor:
        """``Var[a] = (high - low)^2 alpha beta / ((alpha + beta)^2 (alpha + beta + 1))``: ``[...,
        A]``."""
        a, b = self.alpha, self.beta
        s = a + b
        return self.width.square() * (a / s) * (b / s) / (s + 1.0)

    @property
    def log_std(self) -> torch.Tensor:
        """``log sqrt(Var[a])``: ``[..., A]``, on the same scale as :class:`DiagGaussian`'s
        ``log_std``."""
        a, b = self.alpha, self.beta
        s = a + b
        return torch.log(self.width) + 0.5 * (torch.log(a / s) + torch.log(b / s) - torch.log1p(s))

    # -- densities ---------------------------------------------------------------------------
    def log_prob_latent(self, x: torch.Tensor) -> torch.Tensor:
        """``log pi`` of the action ``to_action(x)``, evaluated at ``x: [..., A]`` in ``[0, 1]``:
        ``[...]``.

        ``xlogy(alpha - 1, x) + xlog1py(beta - 1, -x) - log B(alpha, beta) - log(high - low)``.
        Where both concentrations are 10 or more the first three terms are large and cancel
        (about 700 each at 1000); there the log-density is taken around the mean ``m = alpha /
        (alpha + beta)`` instead, ``(alpha - 1) log(x / m) + (beta - 1) log((1 - x) / (1 - m)) +
        [log(s^3 / (alpha beta)) - log 2 pi] / 2 - corr`` (the Stirling form of ``log B`` with its
        leading terms cancelled; the rounding of ``m`` enters both logs and cancels to first order).
        """
        a, b = self.alpha, self.beta
        large = torch.minimum(a, b) >= _STIRLING_FROM

        # Each branch sees safe stand-ins where the other is taken, so neither passes NaN gradients.
        def centered() -> torch.Tensor:
            al, bl = a.clamp_min(_STIRLING_FROM), b.clamp_min(_STIRLING_FROM)
            sl = al + bl
            m = al / sl
            xl = torch.where(large, x, m)
            corr = _lgamma_correction(al) + _lgamma_correction(bl) - _lgamma_correction(sl)
            return (
                (al - 1.0) * _log_ratio(xl, m, xl - m)
                + (bl - 1.0) * _log_ratio(1.0 - xl, 1.0 - m, m - xl)
                + 0.5 * (3.0 * torch.log(sl) - torch.log(al) - torch.log(bl))
                - _HALF_LOG_2PI
                - corr
            )

        def direct() -> torch.Tensor:
            xs = torch.where(large, torch.full_like(x, 0.5), x)
            return torch.xlogy(a - 1.0, xs) + torch.special.xlog1py(b - 1.0, -xs) - lbeta(a, b)

        return (_select(large, centered, direct) - torch.log(self.width)).sum(-1)

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        """``log pi(action)`` for actions from outside, on ``[low, high]``: ``[...]``.

        Maps back with :meth:`to_latent`. For the rollout's own draws prefer
        :meth:`log_prob_latent` of the stored ``x``: in float32 ``x = 1e-9`` survives, but the
        action ``-1 + 2e-9`` rounds to the bound.
        """
        return self.log_prob_latent(self.to_latent(action))

    def entropy(self) -> torch.Tensor:
        """Analytic differential entropy of the action, ``sum_i [H(x_i) + log(high_i - low_i)]``:
        ``[...]``.

        ``H(x) = log B(a, b) - (a - 1) (psi(a) - psi(s)) - (b - 1) (psi(b) - psi(s))``, ``s = a +
        b``. Where both are 10 or more it is the expansion with the large terms cancelled, ``log(2
        pi e a b / s^3) / 2 - 1/(2a) - 1/(2b) + 1/s + corr - (a - 1) (d'(a) - d'(s))
        - (b - 1) (d'(b) - d'(s))`` (``d, d'``: the Stirling tails of lgamma and digamma), a
        Gaussian's entropy plus small terms, as it should be.
        """
        a, b = self.alpha, self.beta

        def tail(x: torch.Tensor) -> torch.Tensor:  # digamma(x) - log x + 1/(2x)
            return -_series(x, _DIGAMMA_CORRECTION) / (x * x)

        def expanded() -> torch.Tensor:
            al, bl = a.clamp_min(_STIRLING_FROM), b.clamp_min(_STIRLING_FROM)
            sl = al + bl
            corr = _lgamma_correction(al) + _lgamma_correction(bl) - _lgamma_correction(sl)
            return (
                0.5 * (torch.log(al / sl) + torch.log(bl / sl) - torch.log(sl))
                + _HALF_LOG_2PI
                + 0.5
                - 0.5 / al
                - 0.5 / bl
                + 1.0 / sl
                + corr
                - (al - 1.0) * (tail(al) - tail(sl))
                - (bl - 1.0) * (tail(bl) - tail(sl))
            )

        def direct() -> torch.Tensor:
            return lbeta(a, b) - (a - 1.0) * _digamma_gap(a, b) - (b - 1.0) * _digamma_gap(b, a)

        return (
            _select(torch.minimum(a, b) >= _STIRLING_FROM, expanded, direct) + torch.log(self.width)
        ).sum(-1)

    def kl(self, other: Beta) -> torch.Tensor:
        """Analytic ``KL(self || other)`` summed over the action dimension: ``[...]`` (TRPO's
        constraint).

        ``log B(a2, b2) - log B(a1, b1) + (a1 - a2) (psi(a1) - psi(s1)) + (b1 - b2) (psi(b1) -
        psi(s1))``, the same for the actions as for ``x`` (the bounds of ``other`` are taken to be
        the same). That sum subtracts ``log B`` values of up to several hundred (float32: 3e-4 off
        at concentrations near 1000, and negative for nearby policies). It is computed instead as
        the Bregman divergence of ``log B``, ``D(a2, a1) + D(b2, b1) - D(s2, s1)`` with ``D`` that
        of lgamma (:func:`_lgamma_bregman`): each ``D`` is a sum of non-negative terms of the size
        of the result, so the error is about ``eps (|a2 - a1| + |b2 - b1|)`` plus ``eps`` times the
        KL, and it is 0 exactly for equal parameters.
        """
        a1, b1, a2, b2 = self.alpha, self.beta, other.alpha, other.beta
        da, db = a2 - a1, b2 - b1  # exact for nearby values (Sterbenz)
        return (
            _lgamma_bregman(a1, da) + _lgamma_bregman(b1, db) - _lgamma_bregman(a1 + b1, da + db)
        ).sum(-1)

    # -- sampling ----------------------------------------------------------------------------
    def rsample_latent(
        self, sample_shape: SampleShape = (), generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(x, action, log_prob)``: ``[*S, ..., A]``, ``[*S, ..., A]``, ``[*S, ...]``.

        ``x`` is drawn by torch's Dirichlet sampler and clamped into the open interval (see the
        class doc); its gradient is the implicit reparameterization one (``dx/dalpha =
        -(dF/dalpha) / f`` at the drawn ``x``), and ``log_prob`` is :meth:`log_prob_latent` of that
        very ``x``. Both carry gradients.
        """
        shape = torch.Size(sample_shape) + self.alpha.shape
        concentration = torch.stack([self.alpha.expand(shape), self.beta.expand(shape)], -1)
        x = _open_unit(_BetaSample.apply(concentration, generator)[0])
        return x, self.to_action(x), self.log_prob_latent(x)

    def rsample(
        self, sample_shape: SampleShape = (), generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterized ``(action, log_prob)``, as :meth:`SquashedGaussian.rsample` returns
        them."""
        _, action, log_prob = self.rsample_latent(sample_shape, generator)
        return action, log_prob

    def sample_latent(
        self, sample_shape: SampleShape = (), generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """A detached draw of ``x`` in ``(0, 1)``: ``[*S, ..., A]`` (what a rollout stores)."""
        with torch.no_grad():
            shape = torch.Size(sample_shape) + self.alpha.shape
            concentration = torch.stack([self.alpha.expand(shape), self.beta.expand(shape)], -1)
            return _open_unit(torch._sample_dirichlet(concentration, generator)[..., 0])

    def sample(
        self, sample_shape: SampleShape = (), generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Like :meth:`rsample` but detached: ``(action, log_prob)``."""
        with torch.no_grad():
            return self.rsample(sample_shape, generator)
