"""Tests for :class:`helmsman.core.distributions.Beta`, the bounded policy of Chou et al. (2017).

References are independent of the code under test: scipy.stats.beta and scipy.special (float64),
a 40-digit mpmath evaluation of the closed forms, torch.distributions.Beta, Monte-Carlo estimates
with a standard-error tolerance, and finite differences of the regularized incomplete beta
function for the implicit reparameterization gradient.
"""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest
import torch
from scipy import special, stats

from helmsman.core.distributions import Beta, lbeta

F64 = torch.float64
F32 = torch.float32
mpmath.mp.dps = 40


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def col(values, dtype=F64) -> torch.Tensor:
    """``values`` as a ``[n, 1]`` tensor: n one-dimensional distributions."""
    return torch.tensor(np.asarray(values, dtype=np.float64), dtype=dtype).reshape(-1, 1)


def mp_lbeta(a, b):
    a, b = mpmath.mpf(a), mpmath.mpf(b)
    return mpmath.loggamma(a) + mpmath.loggamma(b) - mpmath.loggamma(a + b)


def mp_logpdf(a: float, b: float, x: float) -> float:
    a, b, x = mpmath.mpf(a), mpmath.mpf(b), mpmath.mpf(x)
    return float((a - 1) * mpmath.log(x) + (b - 1) * mpmath.log1p(-x) - mp_lbeta(a, b))


def mp_entropy(a: float, b: float) -> float:
    a, b = mpmath.mpf(a), mpmath.mpf(b)
    s = a + b
    return float(
        mp_lbeta(a, b)
        - (a - 1) * mpmath.digamma(a)
        - (b - 1) * mpmath.digamma(b)
        + (s - 2) * mpmath.digamma(s)
    )


def mp_kl(a1: float, b1: float, a2: float, b2: float) -> float:
    a1, b1, a2, b2 = map(mpmath.mpf, (a1, b1, a2, b2))
    psi_s = mpmath.digamma(a1 + b1)
    return float(
        mp_lbeta(a2, b2)
        - mp_lbeta(a1, b1)
        + (a1 - a2) * (mpmath.digamma(a1) - psi_s)
        + (b1 - b2) * (mpmath.digamma(b1) - psi_s)
    )


def concentrations(n: int, lo: float, hi: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` pairs log-uniform in ``[lo, hi]``, rounded to float32 so both dtypes see the same
    values."""
    rng = np.random.default_rng(seed)
    a, b = np.exp(rng.uniform(math.log(lo), math.log(hi), (2, n)))
    return a.astype(np.float32).astype(np.float64), b.astype(np.float32).astype(np.float64)


# -- the log-density ---------------------------------------------------------------------------
def test_log_prob_matches_scipy_on_asymmetric_bounds():
    a, b = concentrations(50, 1.0, 500.0, 0)
    low, high = (
        torch.tensor([-1.0, 0.5, -3.0], dtype=F64),
        torch.tensor([3.0, 2.0, -2.5], dtype=F64),
    )
    alpha, beta = (
        torch.tensor(a).reshape(-1, 1).repeat(1, 3),
        torch.tensor(b).reshape(-1, 1).repeat(1, 3),
    )
    dist = Beta(alpha, beta, low, high)
    x = torch.tensor(stats.beta.rvs(a[:, None], b[:, None], size=(50, 3), random_state=1))
    action = dist.to_action(x)
    assert ((action >= low) & (action <= high)).all()
    expected = stats.beta.logpdf(
        action.numpy(), a[:, None], b[:, None], loc=low.numpy(), scale=(high - low).numpy()
    ).sum(-1)
    np.testing.assert_allclose(dist.log_prob(action).numpy(), expected, rtol=1e-10, atol=1e-10)
    # the latent form is the same density without the round trip, affine term included
    np.testing.assert_allclose(dist.log_prob_latent(x).numpy(), expected, rtol=1e-10, atol=1e-10)
    unit = Beta(alpha, beta, 0.0, 1.0).log_prob_latent(x)
    torch.testing.assert_close(dist.log_prob_latent(x), unit - torch.log(high - low).sum())


@pytest.mark.parametrize("dtype", [F32, F64])
def test_log_prob_exactly_at_the_bounds_is_the_exact_limit(dtype):
    # alpha = 1 (beta = 1): the density is finite at x = 0 (x = 1); above 1 it is 0 there.
    a = [1.0, 1.0, 2.0, 1.0, 30.0, 1.5, 1.0]
    b = [1.0, 3.0, 1.0, 12.0, 20.0, 1.0, 1.0 + 1e-6]
    for x in (0.0, 1.0):
        got = Beta(col(a, dtype), col(b, dtype), 0.0, 1.0).log_prob_latent(
            torch.full((7, 1), x, dtype=dtype)
        )
        expected = stats.beta.logpdf(x, np.array(a, np.float32), np.array(b, np.float32))
        assert not torch.isnan(got).any()
        assert (torch.isinf(got).numpy() == np.isinf(expected)).all()
        finite = np.isfinite(expected)
        np.testing.assert_allclose(
            got.double().numpy()[finite], expected[finite], rtol=1e-6, atol=1e-6
        )
    # and on the env's own (asymmetric) bounds, through log_prob(action)
    dist = Beta(col([1.0, 2.0]), col([3.0, 1.0]), -1.0, 3.0)
    lp_low, lp_high = (
        dist.log_prob(torch.full((2, 1), -1.0, dtype=F64)),
        dist.log_prob(torch.full((2, 1), 3.0, dtype=F64)),
    )
    np.testing.assert_allclose(lp_low.numpy(), [math.log(3.0 / 4.0), -math.inf])
    np.testing.assert_allclose(lp_high.numpy(), [-math.inf, math.log(2.0 / 4.0)])


@pytest.mark.parametrize("dtype,tol", [(F64, 1e-12), (F32, 2e-5)])
def test_log_prob_near_the_bounds_matches_mpmath(dtype, tol):
    a, b = concentrations(40, 1.0, 50.0, 2)
    for x in (1e-7, 1e-3, 1.0 - 1e-3, 1.0 - 2**-23):
        xs = float(np.float32(x))
        got = Beta(col(a, dtype), col(b, dtype), 0.0, 1.0).log_prob_latent(
            torch.full((40, 1), xs, dtype=dtype)
        )
        expected = np.array([mp_logpdf(p, q, xs) for p, q in zip(a, b, strict=True)])
        assert torch.isfinite(got).all()
        np.testing.assert_allclose(got.double().numpy(), expected, rtol=tol, atol=tol * 10)


@pytest.mark.parametrize("lo,hi", [(1.0, 10.0), (10.0, 100.0), (100.0, 3000.0), (1.0, 3000.0)])
def test_float32_log_prob_and_entropy_stay_exact_at_large_concentrations(lo, hi):
    # The plain lgamma formulas lose 1e-3 in float32 at concentrations in the thousands (shown on
    # torch.distributions.Beta); the Stirling forms keep the float64 answer to about 1e-5.
    a, b = concentrations(100, lo, hi, 3)
    x = np.clip(stats.beta.rvs(a, b, random_state=4).astype(np.float32).astype(np.float64), 1e-30,
                1 - 2**-24)
    ref_lp = np.array([mp_logpdf(*t) for t in zip(a, b, x, strict=True)])
    ref_h = np.array([mp_entropy(*t) for t in zip(a, b, strict=True)])
    for dtype, tol in ((F64, 1e-12), (F32, 2e-5)):
        dist = Beta(col(a, dtype), col(b, dtype), 0.0, 1.0)
        lp = dist.log_prob_latent(col(x, dtype)).double().numpy()
        np.testing.assert_allclose(lp, ref_lp, rtol=0, atol=tol)
        np.testing.assert_allclose(dist.entropy().double().numpy(), ref_h, rtol=0, atol=tol)
    if hi >= 3000:
        plain = torch.distributions.Beta(torch.tensor(a, dtype=F32), torch.tensor(b, dtype=F32))
        assert (
            np.abs(plain.log_prob(torch.tensor(x, dtype=F32)).double().numpy() - ref_lp).max()
            > 5e-4
        )


def test_lbeta_is_continuous_across_its_branches():
    # each side of the switch to the Stirling forms at 10, for the smaller and the larger argument
    edges = [np.nextafter(10.0, 0.0), 10.0, np.nextafter(10.0, 20.0)]
    pairs = [(p, q) for p in edges for q in (2.5, 9.0, 10.0, 11.0, 700.0)] + [
        (1.5, q) for q in edges
    ]
    a, b = np.array(pairs).T
    expected = np.array([float(mp_lbeta(p, q)) for p, q in pairs])
    np.testing.assert_allclose(
        lbeta(torch.tensor(a), torch.tensor(b)).numpy(), expected, rtol=1e-14, atol=1e-14
    )
    np.testing.assert_allclose(
        lbeta(torch.tensor(b), torch.tensor(a)).numpy(), expected, rtol=1e-14, atol=1e-14
    )
    np.testing.assert_allclose(
        lbeta(torch.tensor(a), torch.tensor(b)).numpy(), special.betaln(a, b), rtol=1e-13
    )


def test_log_prob_gradient_is_the_analytic_score():
    # d log p / d alpha = log x - psi(alpha) + psi(alpha + beta), on both sides of every branch
    a = torch.tensor([1.0, 1.3, 5.0, 9.99, 10.0, 15.0, 900.0, 2.0], dtype=F64, requires_grad=True)
    b = torch.tensor(
        [1.0, 2.0, 1.0, 12.0, 400.0, 40.0, 1200.0, 3000.0], dtype=F64, requires_grad=True
    )
    x = torch.tensor([0.5, 0.3, 0.999, 0.45, 0.03, 0.2, 0.43, 1e-7], dtype=F64)
    lp = Beta(a.unsqueeze(-1), b.unsqueeze(-1), 0.0, 1.0).log_prob_latent(x.unsqueeze(-1))
    ga, gb = torch.autograd.grad(lp.sum(), (a, b))
    a0, b0 = a.detach(), b.detach()
    psi_s = torch.digamma(a0 + b0)
    torch.testing.assert_close(ga, torch.log(x) - torch.digamma(a0) + psi_s, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(
        gb, torch.log1p(-x) - torch.digamma(b0) + psi_s, rtol=1e-10, atol=1e-10
    )


# -- entropy, moments, KL ----------------------------------------------------------------------
def test_entropy_matches_scipy_and_monte_carlo():
    a, b = np.array([1.0, 1.7, 4.0, 30.0, 1.2]), np.array([1.0, 1.7, 1.5, 80.0, 900.0])
    low, high = (
        torch.tensor([-1.0, 0.5, 0.0, -2.0, 10.0], dtype=F64),
        torch.tensor([3.0, 2.0, 1.0, 2.0, 10.5], dtype=F64),
    )
    dist = Beta(torch.tensor(a), torch.tensor(b), low, high)
    expected = stats.beta.entropy(a, b, loc=low.numpy(), scale=(high - low).numpy()).sum()
    assert float(dist.entropy()) == pytest.approx(expected, rel=1e-10, abs=1e-10)
    x, _, log_prob = dist.rsample_latent((100_000,), gen(5))
    estimate, se = float(-log_prob.mean()), float(log_prob.std() / math.sqrt(100_000))
    assert abs(float(dist.entropy()) - estimate) < 5 * se


def test_entropy_gradient_matches_torch_distributions():
    a = torch.tensor([1.0, 1.5, 8.0, 10.0, 60.0, 2.0], dtype=F64, requires_grad=True)
    b = torch.tensor([1.0, 4.0, 12.0, 10.0, 45.0, 300.0], dtype=F64, requires_grad=True)
    ours = torch.autograd.grad(Beta(a, b, 0.0, 1.0).entropy(), (a, b))
    theirs = torch.autograd.grad(torch.distributions.Beta(a, b).entropy().sum(), (a, b))
    for g, t in zip(ours, theirs, strict=True):
        torch.testing.assert_close(g, t, rtol=1e-9, atol=1e-9)


def test_mean_mode_and_variance_match_scipy():
    a, b = (
        np.array([1.0, 1.0, 2.0, 5.0, 1.0 + 1e-3, 40.0]),
        np.array([1.0, 3.0, 1.0, 2.0, 7.0, 40.0]),
    )
    low, high = -1.0, 3.0
    dist = Beta(torch.tensor(a), torch.tensor(b), low, high)
    np.testing.assert_allclose(
        dist.mean.numpy(), stats.beta.mean(a, b, loc=low, scale=4.0), rtol=1e-14
    )
    np.testing.assert_allclose(
        dist.variance.numpy(), stats.beta.var(a, b, loc=low, scale=4.0), rtol=1e-12
    )
    np.testing.assert_allclose(
        dist.log_std.exp().numpy(), stats.beta.std(a, b, loc=low, scale=4.0), rtol=1e-12
    )
    # the mode maximises the density (the centre for the uniform, a bound where a concentration is
    # 1)
    expected_mode = np.where(a + b > 2, low + 4.0 * (a - 1) / np.maximum(a + b - 2, 1e-300), 1.0)
    np.testing.assert_allclose(dist.mode.numpy(), expected_mode, rtol=1e-12, atol=1e-12)
    grid = np.linspace(low, high, 40_001)
    dense = stats.beta.logpdf(grid[:, None], a[1:], b[1:], loc=low, scale=4.0).argmax(0)
    np.testing.assert_allclose(dist.mode.numpy()[1:], grid[dense], atol=2e-4)


def test_kl_matches_torch_distributions_and_monte_carlo():
    g = gen(6)
    a1, b1, a2, b2 = (1.0 + 5.0 * torch.rand(6, 3, dtype=F64, generator=g) for _ in range(4))
    p, q = Beta(a1, b1, -2.0, 1.0), Beta(a2, b2, -2.0, 1.0)
    expected = torch.distributions.kl_divergence(
        torch.distributions.Beta(a1, b1), torch.distributions.Beta(a2, b2)
    ).sum(-1)
    torch.testing.assert_close(p.kl(q), expected, rtol=1e-10, atol=1e-12)
    one_p, one_q = Beta(a1[0], b1[0], -2.0, 1.0), Beta(a2[0], b2[0], -2.0, 1.0)
    action, log_p = one_p.rsample((200_000,), gen(7))
    diff = log_p - one_q.log_prob(action)
    assert abs(float(one_p.kl(one_q)) - float(diff.mean())) < 5 * float(diff.std()) / math.sqrt(
        200_000
    )
    assert float(q.kl(p).sum()) != pytest.approx(float(p.kl(q).sum()), rel=1e-3)  # not symmetric
    torch.testing.assert_close(p.kl(p), torch.zeros(6, dtype=F64), rtol=0, atol=0)


@pytest.mark.parametrize(
    "lo,hi", [(1.0, 3.0), (1.0, 30.0), (10.0, 100.0), (100.0, 3000.0), (1.0, 3000.0)]
)
def test_float32_kl_of_nearby_policies_is_accurate_and_not_negative(lo, hi):
    # TRPO's trust region: KL of 1e-7..1e-2 between nearby policies, in float32, within about
    # eps * (|a2 - a1| + |b2 - b1|); the plain formula (torch.distributions') is 5e-3 off at 1000.
    a1, b1 = concentrations(100, lo, hi, 8)
    rng = np.random.default_rng(9)
    a2, b2 = (c * np.exp(rng.normal(0.0, 3e-3, 100)) for c in (a1, b1))
    a2, b2 = a2.astype(np.float32).astype(np.float64), b2.astype(np.float32).astype(np.float64)
    expected = np.array([mp_kl(*t) for t in zip(a1, b1, a2, b2, strict=True)])
    kl = Beta(col(a1, F32), col(b1, F32)).kl(Beta(col(a2, F32), col(b2, F32))).double().numpy()
    assert (kl >= 0).all()
    step = np.abs(a2 - a1) + np.abs(b2 - b1)
    assert (np.abs(kl - expected) <= 1e-3 * expected + 1e-6 * step + 1e-9).all()
    kl64 = Beta(col(a1), col(b1)).kl(Beta(col(a2), col(b2))).numpy()
    np.testing.assert_allclose(kl64, expected, rtol=1e-9, atol=1e-15)


def test_kl_hessian_at_equal_policies_is_the_fisher_information():
    # What TRPO's Fisher-vector products differentiate: d^2 KL(old || new) / d new^2 at new = old is
    # the Fisher matrix [[psi'(a) - psi'(s), -psi'(s)], [-psi'(s), psi'(b) - psi'(s)]].
    for a0, b0 in ((1.3, 2.5), (12.0, 40.0), (800.0, 1500.0), (2.0, 500.0)):
        old = Beta(torch.tensor([a0], dtype=F64), torch.tensor([b0], dtype=F64))

        def kl(params: torch.Tensor, old: Beta = old) -> torch.Tensor:
            return old.kl(Beta(params[:1], params[1:]))

        hessian = torch.autograd.functional.hessian(kl, torch.tensor([a0, b0], dtype=F64))
        t_s, t_a, t_b = (float(special.polygamma(1, v)) for v in (a0 + b0, a0, b0))
        fisher = torch.tensor([[t_a - t_s, -t_s], [-t_s, t_b - t_s]], dtype=F64)
        torch.testing.assert_close(hessian, fisher, rtol=1e-8, atol=1e-14)


# -- sampling ----------------------------------------------------------------------------------
def test_samples_follow_the_distribution():
    a, b = (
        torch.tensor([1.0, 1.7, 4.0, 300.0], dtype=F64),
        torch.tensor([1.0, 1.2, 30.0, 200.0], dtype=F64),
    )
    x = Beta(a, b, 0.0, 1.0).sample_latent((20_000,), gen(10))
    for i in range(4):
        assert stats.kstest(x[:, i].numpy(), stats.beta(float(a[i]), float(b[i])).cdf).pvalue > 1e-3


@pytest.mark.parametrize("dtype", [F32, F64])
def test_samples_stay_strictly_inside_the_bounds_with_finite_log_probs(dtype):
    # concentrations that put much of the mass within one ulp of a bound
    big = 1e6 if dtype == F32 else 1e15
    a = col([1.0, 1.0, big, 1.0, 2.0], dtype).repeat(1, 2)
    b = col([1.0, big, 1.0, 1.0 + 1e-7, 2.0], dtype).repeat(1, 2)
    low, high = torch.tensor([-1.0, 0.5], dtype=dtype), torch.tensor([3.0, 2.0], dtype=dtype)
    dist = Beta(a, b, low, high)
    x, action, log_prob = dist.rsample_latent((5_000,), gen(11))
    assert ((x > 0) & (x < 1)).all()
    assert x.max() == 1.0 - torch.finfo(dtype).eps / 2  # the largest value below 1 was reached
    assert ((action >= low) & (action <= high)).all()
    assert torch.isfinite(log_prob).all()
    torch.testing.assert_close(log_prob, dist.log_prob_latent(x))


def test_a_generator_makes_draws_reproducible():
    dist = Beta(col([1.5, 20.0]), col([3.0, 2.0]))
    first, second = dist.sample((100,), gen(12))[0], dist.sample((100,), gen(12))[0]
    assert torch.equal(first, second) and not torch.equal(first, dist.sample((100,), gen(13))[0])


def test_rsample_gradient_is_the_implicit_reparameterization_one():
    # For every drawn x: dx/dalpha = -(dF/dalpha)(x) / f(x), F the CDF (regularized incomplete
    # beta),
    # its derivative in alpha by central differences of scipy's betainc.
    for a0, b0 in ((1.2, 3.0), (1.7, 1.7), (25.0, 40.0)):
        alpha = torch.full((400, 1), a0, dtype=F64, requires_grad=True)
        beta = torch.full((400, 1), b0, dtype=F64, requires_grad=True)
        x, _, _ = Beta(alpha, beta, 0.0, 1.0).rsample_latent(generator=gen(14))
        ga, gb = torch.autograd.grad(x.sum(), (alpha, beta))
        xs = x.detach().numpy()[:, 0]
        pdf = stats.beta.pdf(xs, a0, b0)
        keep = pdf > 1e-3 * pdf.max()  # the tails, where the difference quotient itself is noisy
        h = 1e-6
        dF_da = (special.betainc(a0 + h, b0, xs) - special.betainc(a0 - h, b0, xs)) / (2 * h)
        dF_db = (special.betainc(a0, b0 + h, xs) - special.betainc(a0, b0 - h, xs)) / (2 * h)
        np.testing.assert_allclose(
            ga.numpy()[keep, 0], -dF_da[keep] / pdf[keep], rtol=2e-3, atol=1e-7
        )
        np.testing.assert_allclose(
            gb.numpy()[keep, 0], -dF_db[keep] / pdf[keep], rtol=2e-3, atol=1e-7
        )


def test_rsample_gradient_of_the_mean_action_is_exact_in_expectation():
    # d E[a] / d alpha for a on [-1, 3]: 4 beta / (alpha + beta)^2, from the pathwise estimator
    alpha, beta = (
        torch.tensor([2.0], dtype=F64, requires_grad=True),
        torch.tensor([5.0], dtype=F64, requires_grad=True),
    )
    action, _ = Beta(alpha, beta, -1.0, 3.0).rsample((200_000,), gen(15))
    ga, gb = torch.autograd.grad(action.mean(), (alpha, beta))
    assert float(ga) == pytest.approx(4.0 * 5.0 / 49.0, rel=1e-2)
    assert float(gb) == pytest.approx(-4.0 * 2.0 / 49.0, rel=1e-2)


def test_unimodal_keeps_both_concentrations_at_least_one():
    raw = torch.tensor([-100.0, -20.0, 0.0, 5.0, 100.0])
    dist = Beta.unimodal(raw, raw.flip(0))
    assert (dist.alpha >= 1.0).all() and (dist.beta >= 1.0).all()
    torch.testing.assert_close(dist.alpha[2], torch.tensor(1.0 + math.log(2.0)))
    x = dist.sample_latent((1000,), gen(16))
    assert torch.isfinite(dist.log_prob_latent(x)).all() and torch.isfinite(dist.entropy())
    assert ((dist.mean > -1) & (dist.mean < 1)).all()


def test_high_must_exceed_low():
    with pytest.raises(ValueError, match="strictly greater"):
        Beta(col([2.0]), col([2.0]), 1.0, 1.0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", [F32, F64])
def test_cuda(dtype):
    a, b = concentrations(64, 1.0, 3000.0, 17)
    cpu = Beta(col(a, dtype), col(b, dtype), -1.0, 3.0)
    gpu = Beta(col(a, dtype).cuda(), col(b, dtype).cuda(), -1.0, 3.0)
    x = cpu.sample_latent(generator=gen(18))
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == F32 else dict(rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(gpu.log_prob_latent(x.cuda()).cpu(), cpu.log_prob_latent(x), **tol)
    torch.testing.assert_close(gpu.entropy().cpu(), cpu.entropy(), **tol)
    torch.testing.assert_close(
        gpu.kl(Beta(gpu.beta, gpu.alpha)).cpu(), cpu.kl(Beta(cpu.beta, cpu.alpha)), **tol
    )
    xg, action, log_prob = gpu.rsample_latent((1000,), torch.Generator("cuda").manual_seed(0))
    assert xg.is_cuda and ((xg > 0) & (xg < 1)).all() and torch.isfinite(log_prob).all()
