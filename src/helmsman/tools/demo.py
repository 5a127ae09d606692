"""``helmsman demo``: the seed article's demo, reproduced and then cross-checked.

The first block is the seed's expected output, printed from the float64 NumPy reference
(:mod:`helmsman.core.reference`). The second recomputes the same quantities with
:class:`helmsman.core.distributions.SquashedGaussian` from the reference's mean, log-std and latent
sample, with the seed's epsilon Jacobian and with the exact one. The third is the seed's worked
example (mu = 2, sigma = 0.5, a_max = 1, u = 2.5) through the public API.
"""

from __future__ import annotations

import math

import torch

from helmsman.core.distributions import DiagGaussian, SquashedGaussian
from helmsman.core.reference import run_seed_demo


def seed_output_lines() -> list[str]:
    """The seed's printed output, exactly, from the reference policy."""
    stochastic, deterministic = run_seed_demo()
    a, d = stochastic.action, deterministic.action
    return [
        "Continuous Policy Outputs:",
        f"Stochastic Action:   [{a[0]:.4f}, {a[1]:.4f}]",
        f"Corrected Log Prob:  {stochastic.log_prob:.4f}",
        f"Deterministic Mode:  [{d[0]:.4f}, {d[1]:.4f}]",
    ]


def cross_check() -> dict[str, float]:
    """The demo's numbers recomputed by ``SquashedGaussian`` (float64)."""
    stochastic, deterministic = run_seed_demo()
    mean = torch.as_tensor(stochastic.mu)
    log_std = torch.as_tensor(stochastic.log_std)
    u = torch.as_tensor(stochastic.u)
    eps_dist = SquashedGaussian(mean, log_std, -2.0, 2.0, jacobian="epsilon")
    exact_dist = SquashedGaussian(mean, log_std, -2.0, 2.0, jacobian="exact")
    action = eps_dist.squash(u)
    mode = eps_dist.mode
    return {
        "action_0": float(action[0]),
        "action_1": float(action[1]),
        "log_prob_epsilon": float(eps_dist.log_prob_latent(u)),
        "log_prob_exact": float(exact_dist.log_prob_latent(u)),
        "log_prob_from_action": float(exact_dist.log_prob(action)),
        "det_0": float(mode[0]),
        "det_1": float(mode[1]),
        "max_abs_diff_vs_reference": max(
            abs(float(action[0]) - stochastic.action[0]),
            abs(float(action[1]) - stochastic.action[1]),
            abs(float(eps_dist.log_prob_latent(u)) - stochastic.log_prob),
            abs(float(mode[0]) - deterministic.action[0]),
            abs(float(mode[1]) - deterministic.action[1]),
        ),
    }


def worked_example() -> dict[str, float]:
    """The seed's worked example through the public API (float64)."""
    mu = torch.tensor([2.0], dtype=torch.float64)
    log_std = torch.log(torch.tensor([0.5], dtype=torch.float64))
    u = torch.tensor([2.5], dtype=torch.float64)
    gauss = DiagGaussian(mu, log_std)
    d_mu, d_log_std = gauss.score(u)
    out = {
        "log_p_u": float(gauss.log_prob(u)),
        "p_u": math.exp(float(gauss.log_prob(u))),
        "score_mu": float(d_mu[0]),
        "score_log_std": float(d_log_std[0]),
        "tanh_u": float(torch.tanh(u)[0]),
        "one_minus_tanh2": float(1.0 - torch.tanh(u)[0] ** 2),
    }
    for mode in ("epsilon", "exact"):
        dist = SquashedGaussian(mu, log_std, -1.0, 1.0, jacobian=mode)
        out[f"log_det_{mode}"] = float(dist.log_abs_det_jacobian(u).sum())
        out[f"log_pi_{mode}"] = float(dist.log_prob_latent(u))
        out[f"pi_{mode}"] = math.exp(out[f"log_pi_{mode}"])
    return out


def run_demo() -> str:
    """Everything ``helmsman demo`` prints, as one string."""
    lines = seed_output_lines()
    check = cross_check()
    lines += [
        "Verification passed: Continuous policy correctly enforces bounds and Jacobian "
        "corrections.",
        "",
        "Recomputed by helmsman.core.distributions.SquashedGaussian (float64):",
        f"Stochastic Action:   [{check['action_0']:.4f}, {check['action_1']:.4f}]",
        f"Corrected Log Prob:  {check['log_prob_epsilon']:.4f}  "
        "(jacobian='epsilon', the seed's delta = 1e-6)",
        f"                     {check['log_prob_exact']:.4f}  (jacobian='exact')",
        f"Deterministic Mode:  [{check['det_0']:.4f}, {check['det_1']:.4f}]",
        f"Largest difference from the reference: {check['max_abs_diff_vs_reference']:.1e}",
        "",
    ]
    w = worked_example()
    lines += [
        "Worked example (mu = 2.0, sigma = 0.5, a_max = 1.0, u = 2.5):",
        f"  log p(u) = {w['log_p_u']:.6f}   p(u) = {w['p_u']:.6f}",
        f"  d log p / d mu = {w['score_mu']:.4f}   "
        f"d log p / d log sigma = {w['score_log_std']:.4f}",
        f"  tanh(u) = {w['tanh_u']:.6f}   1 - tanh^2(u) = {w['one_minus_tanh2']:.6f}",
        f"  seed (delta = 1e-6): log|J| = {w['log_det_epsilon']:.6f}   "
        f"log pi = {w['log_pi_epsilon']:.6f}   pi = {w['pi_epsilon']:.4f}",
        "  (the seed prints log pi = 2.901308, the difference of its rounded terms; "
        "unrounded it is 2.9013074)",
        f"  exact:               log|J| = {w['log_det_exact']:.6f}   "
        f"log pi = {w['log_pi_exact']:.6f}   pi = {w['pi_exact']:.4f}",
    ]
    return "\n".join(lines)
