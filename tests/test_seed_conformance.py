"""The seed article's numbers, reproduced through helmsman's public API."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from helmsman.core.distributions import DiagGaussian, SquashedGaussian
from helmsman.core.reference import SEED_STATE, ReferencePolicy, run_seed_demo
from helmsman.tools.demo import cross_check, seed_output_lines, worked_example

F64 = torch.float64

SEED_LINES = [
    "Continuous Policy Outputs:",
    "Stochastic Action:   [-1.0112, 1.6313]",
    "Corrected Log Prob:  -2.6451",
    "Deterministic Mode:  [-0.1327, -0.0439]",
]


def half_ulp(printed: str) -> float:
    """Half a unit in the last printed digit of a decimal literal."""
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    return 0.5 * 10.0**-decimals


def approx_printed(printed: str, extra: float = 0.0):
    return pytest.approx(float(printed), abs=half_ulp(printed) + extra + 1e-12)


# ---------------------------------------------------------------------------------------------
# The worked example: mu = 2.0, sigma = 0.5, bounds [-1, 1], u = 2.5 (float64)
# ---------------------------------------------------------------------------------------------

MU = torch.tensor([2.0], dtype=F64)
LOG_STD = torch.log(torch.tensor([0.5], dtype=F64))
U = torch.tensor([2.5], dtype=F64)


def test_worked_example_gaussian():
    gauss = DiagGaussian(MU, LOG_STD)
    log_p = float(gauss.log_prob(U))
    assert log_p == approx_printed("-0.725791")
    assert math.exp(log_p) == approx_printed("0.483941")
    d_mu, d_log_std = gauss.score(U)
    assert float(d_mu[0]) == approx_printed("2.0")
    assert float(d_log_std[0]) == approx_printed("0.0")
    # The score here is exact: z = 1, so (x - mu) / sigma^2 = 2 and z^2 - 1 = 0.
    assert float(d_mu[0]) == pytest.approx(2.0, abs=1e-12)
    assert float(d_log_std[0]) == pytest.approx(0.0, abs=1e-12)


def test_worked_example_tanh():
    dist = SquashedGaussian(MU, LOG_STD, -1.0, 1.0)
    t = float(dist.squash(U)[0])  # bounds [-1, 1]: squash is tanh
    assert t == approx_printed("0.986614")
    assert 1.0 - t * t == approx_printed("0.026592")
    assert t == pytest.approx(math.tanh(2.5), abs=1e-15)


def test_worked_example_epsilon_jacobian():
    dist = SquashedGaussian(MU, LOG_STD, -1.0, 1.0, jacobian="epsilon")
    log_det = float(dist.log_abs_det_jacobian(U).sum())
    log_pi = float(dist.log_prob_latent(U))
    assert log_det == approx_printed("-3.627099")
    # The seed prints log pi = 2.901308: the difference of its rounded terms,
    # -0.725791 - (-3.627099) = 2.901308. Unrounded it is 2.9013074, which is 6e-7 away,
    # more than half a unit in the last printed digit; hence the extra 1.5e-6.
    assert log_pi == approx_printed("2.901308", extra=1.5e-6)
    assert log_pi == pytest.approx(2.9013074, abs=5e-8)
    assert math.exp(log_pi) == approx_printed("18.1979")


def test_worked_example_exact_jacobian():
    dist = SquashedGaussian(MU, LOG_STD, -1.0, 1.0, jacobian="exact")
    log_det = float(dist.log_abs_det_jacobian(U).sum())
    log_pi = float(dist.log_prob_latent(U))
    assert log_det == approx_printed("-3.627136")
    assert log_pi == approx_printed("2.901345")
    assert math.exp(log_pi) == approx_printed("18.1986")


def test_worked_example_helper_agrees():
    w = worked_example()
    expected = {
        "log_p_u": ("-0.725791", 0.0),
        "p_u": ("0.483941", 0.0),
        "score_mu": ("2.0", 0.0),
        "score_log_std": ("0.0", 0.0),
        "tanh_u": ("0.986614", 0.0),
        "one_minus_tanh2": ("0.026592", 0.0),
        "log_det_epsilon": ("-3.627099", 0.0),
        "log_pi_epsilon": ("2.901308", 1.5e-6),
        "pi_epsilon": ("18.1979", 0.0),
        "log_det_exact": ("-3.627136", 0.0),
        "log_pi_exact": ("2.901345", 0.0),
        "pi_exact": ("18.1986", 0.0),
    }
    for key, (printed, extra) in expected.items():
        assert w[key] == approx_printed(printed, extra), key


# ---------------------------------------------------------------------------------------------
# The demo
# ---------------------------------------------------------------------------------------------


def test_seed_output_lines_exact():
    assert seed_output_lines() == SEED_LINES


def test_cross_check():
    check = cross_check()
    assert check["max_abs_diff_vs_reference"] < 1e-12
    diff = abs(check["log_prob_exact"] - check["log_prob_epsilon"])
    assert 0.0 < diff < 1e-3
    # The recomputed numbers print as the seed does.
    assert f"{check['action_0']:.4f}, {check['action_1']:.4f}" == "-1.0112, 1.6313"
    assert f"{check['log_prob_epsilon']:.4f}" == "-2.6451"
    assert f"{check['det_0']:.4f}, {check['det_1']:.4f}" == "-0.1327, -0.0439"
    # Scoring the action from outside (through atanh) gives the exact latent's value.
    assert check["log_prob_from_action"] == pytest.approx(check["log_prob_exact"], abs=1e-9)


def test_reference_matches_distributions_independently():
    stochastic, deterministic = run_seed_demo()
    mean = torch.as_tensor(stochastic.mu)
    log_std = torch.as_tensor(stochastic.log_std)
    dist = SquashedGaussian(mean, log_std, -2.0, 2.0, jacobian="epsilon")
    u = torch.as_tensor(stochastic.u)
    assert float(DiagGaussian(mean, log_std).log_prob(u)) == pytest.approx(
        stochastic.gaussian_log_prob, abs=1e-12
    )
    assert float(dist.log_abs_det_jacobian(u).sum()) == pytest.approx(
        stochastic.log_det_jacobian, abs=1e-12
    )
    np.testing.assert_allclose(dist.mode.numpy(), deterministic.action, atol=1e-12)
    assert deterministic.gaussian_log_prob == pytest.approx(
        float(DiagGaussian(mean, log_std).log_prob(mean)), abs=1e-12
    )


def _run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "helmsman.tools.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_cli_demo():
    proc = _run_cli("demo")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[:4] == SEED_LINES
    assert "Verification passed" in proc.stdout
    assert "Traceback" not in proc.stderr


def test_cli_demo_rejects_arguments():
    proc = _run_cli("demo", "extra-arg")
    assert proc.returncode != 0
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1, proc.stderr
    assert "error" in err[0].lower()
    assert "extra-arg" in err[0]
    assert "Traceback" not in proc.stderr
    assert "Continuous Policy Outputs" not in proc.stdout


# ---------------------------------------------------------------------------------------------
# The reference leaves NumPy's global random state alone
# ---------------------------------------------------------------------------------------------


def _global_state_equal(a, b) -> bool:
    return a[0] == b[0] and np.array_equal(a[1], b[1]) and tuple(a[2:]) == tuple(b[2:])


def test_reference_does_not_touch_global_numpy_random_state():
    np.random.seed(12345)
    np.random.randn(3)  # a non-trivial position in the stream
    before = np.random.get_state()
    policy = ReferencePolicy(seed=42)
    policy.sample(SEED_STATE)
    policy.sample(SEED_STATE, deterministic=True)
    run_seed_demo()
    seed_output_lines()
    after = np.random.get_state()
    assert _global_state_equal(before, after)
    # And the global stream continues where it was.
    expected_next = np.random.RandomState()
    expected_next.set_state(before)
    assert np.array_equal(np.random.randn(4), expected_next.randn(4))


def test_reference_is_reproducible():
    a = ReferencePolicy(seed=42).sample(SEED_STATE)
    np.random.seed(0)
    b = ReferencePolicy(seed=42).sample(SEED_STATE)
    np.testing.assert_array_equal(a.u, b.u)
    assert a.log_prob == b.log_prob
