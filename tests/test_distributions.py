"""Tests for :mod:`helmsman.core.distributions`: DiagGaussian and SquashedGaussian.

Every check here compares against something independent of the code under test: autograd,
Monte-Carlo estimates with a standard-error tolerance, scipy quadrature, scipy.stats, or a
float64 (or mpmath) reference of the change-of-variables formula.
"""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, stats

from helmsman.core.distributions import (
    JACOBIAN_EPSILON,
    LOG_STD_MAX,
    LOG_STD_MIN,
    DiagGaussian,
    SquashedGaussian,
)

F64 = torch.float64
F32 = torch.float32
LOG_2 = math.log(2.0)


def gen(seed: int = 0, device: str = "cpu") -> torch.Generator:
    g = torch.Generator(device=device)
    g.manual_seed(seed)
    return g


def t64(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=F64)


def mc_mean_and_se(x: torch.Tensor) -> tuple[float, float]:
    """Sample mean and its standard error along dim 0."""
    n = x.shape[0]
    return float(x.mean()), float(x.std() / math.sqrt(n))


# ---------------------------------------------------------------------------------------------
# DiagGaussian
# ---------------------------------------------------------------------------------------------


class TestDiagGaussian:
    def test_score_equals_autograd(self):
        g = gen(1)
        mean = torch.randn(4, 3, dtype=F64, generator=g).requires_grad_(True)
        # Inside the clamp range [-20, 2], so the clamp passes the gradient through.
        log_std = (torch.rand(4, 3, dtype=F64, generator=g) * 3.0 - 2.0).requires_grad_(True)
        dist = DiagGaussian(mean, log_std)
        x = torch.randn(4, 3, dtype=F64, generator=g) * 2.0
        d_mean, d_log_std = torch.autograd.grad(dist.log_prob(x).sum(), (mean, log_std))
        s_mean, s_log_std = dist.score(x)
        assert s_mean.shape == (4, 3) and s_log_std.shape == (4, 3)
        torch.testing.assert_close(s_mean, d_mean, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(s_log_std, d_log_std, rtol=1e-12, atol=1e-12)

    def test_score_with_broadcast_log_std(self):
        # A state-independent [A] log_std parameter: the score is per element of [B, A].
        mean = t64(0.5, -1.0).expand(3, 2).clone().requires_grad_(True)
        log_std = t64(-0.3, 0.4)
        dist = DiagGaussian(mean, log_std)
        x = torch.tensor([[0.0, 1.0], [1.0, -2.0], [3.0, 0.0]], dtype=F64)
        (d_mean,) = torch.autograd.grad(dist.log_prob(x).sum(), (mean,))
        torch.testing.assert_close(dist.score(x)[0], d_mean, rtol=1e-12, atol=1e-12)

    def test_log_prob_matches_scipy(self):
        g = gen(2)
        mean = torch.randn(5, 4, dtype=F64, generator=g)
        log_std = torch.rand(5, 4, dtype=F64, generator=g) * 4.0 - 3.0
        x = torch.randn(5, 4, dtype=F64, generator=g) * 3.0
        expected = stats.norm.logpdf(
            x.numpy(), loc=mean.numpy(), scale=np.exp(log_std.numpy())
        ).sum(-1)
        got = DiagGaussian(mean, log_std).log_prob(x)
        np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12, atol=1e-12)

    def test_log_prob_tiny_sigma_large_x_is_finite(self):
        dist = DiagGaussian(t64(0.0), t64(-20.0))
        lp = dist.log_prob(t64(1e3))
        assert torch.isfinite(lp)
        expected = stats.norm.logpdf(1e3, loc=0.0, scale=math.exp(-20.0))
        assert float(lp) == pytest.approx(expected, rel=1e-12)

    def test_entropy_matches_monte_carlo(self):
        mean = t64(0.3, -1.2, 2.0)
        log_std = t64(-1.0, 0.0, 0.7)
        dist = DiagGaussian(mean, log_std)
        x = dist.sample((200_000,), generator=gen(3))
        est, se = mc_mean_and_se(-dist.log_prob(x))
        assert abs(float(dist.entropy()) - est) < 5.0 * se
        # And the closed form itself.
        expected = float(stats.norm(scale=np.exp(log_std.numpy())).entropy().sum())
        assert float(dist.entropy()) == pytest.approx(expected, rel=1e-12)

    def test_kl_matches_monte_carlo(self):
        p = DiagGaussian(t64(0.3, -1.2, 2.0), t64(-0.5, 0.2, 0.7))
        q = DiagGaussian(t64(0.0, -0.5, 1.0), t64(0.1, -0.3, 0.5))
        x = p.sample((200_000,), generator=gen(4))
        est, se = mc_mean_and_se(p.log_prob(x) - q.log_prob(x))
        kl = float(p.kl(q))
        assert kl > 0.0
        assert abs(kl - est) < 5.0 * se
        # KL is not symmetric: the reverse direction is a different number.
        assert abs(float(q.kl(p)) - kl) > 1e-3

    def test_kl_matches_torch_distributions(self):
        g = gen(5)
        m1, m2 = torch.randn(2, 6, 3, dtype=F64, generator=g)
        s1, s2 = torch.rand(2, 6, 3, dtype=F64, generator=g) * 3.0 - 2.0
        p, q = DiagGaussian(m1, s1), DiagGaussian(m2, s2)
        ref = torch.distributions.kl_divergence(
            torch.distributions.Normal(m1, s1.exp()), torch.distributions.Normal(m2, s2.exp())
        ).sum(-1)
        torch.testing.assert_close(p.kl(q), ref, rtol=1e-10, atol=1e-12)

    def test_kl_with_itself_is_zero(self):
        g = gen(6)
        mean = torch.randn(7, 3, dtype=F64, generator=g)
        log_std = torch.rand(7, 3, dtype=F64, generator=g) * 4.0 - 3.0
        p = DiagGaussian(mean, log_std)
        kl = p.kl(DiagGaussian(mean.clone(), log_std.clone()))
        assert kl.shape == (7,)
        torch.testing.assert_close(kl, torch.zeros(7, dtype=F64), rtol=0.0, atol=1e-14)

    def test_log_std_clamped_to_default_range(self):
        raw = t64(-25.0, -20.0, -3.0, 0.0, 2.0, 5.0)
        dist = DiagGaussian(torch.zeros(6, dtype=F64), raw)
        assert (LOG_STD_MIN, LOG_STD_MAX) == (-20.0, 2.0)
        torch.testing.assert_close(dist.log_std, t64(-20.0, -20.0, -3.0, 0.0, 2.0, 2.0))
        torch.testing.assert_close(dist.std, dist.log_std.exp())
        assert float(dist.std.min()) == pytest.approx(math.exp(-20.0))
        # The entropy uses the clamped value.
        expected = (0.5 + 0.5 * math.log(2 * math.pi) + dist.log_std).sum()
        torch.testing.assert_close(dist.entropy(), expected)

    def test_log_std_custom_bounds(self):
        raw = t64(-7.0, -1.0, 0.5, 3.0)
        dist = DiagGaussian(torch.zeros(4, dtype=F64), raw, log_std_min=-5.0, log_std_max=1.0)
        torch.testing.assert_close(dist.log_std, t64(-5.0, -1.0, 0.5, 1.0))
        off = DiagGaussian(torch.zeros(2, dtype=F64), t64(-30.0, 5.0), -math.inf, math.inf)
        torch.testing.assert_close(off.log_std, t64(-30.0, 5.0))
        sq = SquashedGaussian(
            torch.zeros(2, dtype=F64), t64(-9.0, 9.0), log_std_min=-3.0, log_std_max=0.5
        )
        torch.testing.assert_close(sq.base.log_std, t64(-3.0, 0.5))

    def test_log_std_bounds_inverted_raises(self):
        with pytest.raises(ValueError):
            DiagGaussian(torch.zeros(1), torch.zeros(1), log_std_min=1.0, log_std_max=0.0)

    def test_gradient_through_clamp_is_zero_outside(self):
        raw = t64(-25.0, -3.0, 0.5, 4.0).requires_grad_(True)
        dist = DiagGaussian(torch.zeros(4, dtype=F64), raw)
        x = t64(0.7, 0.7, 0.7, 0.7)
        (grad,) = torch.autograd.grad(dist.log_prob(x), (raw,))
        assert grad[0] == 0.0 and grad[3] == 0.0
        assert grad[1] != 0.0 and grad[2] != 0.0
        # Inside the range the gradient is the analytic score.
        _, score_ls = dist.score(x)
        torch.testing.assert_close(grad[1:3], score_ls[1:3])
        # Same for the custom range.
        raw2 = t64(-2.0, 0.0, 2.0).requires_grad_(True)
        d2 = DiagGaussian(torch.zeros(3, dtype=F64), raw2, log_std_min=-1.0, log_std_max=1.0)
        (g2,) = torch.autograd.grad(d2.entropy(), (raw2,))
        torch.testing.assert_close(g2, t64(0.0, 1.0, 0.0))

    def test_rsample_reparameterized(self):
        mean = t64(0.5, -0.5).requires_grad_(True)
        log_std = t64(0.1, -0.2).requires_grad_(True)
        dist = DiagGaussian(mean, log_std)
        x = dist.rsample((1000,), generator=gen(7))
        x.sum().backward()
        torch.testing.assert_close(mean.grad, t64(1000.0, 1000.0))
        eps = (x.detach() - mean.detach()) / log_std.detach().exp()
        torch.testing.assert_close(log_std.grad, (eps * log_std.detach().exp()).sum(0))
        assert not dist.sample(generator=gen(7)).requires_grad

    def test_shapes(self):
        mean = torch.zeros(2, 4, 3, dtype=F64)
        dist = DiagGaussian(mean, torch.zeros(3, dtype=F64))
        assert dist.log_std.shape == (2, 4, 3)
        assert dist.mode.shape == (2, 4, 3)
        assert dist.rsample().shape == (2, 4, 3)
        assert dist.sample((5,)).shape == (5, 2, 4, 3)
        assert dist.sample(torch.Size([5, 6])).shape == (5, 6, 2, 4, 3)
        assert dist.log_prob(dist.sample((5,))).shape == (5, 2, 4)
        assert dist.entropy().shape == (2, 4)
        assert dist.kl(dist).shape == (2, 4)
        s_m, s_l = dist.score(dist.sample((5,)))
        assert s_m.shape == s_l.shape == (5, 2, 4, 3)


# ---------------------------------------------------------------------------------------------
# SquashedGaussian: reference formulas
# ---------------------------------------------------------------------------------------------


def log1m_tanh2_f64(u: torch.Tensor) -> torch.Tensor:
    """float64 ``log(1 - tanh(u)^2)`` by the identity ``log 4 - 2|u| - 2 log1p(exp(-2|u|))``."""
    au = u.to(F64).abs()
    return math.log(4.0) - 2.0 * au - 2.0 * torch.log1p(torch.exp(-2.0 * au))


def reference_log_prob_latent(mean, log_std, low, high, u) -> torch.Tensor:
    """float64 ``log p(u) - sum(log s + log(1 - tanh(u)^2))``, computed independently."""
    mean, log_std, u = mean.to(F64), log_std.to(F64), u.to(F64)
    low = torch.as_tensor(low, dtype=F64)
    high = torch.as_tensor(high, dtype=F64)
    std = log_std.exp()
    log_p = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    log_s = torch.log((high - low) / 2.0)
    return log_p - (log_s + log1m_tanh2_f64(u)).sum(-1)


def density_1d(dist: SquashedGaussian):
    def f(a: float) -> float:
        return math.exp(float(dist.log_prob(torch.tensor([a], dtype=F64))))

    return f


def quad_1d(f, low: float, high: float) -> float:
    # Split the interval so quad resolves densities that pile up near a bound.
    pts = np.linspace(low, high, 9)
    total = 0.0
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        val, _ = integrate.quad(f, a, b, limit=200, epsabs=1e-11, epsrel=1e-10)
        total += val
    return total


class TestSquashedGaussianReference:
    def test_identity_reference_matches_mpmath(self):
        # Sanity check of the float64 reference used below.
        for u in (-15.0, -7.3, -2.5, -0.1, 0.0, 0.4, 3.0, 9.0, 15.0):
            with mpmath.workdps(60):
                exact = float(mpmath.log(1 - mpmath.tanh(mpmath.mpf(u)) ** 2))
            assert float(log1m_tanh2_f64(t64(u))) == pytest.approx(exact, rel=1e-14, abs=1e-14)

    @pytest.mark.parametrize(
        "mean, log_std, low, high",
        [
            (0.0, 0.0, -1.0, 1.0),
            (0.8, -0.7, -1.0, 1.0),
            (-1.5, 0.3, -1.0, 1.0),
            (0.5, -1.0, -0.5, 3.0),
            (-0.7, 0.2, -0.5, 3.0),
            (2.0, math.log(0.5), -2.0, 2.0),
            (0.0, -2.5, 10.0, 10.5),
        ],
    )
    def test_exact_density_integrates_to_one(self, mean, log_std, low, high):
        dist = SquashedGaussian(t64(mean), t64(log_std), low, high, jacobian="exact")
        assert quad_1d(density_1d(dist), low, high) == pytest.approx(1.0, abs=1e-6)

    @pytest.mark.parametrize(
        "mean, log_std, low, high",
        [(0.0, 0.0, -1.0, 1.0), (0.5, -1.0, -0.5, 3.0), (-1.5, 0.3, -1.0, 1.0)],
    )
    def test_no_jacobian_density_does_not_integrate_to_one(self, mean, log_std, low, high):
        # jacobian="none" keeps log s but drops log(1 - tanh^2): its "density" p(u) / s
        # integrates over a = c + s tanh(u) to E_u[1 - tanh(u)^2] < 1.
        dist = SquashedGaussian(t64(mean), t64(log_std), low, high, jacobian="none")
        total = quad_1d(density_1d(dist), low, high)
        exact = SquashedGaussian(t64(mean), t64(log_std), low, high)
        u = exact.base.sample((200_000,), generator=gen(8))
        expected = float((1.0 - torch.tanh(u) ** 2).mean())
        assert abs(total - 1.0) > 0.05
        assert total == pytest.approx(expected, abs=5e-3)

    def test_exact_density_integrates_to_one_2d(self):
        # A product over two dimensions with different, asymmetric bounds.
        low, high = t64(-0.5, -1.0), t64(3.0, 1.0)
        dist = SquashedGaussian(t64(0.4, -0.6), t64(-0.6, -0.5), low, high)
        m0 = SquashedGaussian(t64(0.4), t64(-0.6), -0.5, 3.0)
        m1 = SquashedGaussian(t64(-0.6), t64(-0.5), -1.0, 1.0)
        # The joint log-density is the sum of the marginals' ...
        a = dist.sample((50,), generator=gen(9))[0]
        torch.testing.assert_close(
            dist.log_prob(a), m0.log_prob(a[:, :1]) + m1.log_prob(a[:, 1:]), rtol=1e-12, atol=1e-12
        )

        # ... and integrates to one over the rectangle, by vectorized adaptive cubature on the
        # action-space density.
        def f(a: np.ndarray) -> np.ndarray:
            return torch.exp(dist.log_prob(torch.from_numpy(a))).numpy()

        res = integrate.cubature(f, [-0.5, -1.0], [3.0, 1.0], rtol=1e-9, atol=1e-10)
        assert res.status == "converged"
        assert float(res.estimate) == pytest.approx(1.0, abs=1e-7)

    def test_exact_matches_float64_reference_in_float32(self):
        g = gen(10)
        u = torch.linspace(-15.0, 15.0, 600, dtype=F32).reshape(-1, 3)
        mean = (torch.randn(u.shape, generator=g) * 2.0).to(F32)
        log_std = (torch.rand(u.shape, generator=g) * 2.5 - 1.5).to(F32)
        low = torch.tensor([-1.0, -0.5, 2.0], dtype=F32)
        high = torch.tensor([1.0, 3.0, 2.5], dtype=F32)
        dist = SquashedGaussian(mean, log_std, low, high, jacobian="exact")
        got = dist.log_prob_latent(u)
        assert got.dtype == F32
        ref = reference_log_prob_latent(mean, log_std, low, high, u)
        torch.testing.assert_close(got.to(F64), ref, rtol=1e-5, atol=1e-5)
        # Per dimension, the log-det itself.
        ld_ref = torch.log((high.to(F64) - low.to(F64)) / 2.0) + log1m_tanh2_f64(u)
        torch.testing.assert_close(
            dist.log_abs_det_jacobian(u).to(F64), ld_ref, rtol=1e-5, atol=1e-5
        )
        # And float64 matches to float64 precision.
        d64 = SquashedGaussian(mean.to(F64), log_std.to(F64), low.to(F64), high.to(F64))
        torch.testing.assert_close(d64.log_prob_latent(u.to(F64)), ref, rtol=1e-9, atol=1e-9)

    def test_exact_float64_accuracy_past_softplus_threshold(self):
        dist = SquashedGaussian(t64(0.0), t64(0.0))
        for u in (-10.01, -10.5, -11.0, 10.01, 10.5, 11.0):
            with mpmath.workdps(60):
                want = float(mpmath.log(1 - mpmath.tanh(mpmath.mpf(u)) ** 2))
            got = float(dist.log_abs_det_jacobian(t64(u)).sum())
            assert got == pytest.approx(want, rel=1e-14, abs=1e-13), u

    def test_epsilon_jacobian_bias(self):
        # The seed's log(1 - tanh(u)^2 + 1e-6) overstates log|da/du| by
        # log(1 + 1e-6 / sech(u)^2):  3.76e-5 at |u| = 2.5,  5.49e-3 at |u| = 5,  4.81 nats at
        # |u| = 10 (the true value there is -18.61, the epsilon one floors near log(1e-6) =
        # -13.82), 6.80 at |u| = 11, and it grows by ~2 nats per unit of |u| beyond.
        # log pi is understated by the same amount.
        assert JACOBIAN_EPSILON == 1e-6
        mean, log_std = t64(0.0), t64(0.0)
        exact = SquashedGaussian(mean, log_std, jacobian="exact")
        eps = SquashedGaussian(mean, log_std, jacobian="epsilon")

        def bias(u: float) -> float:
            ut = t64(u)
            return float(eps.log_abs_det_jacobian(ut).sum() - exact.log_abs_det_jacobian(ut).sum())

        for sign in (1.0, -1.0):
            assert bias(sign * 2.5) == pytest.approx(3.76e-5, rel=1e-2)
            assert bias(sign * 5.0) == pytest.approx(5.49e-3, rel=1e-2)
            assert bias(sign * 10.0) == pytest.approx(4.806, abs=1e-3)
            assert bias(sign * 10.0) > 4.5
            assert bias(sign * 11.0) > 5.0
            assert bias(sign * 15.0) > 14.0
        # Against the float64 identity, not only against the "exact" mode:
        for u in (2.5, 5.0, 10.0):
            want = math.log1p(JACOBIAN_EPSILON / math.exp(float(log1m_tanh2_f64(t64(u)))))
            assert bias(u) == pytest.approx(want, rel=1e-6)
        # The epsilon mode's log pi is lower by the same amount.
        ut = t64(5.0)
        assert float(exact.log_prob_latent(ut) - eps.log_prob_latent(ut)) == pytest.approx(
            bias(5.0)
        )
        # Near u = 0 it is negligible.
        assert abs(bias(0.0)) < 2e-6

    def test_epsilon_bias_in_float32(self):
        exact = SquashedGaussian(torch.zeros(1), torch.zeros(1), jacobian="exact")
        eps = SquashedGaussian(torch.zeros(1), torch.zeros(1), jacobian="epsilon")
        u = torch.tensor([[10.0], [-10.0], [50.0], [1e3]])
        b = eps.log_abs_det_jacobian(u) - exact.log_abs_det_jacobian(u)
        assert torch.all(b[:2] > 4.5)
        assert torch.all(b[2:] > 80.0)
        # The epsilon mode floors near log(1e-6) once tanh(u) rounds to 1 in float32.
        torch.testing.assert_close(eps.log_abs_det_jacobian(u[2:]),
                                   torch.full((2, 1), math.log(1e-6)), rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------------------------------------
# SquashedGaussian: behaviour
# ---------------------------------------------------------------------------------------------


class TestSquashedGaussian:
    def test_log_prob_of_action_matches_rsample_float64(self):
        g = gen(11)
        mean = torch.randn(64, 3, dtype=F64, generator=g)
        log_std = torch.rand(64, 3, dtype=F64, generator=g) * 1.5 - 1.5
        low, high = t64(-1.0, -0.5, 0.0), t64(1.0, 3.0, 0.1)
        dist = SquashedGaussian(mean, log_std, low, high)
        action, lp = dist.rsample((8,), generator=gen(12))
        y = (action - dist.loc) / dist.scale
        ok = (y.abs() < 0.999).all(-1)  # away from saturation
        assert ok.float().mean() > 0.5
        torch.testing.assert_close(dist.log_prob(action)[ok], lp[ok], rtol=1e-9, atol=1e-9)

    def test_log_prob_of_action_matches_rsample_float32(self):
        g = gen(13)
        mean = torch.randn(64, 3, generator=g)
        log_std = torch.rand(64, 3, generator=g) * 1.5 - 1.5
        dist = SquashedGaussian(
            mean, log_std, torch.tensor([-1.0, -0.5, -2.0]), torch.tensor([1.0, 3.0, 2.0])
        )
        action, lp = dist.rsample((8,), generator=gen(14))
        assert action.dtype == lp.dtype == F32
        y = (action - dist.loc) / dist.scale
        ok = (y.abs() < 0.99).all(-1)
        assert ok.float().mean() > 0.5
        torch.testing.assert_close(dist.log_prob(action)[ok], lp[ok], rtol=1e-3, atol=5e-3)

    def test_float32_extreme_latents_finite_with_finite_gradients(self):
        for jac in ("exact", "epsilon", "none"):
            mean = torch.tensor([0.3, -0.2, 0.1, 0.0, -0.5, 0.7], requires_grad=True)
            log_std = torch.tensor([0.0, 0.5, -1.0, 1.0, -0.3, 0.2], requires_grad=True)
            dist = SquashedGaussian(mean, log_std, jacobian=jac)
            u = torch.tensor([1e3, -1e3, 50.0, -50.0, 9.0, -9.0])
            lp = dist.log_prob_latent(u)
            assert lp.dtype == F32 and torch.isfinite(lp)
            lp.backward()
            assert torch.isfinite(mean.grad).all() and torch.isfinite(log_std.grad).all()
            # Per dimension too (a [6, 1] batch of 1-D distributions).
            d1 = SquashedGaussian(mean.detach()[:, None], log_std.detach()[:, None], jacobian=jac)
            assert torch.isfinite(d1.log_prob_latent(u[:, None])).all()
        # The exact value at u = +-1e3 in float32 agrees with the float64 identity.
        mean = torch.zeros(2)
        d = SquashedGaussian(mean[:, None], torch.zeros(2, 1))
        uu = torch.tensor([[1e3], [-1e3]])
        ref = reference_log_prob_latent(mean[:, None], torch.zeros(2, 1), -1.0, 1.0, uu)
        torch.testing.assert_close(d.log_prob_latent(uu).to(F64), ref, rtol=1e-5, atol=1e-3)

    @pytest.mark.parametrize("dtype", [F32, F64])
    def test_actions_at_bounds_finite_with_finite_gradients(self, dtype):
        low = torch.tensor([-1.0, -0.5], dtype=dtype)
        high = torch.tensor([1.0, 3.0], dtype=dtype)
        for which in ("high", "low", "mixed"):
            mean = torch.tensor([0.2, -0.4], dtype=dtype, requires_grad=True)
            log_std = torch.tensor([-0.5, 0.3], dtype=dtype, requires_grad=True)
            dist = SquashedGaussian(mean, log_std, low, high)
            action = {"high": high, "low": low, "mixed": torch.stack([low[0], high[1]])}[which]
            lp = dist.log_prob(action.clone())
            assert torch.isfinite(lp), (which, lp)
            lp.backward()
            assert torch.isfinite(mean.grad).all() and torch.isfinite(log_std.grad).all()
            assert (mean.grad != 0).all()
            # The action maps to a large but finite latent.
            u = dist.unsquash(action)
            assert torch.isfinite(u).all() and (u.abs() > 8.0).all()

    @pytest.mark.parametrize(
        "dtype, low, high",
        [
            (F32, 0.9770380632759137, 1.9770380632759137),
            (F32, 0.6398146748542786, 2.1165409088134766),
            (F64, 0.7519778937864268, 5.089850217389866),
        ],
    )
    def test_saturated_actions_stay_inside_asymmetric_bounds(self, dtype, low, high):
        lo = torch.tensor([low], dtype=dtype)
        hi = torch.tensor([high], dtype=dtype)
        dist = SquashedGaussian(
            torch.tensor([-40.0], dtype=dtype), torch.tensor([-3.0], dtype=dtype), lo, hi
        )
        action, _ = dist.rsample((8,), generator=gen(0))
        assert (action >= lo).all() and (action <= hi).all(), (action.min().item(), lo.item())
        sat = dist.squash(torch.tensor([[-40.0], [40.0]], dtype=dtype))
        assert (sat >= lo).all() and (sat <= hi).all()

    def test_asymmetric_bounds_loc_scale_mode(self):
        low = t64(-0.5, -2.0, 0.0)
        high = t64(3.0, -1.0, 1e-3)
        mean = t64(0.3, -1.1, 2.0)
        dist = SquashedGaussian(mean, t64(0.0, 0.0, 0.0), low, high)
        torch.testing.assert_close(dist.loc, t64(1.25, -1.5, 5e-4))
        torch.testing.assert_close(dist.scale, t64(1.75, 0.5, 5e-4))
        torch.testing.assert_close(dist.mode, dist.loc + dist.scale * torch.tanh(mean))
        torch.testing.assert_close(dist.mode, dist.squash(mean))
        torch.testing.assert_close(dist.unsquash(dist.squash(mean)), mean, rtol=1e-9, atol=1e-9)
        assert ((dist.mode > low) & (dist.mode < high)).all()

    @pytest.mark.parametrize("dtype", [F32, F64])
    def test_rsample_inside_tensor_bounds(self, dtype):
        low = torch.tensor([-0.5, -2.0, 0.0, 5.0], dtype=dtype)
        high = torch.tensor([3.0, -1.0, 1e-2, 5.5], dtype=dtype)
        mean = torch.tensor([0.3, -3.0, 2.0, 0.0], dtype=dtype)
        log_std = torch.tensor([1.5, 0.0, 2.0, -1.0], dtype=dtype)
        dist = SquashedGaussian(mean.expand(16, 4), log_std, low, high)
        action, lp = dist.rsample((500,), generator=gen(15))
        assert action.shape == (500, 16, 4) and lp.shape == (500, 16)
        assert (action >= low).all() and (action <= high).all()
        if dtype == F64:
            # Strictly inside where the latent is moderate.
            y = (action - dist.loc) / dist.scale
            m = y.abs() < 0.999
            assert (
                (action[m] > low.expand_as(action)[m]) & (action[m] < high.expand_as(action)[m])
            ).all()
        assert torch.isfinite(lp).all()
        # Both edges get used, none of the mass goes outside.
        assert (action[..., 0] < 0.0).any() and (action[..., 0] > 2.5).any()

    def test_affine_term_included(self):
        g = gen(16)
        mean = torch.randn(10, 3, dtype=F64, generator=g)
        log_std = torch.rand(10, 3, dtype=F64, generator=g) - 0.5
        unit = SquashedGaussian(mean, log_std, -1.0, 1.0)
        wide = SquashedGaussian(mean, log_std, -2.0, 2.0)
        u = torch.randn(10, 3, dtype=F64, generator=g)
        diff = unit.log_prob_latent(u) - wide.log_prob_latent(u)
        torch.testing.assert_close(diff, torch.full((10,), 3 * LOG_2, dtype=F64))
        a = unit.squash(u)
        torch.testing.assert_close(wide.squash(u), 2.0 * a)
        torch.testing.assert_close(
            unit.log_prob(a) - wide.log_prob(2.0 * a), diff, rtol=1e-9, atol=1e-9
        )
        # An asymmetric interval of width w shifts by log(w / 2) per dimension.
        shifted = SquashedGaussian(mean, log_std, t64(-0.5, 0.0, 10.0), t64(3.0, 0.5, 11.0))
        want = unit.log_prob_latent(u) - math.log(1.75) - math.log(0.25) - math.log(0.5)
        torch.testing.assert_close(shifted.log_prob_latent(u), want)
        # The affine term is kept by every jacobian mode, including "none".
        for jac in ("epsilon", "none"):
            a1 = SquashedGaussian(mean, log_std, -1.0, 1.0, jacobian=jac).log_prob_latent(u)
            a2 = SquashedGaussian(mean, log_std, -2.0, 2.0, jacobian=jac).log_prob_latent(u)
            torch.testing.assert_close(a1 - a2, torch.full((10,), 3 * LOG_2, dtype=F64))
        none = SquashedGaussian(mean, log_std, -2.0, 2.0, jacobian="none")
        torch.testing.assert_close(none.log_prob_latent(u), none.base.log_prob(u) - 3 * LOG_2)

    @pytest.mark.parametrize(
        "mean, log_std, low, high",
        [(0.0, 0.0, -1.0, 1.0), (0.5, -1.0, -0.5, 3.0), (-1.2, 0.4, -2.0, 2.0)],
    )
    def test_entropy_matches_quadrature(self, mean, log_std, low, high):
        dist = SquashedGaussian(t64(mean), t64(log_std), low, high)
        f = density_1d(dist)

        def plogp(a: float) -> float:
            p = f(a)
            return p * math.log(p) if p > 0.0 else 0.0

        def plog2p(a: float) -> float:
            p = f(a)
            return p * math.log(p) ** 2 if p > 0.0 else 0.0

        h = -quad_1d(plogp, low, high)
        var = quad_1d(plog2p, low, high) - h * h
        n = 20_000
        est = float(dist.entropy(n, generator=gen(17)))
        se = math.sqrt(var / n)
        assert abs(est - h) < 5.0 * se, (est, h, se)
        # The estimate is differentiable.
        m = t64(mean).requires_grad_(True)
        SquashedGaussian(m, t64(log_std), low, high).entropy(16, generator=gen(18)).backward()
        assert torch.isfinite(m.grad).all()

    def test_entropy_shape(self):
        dist = SquashedGaussian(torch.zeros(4, 2), torch.zeros(2))
        assert dist.entropy(8).shape == (4,)

    def test_stateless_call_order(self):
        g0 = gen(19)
        mean = torch.randn(5, 3, dtype=F64, generator=g0)
        log_std = torch.rand(5, 3, dtype=F64, generator=g0) - 0.5
        low, high = t64(-0.5, -1.0, 0.0), t64(3.0, 1.0, 2.0)
        x = SquashedGaussian(mean, log_std, low, high).squash(
            torch.randn(5, 3, dtype=F64, generator=g0)
        )

        def run(dist: SquashedGaussian, order: str) -> dict[str, torch.Tensor]:
            out = {}
            for step in order:
                if step == "r":
                    out["ra"], out["rl"] = dist.rsample((4,), generator=gen(20))
                elif step == "s":
                    out["sa"], out["sl"] = dist.sample((4,), generator=gen(21))
                elif step == "l":
                    out["l"] = dist.log_prob(x)
                elif step == "e":
                    out["e"] = dist.entropy(32, generator=gen(22))
            return out

        shared = SquashedGaussian(mean, log_std, low, high)
        ref = run(SquashedGaussian(mean, log_std, low, high), "rsle")
        for order in ("rsle", "elsr", "lrse", "selr", "rrss"):
            for dist in (shared, SquashedGaussian(mean, log_std, low, high)):
                got = run(dist, order)
                for k, v in got.items():
                    torch.testing.assert_close(v, ref[k], rtol=0.0, atol=0.0)
        # The same object scored twice on different inputs is not affected by the first call.
        a1, _ = shared.sample(generator=gen(23))
        first = shared.log_prob(a1)
        shared.log_prob(x)
        torch.testing.assert_close(shared.log_prob(a1), first, rtol=0.0, atol=0.0)
        # log_prob of an action is the same whether or not rsample was called before.
        a2, lp2 = shared.rsample(generator=gen(24))
        torch.testing.assert_close(SquashedGaussian(mean, log_std, low, high).log_prob(a2.detach()),
                                   shared.log_prob(a2.detach()), rtol=0.0, atol=0.0)
        # sample and rsample draw the same numbers from the same generator state.
        sa, sl = shared.sample(generator=gen(24))
        torch.testing.assert_close(sa, a2.detach(), rtol=0.0, atol=0.0)
        torch.testing.assert_close(sl, lp2.detach(), rtol=0.0, atol=0.0)
        assert not sa.requires_grad and not sl.requires_grad

    def test_rsample_gradients(self):
        mean = t64(0.2, -0.4).requires_grad_(True)
        log_std = t64(-0.5, 0.3).requires_grad_(True)
        dist = SquashedGaussian(mean, log_std, t64(-0.5, -1.0), t64(3.0, 1.0))
        action, lp = dist.rsample((16,), generator=gen(25))
        assert action.requires_grad and lp.requires_grad
        (action.sum() + lp.sum()).backward()
        assert torch.isfinite(mean.grad).all() and (mean.grad != 0).all()
        assert torch.isfinite(log_std.grad).all() and (log_std.grad != 0).all()

    @pytest.mark.parametrize(
        "batch, sample_shape",
        [((4,), ()), ((4,), (5,)), ((2, 4), ()), ((2, 4), (5,)), ((2, 4), (5, 6)), ((), (7,))],
    )
    def test_batch_shapes(self, batch, sample_shape):
        a_dim = 3
        mean = torch.zeros(*batch, a_dim)
        for log_std in (torch.zeros(a_dim), torch.zeros(*batch, a_dim)):
            dist = SquashedGaussian(
                mean, log_std, torch.tensor([-1.0, -0.5, 0.0]), torch.tensor([1.0, 3.0, 1.0])
            )
            action, lp = dist.rsample(sample_shape)
            assert action.shape == (*sample_shape, *batch, a_dim)
            assert lp.shape == (*sample_shape, *batch)
            sa, sl = dist.sample(torch.Size(sample_shape))
            assert sa.shape == action.shape and sl.shape == lp.shape
            assert dist.log_prob(action).shape == lp.shape
            assert dist.log_prob_latent(torch.zeros(*sample_shape, *batch, a_dim)).shape == lp.shape
            assert dist.mode.shape == (*batch, a_dim)
            assert dist.log_abs_det_jacobian(torch.zeros(*batch, a_dim)).shape == (*batch, a_dim)
            assert dist.entropy(3).shape == batch

    @pytest.mark.parametrize("dtype", [F32, F64])
    def test_dtype_follows_mean(self, dtype):
        dist = SquashedGaussian(torch.zeros(2, dtype=dtype), torch.zeros(2, dtype=dtype), -0.5, 3.0)
        action, lp = dist.rsample((3,))
        assert action.dtype == lp.dtype == dist.loc.dtype == dist.scale.dtype == dtype
        assert dist.log_prob(action).dtype == dtype and dist.mode.dtype == dtype

    def test_constructor_errors(self):
        m, s = torch.zeros(2), torch.zeros(2)
        with pytest.raises(ValueError):
            SquashedGaussian(m, s, jacobian="bogus")  # type: ignore[arg-type]
        with pytest.raises(ValueError):
            SquashedGaussian(m, s, low=1.0, high=1.0)
        with pytest.raises(ValueError):
            SquashedGaussian(m, s, low=2.0, high=-2.0)
        with pytest.raises(ValueError):
            SquashedGaussian(m, s, log_std_min=3.0, log_std_max=-3.0)
        # Valid modes construct.
        for jac in ("exact", "epsilon", "none"):
            assert SquashedGaussian(m, s, jacobian=jac).jacobian == jac


# ---------------------------------------------------------------------------------------------
# Property tests
# ---------------------------------------------------------------------------------------------


@st.composite
def squashed_cases(draw):
    dtype = draw(st.sampled_from([F32, F64]))
    a_dim = draw(st.integers(1, 4))
    fl = st.floats
    means = draw(st.lists(fl(-3.0, 3.0), min_size=a_dim, max_size=a_dim))
    log_stds = draw(st.lists(fl(-2.0, 1.0), min_size=a_dim, max_size=a_dim))
    lows = draw(st.lists(fl(-3.0, 3.0), min_size=a_dim, max_size=a_dim))
    widths = draw(st.lists(fl(0.5, 6.0), min_size=a_dim, max_size=a_dim))
    seed = draw(st.integers(0, 2**31 - 1))
    return dtype, means, log_stds, lows, [lo + w for lo, w in zip(lows, widths, strict=True)], seed


@settings(max_examples=80, deadline=None)
@given(squashed_cases())
def test_property_squashed(case):
    dtype, means, log_stds, lows, highs, seed = case
    mean = torch.tensor(means, dtype=dtype)
    log_std = torch.tensor(log_stds, dtype=dtype)
    low = torch.tensor(lows, dtype=dtype)
    high = torch.tensor(highs, dtype=dtype)
    assert (high > low).all()
    dist = SquashedGaussian(mean, log_std, low, high)
    action, lp = dist.rsample((64,), generator=gen(seed))

    # Inside the bounds, exactly (equality allowed: a saturated tanh lands on the bound; squash
    # clamps, because loc - scale need not round to low for asymmetric bounds).
    assert (action >= low).all() and (action <= high).all()
    assert torch.isfinite(action).all() and torch.isfinite(lp).all()

    lp_a = dist.log_prob(action)
    assert torch.isfinite(lp_a).all()

    y = (action - dist.loc) / dist.scale
    moderate = (y.abs() < 0.99).all(-1)
    if moderate.any():
        tol = dict(rtol=1e-9, atol=1e-8) if dtype == F64 else dict(rtol=1e-3, atol=2e-2)
        torch.testing.assert_close(lp_a[moderate], lp[moderate], **tol)

    # log|da/du| <= log s per dimension, for drawn, saturated and extreme latents.
    u = torch.cat(
        [
            dist.unsquash(action),
            torch.tensor(
                [[0.0] * len(means), [1e-8] * len(means), [30.0] * len(means)], dtype=dtype
            ),
        ]
    )
    ld = dist.log_abs_det_jacobian(u)
    assert torch.isfinite(ld).all()
    assert (ld <= torch.log(dist.scale) + 4 * torch.finfo(dtype).eps).all()

    # The exact mode agrees with the float64 reference at the drawn latents. (float64 atol is
    # 1e-8, not 1e-9: see test_exact_float64_accuracy_past_softplus_threshold.)
    ref = reference_log_prob_latent(mean, log_std, low, high, u)
    rtol, atol = (1e-10, 1e-8) if dtype == F64 else (1e-5, 1e-4)
    torch.testing.assert_close(dist.log_prob_latent(u).to(F64), ref, rtol=rtol, atol=atol)


@settings(max_examples=50, deadline=None)
@given(
    st.sampled_from([F32, F64]),
    st.floats(-3.0, 3.0),
    st.floats(-3.0, 1.5),
    st.floats(-1e3, 1e3),
)
def test_property_diag_score_and_finite(dtype, mean, log_std, x):
    m = torch.tensor([mean], dtype=dtype, requires_grad=True)
    s = torch.tensor([log_std], dtype=dtype, requires_grad=True)
    dist = DiagGaussian(m, s)
    xt = torch.tensor([x], dtype=dtype)
    lp = dist.log_prob(xt)
    assert torch.isfinite(lp)
    gm, gs = torch.autograd.grad(lp, (m, s))
    sm, ss = dist.score(xt)
    tol = dict(rtol=1e-10, atol=1e-10) if dtype == F64 else dict(rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(sm, gm, **tol)
    torch.testing.assert_close(ss, gs, **tol)


# ---------------------------------------------------------------------------------------------
# CUDA
# ---------------------------------------------------------------------------------------------


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", [F32, F64])
def test_cuda(dtype):
    dev = "cuda"
    mean = torch.tensor([[0.3, -0.2], [1.0, 2.0]], dtype=dtype, device=dev, requires_grad=True)
    log_std = torch.tensor([-0.5, 0.2], dtype=dtype, device=dev, requires_grad=True)
    low = torch.tensor([-0.5, -1.0], dtype=dtype, device=dev)
    high = torch.tensor([3.0, 1.0], dtype=dtype, device=dev)

    g = DiagGaussian(mean, log_std)
    x = g.rsample((3,), generator=gen(0, dev))
    assert x.device.type == "cuda" and x.dtype == dtype
    assert g.log_prob(x).shape == (3, 2)
    assert g.entropy().device.type == "cuda"
    assert g.kl(DiagGaussian(mean.detach(), log_std.detach())).abs().max() < 1e-6
    sm, ss = g.score(x.detach())
    assert sm.device.type == ss.device.type == "cuda"

    for bounds in ((-1.0, 1.0), (low, high)):
        dist = SquashedGaussian(mean, log_std, *bounds)
        assert dist.loc.device.type == dist.scale.device.type == "cuda"
        action, lp = dist.rsample((5,), generator=gen(1, dev))
        assert action.device.type == lp.device.type == "cuda"
        assert action.dtype == lp.dtype == dtype
        assert (action >= dist.low).all() and (action <= dist.high).all()
        assert torch.isfinite(dist.log_prob(action)).all()
        assert torch.isfinite(dist.log_prob(dist.high.expand(2, 2))).all()
        u = torch.tensor([1e3, -50.0], dtype=dtype, device=dev)
        ext = dist.log_prob_latent(u)
        assert torch.isfinite(ext).all()
        (lp.sum() + ext.sum() + dist.entropy(4, generator=gen(2, dev)).sum()).backward()
        assert torch.isfinite(mean.grad).all() and torch.isfinite(log_std.grad).all()
        mean.grad = log_std.grad = None
        assert dist.mode.device.type == "cuda"

    # Same numbers as on the CPU (the latent is moved, so the draw is identical).
    cpu = SquashedGaussian(mean.detach().cpu(), log_std.detach().cpu(), low.cpu(), high.cpu())
    gpu = SquashedGaussian(mean.detach(), log_std.detach(), low, high)
    uu = torch.linspace(-12.0, 12.0, 50, dtype=dtype).reshape(25, 2)
    tol = dict(rtol=1e-5, atol=1e-4) if dtype == F32 else dict(rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(
        gpu.log_prob_latent(uu.to(dev)).cpu(), cpu.log_prob_latent(uu), **tol
    )
