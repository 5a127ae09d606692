"""Missing Jacobian: SAC with and without the tanh change-of-variables term in log pi.

The seed warns that scoring SAC's squashed actions with the Gaussian ``log p(u)`` alone, without
``- sum_i log(1 - tanh(u_i)^2)``, "falsely incentivizes the policy to push its pre-squashed
distribution to extreme magnitudes (u -> +-inf), causing gradients to saturate and training to
freeze". This study trains SAC (learned temperature, target entropy ``-dim(A)``) with the exact
term (``jacobian="exact"``) and without it (``jacobian="none"``, a study-only setting that keeps
``log s`` but drops the tanh term), on Pendulum-v1 and, in full mode, InvertedPendulum-v5, over
several seeds, and records over training:

- ``eval/return``: deterministic evaluation return;
- ``train/u_abs_mean``: mean ``|u|`` of the pre-tanh samples on replay states;
- ``train/saturation``: share of action components within 1% of the range from a bound;
- ``train/entropy``: ``-E[log pi]`` as the run computes it, i.e. *with its own* Jacobian term:
  for ``jacobian="none"`` this is the (wrong) entropy the agent optimizes, not the entropy of
  the actions it takes;
- ``train/log_std_mean`` and ``train/alpha``.

After training, the final policy is probed on the states of one stochastic episode: the exact
entropy of its squashed actions (Monte Carlo, 256 draws per state), the entropy as the run
scored it, and the mean ``da/du = 1 - tanh(u)^2``, the factor by which the critic's gradient
reaches ``u`` (near 0 means the actor's gradient is saturated).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from helmsman.algos import sac
from helmsman.core.distributions import SquashedGaussian
from helmsman.studies import _report
from helmsman.training.envs import make_env

NAME = "missing-jacobian"
VARIANTS = ("exact", "none")


@dataclasses.dataclass(frozen=True)
class StudySACConfig(sac.SACConfig):
    """SAC with a third, study-only Jacobian setting: ``"none"`` drops the tanh term (not a flag of
    ``helmsman train sac``, whose config refuses it)."""

    jacobian: Literal["exact", "epsilon", "none"] = "exact"  # type: ignore[assignment]  # wider
    """How log(1 - tanh(u)^2) is computed: exact, the seed's +1e-6, or left out (this study)."""


STUDY_SAC = dataclasses.replace(sac.SPEC, config=StudySACConfig)
PANELS = [
    ("eval/return", "return"),
    ("train/u_abs_mean", "mean |u|"),
    ("train/saturation", "share saturated"),
    ("train/entropy", "entropy (as scored)"),
    ("train/log_std_mean", "mean log std"),
    ("train/alpha", "alpha"),
]


def probe_policy(
    policy: Any, env_id: str, seed: int, n_states: int = 200, n_samples: int = 256
) -> dict[str, float]:
    """Exact and as-scored entropy, ``|u|`` and ``da/du`` of a SAC actor on visited states.

    The states are those of the stochastic policy from ``env.reset(seed=seed)`` on (resetting
    when an episode ends) until ``n_states`` are collected.
    """
    env = make_env(env_id)
    obs_list: list[np.ndarray] = []
    try:
        obs, _ = env.reset(seed=seed)
        while len(obs_list) < n_states:
            obs_list.append(obs)
            obs, _, terminated, truncated, _ = env.step(policy.act(obs, deterministic=False))
            if terminated or truncated:
                obs, _ = env.reset()
    finally:
        env.close()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        obs_t = torch.as_tensor(
            np.asarray(obs_list), dtype=torch.float32, device=policy.action_loc.device
        )
        scored = policy.dist(obs_t)  # the run's own log pi, Jacobian term as it was trained
        exact = SquashedGaussian(scored.base.mean, scored.base.log_std, -1.0, 1.0, "exact",
                                 policy.log_std_min, policy.log_std_max)
        u = scored.base.rsample((n_samples,), gen)  # [n_samples, n_states, A]
        return {
            "entropy_exact": float(-exact.log_prob_latent(u).mean()),
            "entropy_scored": float(-scored.log_prob_latent(u).mean()),
            "u_abs": float(u.abs().mean()),
            "dadu": float((1.0 - torch.tanh(u).square()).mean()),
        }


def run(out: Path, quick: bool = False, seed: int = 0) -> str:
    """Train every (env, variant, seed), write ``out/report.md`` and plots, return the table."""
    study = _report.StudyRun(NAME, Path(out), quick, seed)
    envs = ("Pendulum-v1",) if quick else ("Pendulum-v1", "InvertedPendulum-v5")
    n_seeds = {"Pendulum-v1": 1 if quick else 3, "InvertedPendulum-v5": 2}
    # The settings override each env's preset (so InvertedPendulum's MuJoCo preset does not
    # spend the whole budget on its 10k random warm-up steps).
    settings = _report.sac_settings(quick)
    outcomes: list[_report.RunOutcome] = []
    probes: dict[tuple[str, str, int], dict[str, float]] = {}  # by (env, variant, seed)
    for env_id in envs:
        for variant in VARIANTS:
            for s in range(seed, seed + n_seeds[env_id]):
                o = _report.train_run(study.out, STUDY_SAC, variant, env_id, s, settings,
                                      jacobian=variant)
                outcomes.append(o)
                if o.policy is not None:
                    probes[env_id, variant, s] = probe_policy(o.policy, env_id, 10_000 + s)
    table = final_table(outcomes, probes, envs)
    figures = [
        _report.plot_runs([o for o in outcomes if o.env == env_id], PANELS,
                          study.out / f"curves-{env_id}.png",
                          title=f"SAC on {env_id}: exact Jacobian vs none", logy=["train/alpha"])
        for env_id in envs
    ]
    failures = [f"- {o.label} {o.env} seed {o.seed}: {o.error}" for o in outcomes if o.error]
    sections = [
        ("Final values", table + "\n\nMean \u00b1 std over seeds. Return: the last evaluation and "
         "the best one; |u| and saturation: the last logged training window (replay states); "
         "entropies and da/du: the final policy probed after training (see above). Entropy in "
         "nats on the normalized action space [-1, 1]^A, where the target entropy is -A."),
        ("Training curves", "\n\n".join(_report.image(f, f.stem) for f in figures)),
        ("Runs that failed", "\n".join(failures) or "None."),
        _report.settings_section(settings, "each env's own preset"),
    ]
    study.write("Missing Jacobian: SAC with and without the tanh correction", sections,
                measured=__doc__ or "")
    return table


def final_table(outcomes: list[_report.RunOutcome], probes: dict[tuple[str, str, int], dict],
                envs: tuple[str, ...]) -> str:
    """The final values per env and variant, mean +- std over seeds: returns, the last training
    window's ``|u|`` and saturation, and the probe of the final policy."""
    rows = []
    for env_id in envs:
        for variant in VARIANTS:
            sel = [o for o in outcomes if o.env == env_id and o.label == variant]
            probe = [probes.get((o.env, o.label, o.seed), {}) for o in sel]
            rows.append([
                env_id, variant, len(sel),
                _report.mean_std([o.last("eval/return") for o in sel]),
                _report.mean_std([o.best("eval/return") for o in sel]),
                *(_report.mean_std([o.last(k) for o in sel])
                  for k in ("train/u_abs_mean", "train/saturation")),
                *(_report.mean_std([p.get(k) for p in probe])
                  for k in ("entropy_scored", "entropy_exact", "dadu")),
                sum(o.error is not None for o in sel),
            ])
    headers = ["env", "jacobian", "seeds", "final return", "best return", "mean |u|", "saturation",
               "entropy (scored)", "entropy (exact)", "mean da/du", "failed"]
    return _report.markdown_table(headers, rows)
