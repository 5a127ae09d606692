"""Missing Jacobian: SAC with and without the tanh change-of-variables term in log pi.

The seed warns that scoring SAC's squashed actions with the Gaussian ``log p(u)`` alone, without
``- sum_i log(1 - tanh(u_i)^2)``, "falsely incentivizes the policy to push its pre-squashed
distribution to extreme magnitudes (u -> +-inf), causing gradients to saturate and training to
freeze". This study trains SAC (learned temperature, target entropy ``-dim(A)``) with the exact
term (``jacobian="exact"``), with the seed's ``log(1 - tanh(u)^2 + 1e-6)`` (``"epsilon"``) and
without it (``jacobian="none"``, a study-only setting that keeps ``log s`` but drops the tanh
term), on Pendulum-v1 and InvertedPendulum-v5 (10k steps) and on HalfCheetah-v5 and Hopper-v5
(100k steps, SAC's MuJoCo preset), 3 seeds each, and records over training:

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
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from helmsman.algos import sac
from helmsman.studies import _report, _suite

NAME = "missing-jacobian"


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


ENVS = ("Pendulum-v1", "InvertedPendulum-v5", *_suite.LOCOMOTION)
LABELS = {"exact": "SAC", "epsilon": "SAC jacobian-epsilon", "none": "SAC jacobian-none"}
"""Each variant's training label: the exact one is the claim studies' shared baseline."""
VARIANTS = tuple(LABELS)
CLAIM = ("Scoring the squashed actions without the change-of-variables term \"falsely "
         "incentivizes the policy to push its pre-squashed distribution to extreme magnitudes "
         "(u -> +-inf), causing gradients to saturate and training to freeze.\"")


def settings(env_id: str, quick: bool) -> dict[str, Any]:
    """The budget: the small envs' shared SAC settings (:func:`_report.sac_settings`, which
    override each env's preset so InvertedPendulum does not spend its budget on warm-up), the
    locomotion envs' 100k steps over SAC's MuJoCo preset."""
    if env_id in _suite.LOCOMOTION:
        return _suite.locomotion_settings(quick)
    return _report.sac_settings(quick)


def tasks(envs: tuple[str, ...], seeds: list[int], quick: bool) -> list[_suite.Task]:
    """Every (seed, env, variant) training, seed-major."""

    def make(env_id: str, s: int) -> list[_suite.Task]:
        base = settings(env_id, quick)
        probe = _suite.probe_policy
        return [
            _suite.base_sac(env_id, s, base, env_id in _suite.LOCOMOTION, quick),
            _suite.Task(env_id, s, LABELS["epsilon"], "sac", base, {"jacobian": "epsilon"},
                        probe=probe),
            _suite.Task(env_id, s, LABELS["none"], STUDY_SAC, base, {"jacobian": "none"},
                        probe=probe),
        ]

    return _suite.study_tasks(envs, seeds, make)


def run(out: Path, quick: bool = False, seed: int = 0, envs: tuple[str, ...] = (), jobs: int = 1,
        report_only: bool = False, hours: float | None = None, seeds: int | None = None) -> str:
    """Train every (env, variant, seed) not yet stored, write ``out/report.md`` and plots from
    ``out/results.json``, return the table."""
    study = _report.StudyRun(NAME, Path(out), quick, seed)
    envs = tuple(envs) or (("Pendulum-v1",) if quick else ENVS)
    seed_list = list(range(seed, seed + (seeds or (1 if quick else _suite.SEEDS))))
    todo = tasks(envs, seed_list, quick)
    store = _suite.run_tasks(study.out, todo, jobs, _suite.deadline_of(hours), report_only)
    table = final_table(store, todo, envs)
    figures = [
        _suite.plot_curves(store, {v: [t for t in todo if t.env == env_id and t.label == LABELS[v]]
                                   for v in VARIANTS}, PANELS,
                           study.out / f"curves-{env_id}.png",
                           title=f"SAC on {env_id}: exact Jacobian, the seed's epsilon, none",
                           logy=["train/alpha"])
        for env_id in envs
    ]
    failures = [f"- {t.name}: {r['error']}" for t in todo
                if (r := store.get(t.name)) is not None and "error" in r]
    sections = [
        ("The claim", CLAIM),
        ("Final values", table + "\n\n" + _suite.progress(todo, store) + " Mean [95% bootstrap "
         "interval] over seeds. Return: the last evaluation and the best one; |u| and "
         "saturation: the last logged training window (replay states); entropies and da/du: the "
         "final policy probed after training (see above). Entropy in nats on the normalized "
         "action space [-1, 1]^A, where the target entropy is -A. 'frozen': the seeds whose "
         "best return over the last 30% of training beats the best before by less than 2% "
         "while their final mean da/du is below 0.05, short of the exact run of the same seed "
         "(a best return more than 10% below its best; one that stalled at the exact run's "
         "return has converged)."),
        ("The answer", _suite.answer_section(answer_parts(store, todo, envs), study.out, RULE)),
        ("Training curves", "\n\n".join(_report.image(f, f.stem) for f in figures)),
        ("Runs that failed", "\n".join(failures) or "None."),
        ("Settings", "Small envs: " + json.dumps(settings("Pendulum-v1", quick))
         + ". Locomotion envs (over SAC's MuJoCo preset): "
         + json.dumps(settings(_suite.LOCOMOTION[0], quick)) + "."),
    ]
    study.write("Missing Jacobian: SAC with and without the tanh correction", sections,
                measured=__doc__ or "", command=_suite.command(NAME, study, envs, ENVS, seeds))
    return table


def frozen(result: dict, exact: dict | None = None) -> bool:
    """A run whose learning stalled while its actor's gradient is saturated: its best evaluation
    over the last 30% of training improves on the best before by less than 2% of the latter's
    magnitude (or not at all), and its final policy's mean ``da/du`` is below 0.05. With
    ``exact`` (the exact-Jacobian run of the same env and seed), it must also have stalled short
    of it, its best return more than 10% of the exact run's below it: a run that stopped
    improving because it had solved the task (Pendulum, at the exact run's return) is converged,
    not frozen."""
    steps, returns = _suite.curve(result, "eval/return")
    dadu = result.get("probe", {}).get("dadu")
    late = steps > 0.7 * steps[-1] if len(steps) else steps
    if dadu is None or not late.any() or late.all() or not np.isfinite(returns).all():
        return False
    before, after = float(returns[~late].max()), float(returns[late].max())
    if exact is not None and exact.get("best_return") is not None:
        best, reference = float(np.nanmax(returns)), float(exact["best_return"])
        if best >= reference - 0.1 * abs(reference):
            return False
    return after - before < 0.02 * abs(before) and float(dadu) < 0.05


def twin(store: Any, task: _suite.Task) -> dict | None:
    """The stored exact-Jacobian run of ``task``'s env and seed (None where absent)."""
    return store.get(dataclasses.replace(task, label=LABELS["exact"]).name)


def probed(key: str) -> Callable[[dict], Any]:
    """The stored probe's value of ``key`` (None where absent)."""
    return lambda r: r.get("probe", {}).get(key)


def final_table(store: Any, todo: list[_suite.Task], envs: tuple[str, ...]) -> str:
    """The final values per env and variant, mean [interval] over seeds: returns, the last
    training window's ``|u|`` and saturation, the probe of the final policy, frozen seeds."""
    rows = []
    for env_id in envs:
        for variant in VARIANTS:
            sel = [t for t in todo if t.env == env_id and t.label == LABELS[variant]]
            stored = [r for t in sel if (r := store.get(t.name)) is not None]
            rows.append([
                env_id, variant, f"{len(stored)} of {len(sel)}",
                _suite.ci_cell(_suite.values(store, sel, "eval/return")),
                _suite.ci_cell(_suite.values(store, sel, lambda r: r.get("best_return"))),
                *(_suite.ci_cell(_suite.values(store, sel, k))
                  for k in ("train/u_abs_mean", "train/saturation")),
                *(_suite.ci_cell(_suite.values(store, sel, probed(k)))
                  for k in ("entropy_scored", "entropy_exact", "dadu")),
                sum(frozen(r, twin(store, t)) for t in sel
                    if (r := store.get(t.name)) is not None and "error" not in r),
                sum("error" in r for r in stored),
            ])
    headers = ["env", "jacobian", "seeds", "final return", "best return", "mean |u|", "saturation",
               "entropy (scored)", "entropy (exact)", "mean da/du", "frozen", "failed"]
    return _report.markdown_table(headers, rows)


RULE = ("How the verdicts are decided, from the table above (the means over the stored seeds): "
        "*u pushed to extremes* holds where the mean |u| without the term is at least 3 (where "
        "tanh is within 0.5% of its bound) and at least 3 times the exact run's; *gradients "
        "saturate* where the final policy's mean da/du without the term is below 0.05; "
        "*training freezes* where most of the stored seeds without the term are 'frozen' (stalled "
        "with a saturated gradient, short of the exact run of the same seed).")


def answer_parts(store: Any, todo: list[_suite.Task], envs: tuple[str, ...]) -> list[_suite.Part]:
    """The claim's three parts on each env, from the runs without the term beside the exact ones."""
    parts = []
    for env_id in envs:
        sel = {v: [t for t in todo if t.env == env_id and t.label == LABELS[v]] for v in VARIANTS}

        def pair(key: str | Callable[[dict], Any], sel: dict = sel) -> tuple[list, list]:
            return (_suite.values(store, sel["none"], key),
                    _suite.values(store, sel["exact"], key))

        u_none, u_exact = pair("train/u_abs_mean")
        mu_none, mu_exact = _suite.mean_of(u_none), _suite.mean_of(u_exact)
        parts.append(_suite.Part(
            env_id, "u pushed to extremes",
            f"mean |u| {_suite.ci_cell(u_none)} without, {_suite.ci_cell(u_exact)} exact",
            None if mu_none is None or mu_exact is None
            else mu_none >= 3.0 and mu_none >= 3.0 * mu_exact))
        d_none, d_exact = pair(probed("dadu"))
        md_none = _suite.mean_of(d_none)
        parts.append(_suite.Part(
            env_id, "gradients saturate",
            f"mean da/du {_suite.ci_cell(d_none)} without, {_suite.ci_cell(d_exact)} exact",
            None if md_none is None else md_none < 0.05))
        stored = [(r, twin(store, t)) for t in sel["none"]
                  if (r := store.get(t.name)) and "error" not in r]
        k = sum(frozen(r, exact) for r, exact in stored)
        r_none, r_exact = pair("eval/return")
        parts.append(_suite.Part(
            env_id, "training freezes",
            f"frozen on {k} of {len(stored)} seeds; final return {_suite.ci_cell(r_none)} "
            f"without, {_suite.ci_cell(r_exact)} exact",
            None if not stored else 2 * k > len(stored)))
    return parts
