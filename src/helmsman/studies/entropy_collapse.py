"""Entropy collapse: SAC with and without the clamp of the actor's log-std to [-20, 2].

The seed warns that an unconstrained log-std head lets "early training noise" drive
``log sigma -> -inf``: the policy "collapses into a deterministic Dirac delta distribution
before it has sufficiently explored", and recommends the clamp ``log sigma in [-20, 2]``. This
study trains SAC on Pendulum-v1 (10k steps) and on HalfCheetah-v5 and Hopper-v5 (100k steps,
SAC's MuJoCo preset) in four variants, 3 seeds each:

- ``clamp`` or ``no-clamp`` (``log_std_clamp=False``: no bound at all on the log-std);
- with the temperature ``alpha`` learned towards the target entropy ``-dim(A)`` (SAC's
  default), or fixed at ``alpha = 0.001``, which leaves the entropy bonus almost no weight.

It records ``train/log_std_mean`` (mean log-std of the actor on replay states),
``train/entropy`` (``-E[log pi]``, exact Jacobian), ``train/alpha`` and ``eval/return`` over
training. A run that raises, or logs a NaN or inf, is kept as a finding: the report gives the
step it broke at and why.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from helmsman.studies import _report, _suite

NAME = "entropy-collapse"
SMALL_ALPHA = 0.001
VARIANTS: dict[str, dict] = {
    "clamp-learned": dict(log_std_clamp=True),
    "no-clamp-learned": dict(log_std_clamp=False),
    f"clamp-a{SMALL_ALPHA:g}": dict(log_std_clamp=True, alpha=SMALL_ALPHA),
    f"no-clamp-a{SMALL_ALPHA:g}": dict(log_std_clamp=False, alpha=SMALL_ALPHA),
}
WATCHED = ("train/log_std_mean", "train/entropy", "train/actor_loss", "train/critic_loss",
           "eval/return")
PANELS = [
    ("train/log_std_mean", "mean log std"),
    ("train/entropy", "entropy"),
    ("eval/return", "return"),
    ("train/alpha", "alpha"),
]


def _twin_summary(store: Any, sel: list[_suite.Task], label: str) -> str | None:
    """For an unclamped variant: per seed, the step its run first departs from the clamped one."""
    if not label.startswith("no-clamp"):
        return None
    twin = label.removeprefix("no-")
    cells = []
    for t in sel:
        mine, theirs = store.get(t.name), store.get(t.name.replace(slug(label), slug(twin), 1))
        step = first_difference(mine, theirs) if mine and theirs else None
        cells.append("never" if mine and theirs and step is None
                     else (f"step {step:,}" if step is not None else "?"))
    return ", ".join(cells)


def _broke(result: dict) -> str | None:
    """How a run broke: the first non-finite stored step and/or the exception, else ``None``."""
    bad = [int(s) for k in WATCHED for s, v in zip(*_suite.curve(result, k), strict=True)
           if not math.isfinite(v)]
    parts = [f"non-finite metric from step {min(bad):,}"] if bad else []
    if "error" in result:
        last = max((int(s[-1]) for s, _ in result.get("curves", {}).values() if s), default=0)
        parts.append(f"stopped after step {last:,}: {result['error']}")
    return "; ".join(parts) or None


def first_difference(a: dict, b: dict) -> int | None:
    """The first step at which two stored runs' curves differ (at the 5 significant digits the
    results file keeps), else ``None``.

    Without the clamp the computation is the same, float for float, until a log-std leaves
    ``[-20, 2]``; so an unclamped run that matches its clamped twin never needed the clamp.
    A value that one run stored and the other did not (it stopped earlier) counts as different.
    """

    def rows(r: dict) -> dict[tuple[str, int], Any]:
        return {(k, s): v for k, (steps, vals) in r.get("curves", {}).items()
                for s, v in zip(steps, vals, strict=True)}

    ra, rb = rows(a), rows(b)
    return min((step for key, step in ra.keys() | rb.keys()
                if ra.get((key, step)) != rb.get((key, step))), default=None)


ENVS = ("Pendulum-v1", *_suite.LOCOMOTION)
CLAIM = ("An unconstrained log-std head lets \"early training noise\" drive log sigma -> -inf: "
         "the policy \"collapses into a deterministic Dirac delta distribution before it has "
         "sufficiently explored\"; hence the clamp log sigma in [-20, 2].")


def settings(env_id: str, quick: bool) -> dict[str, Any]:
    """The small env's shared SAC settings, or the locomotion envs' 100k steps."""
    if env_id in _suite.LOCOMOTION:
        return _suite.locomotion_settings(quick)
    return _report.sac_settings(quick)


def tasks(envs: tuple[str, ...], seeds: list[int], quick: bool) -> list[_suite.Task]:
    """Every (seed, env, variant) training, seed-major; the clamped run with the learned
    temperature is the claim studies' shared baseline."""

    def make(env_id: str, s: int) -> list[_suite.Task]:
        base = settings(env_id, quick)
        return [_suite.base_sac(env_id, s, base, env_id in _suite.LOCOMOTION, quick)
                if label == "clamp-learned" else _suite.Task(env_id, s, label, "sac", base, extra)
                for label, extra in VARIANTS.items()]

    return _suite.study_tasks(envs, seeds, make)


def variant_tasks(todo: list[_suite.Task], env_id: str, label: str) -> list[_suite.Task]:
    base = "SAC" if label == "clamp-learned" else label
    return [t for t in todo if t.env == env_id and t.label == base]


def slug(label: str) -> str:
    return _suite.slug("SAC" if label == "clamp-learned" else label)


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
    curves = [_suite.plot_curves(store, {label: variant_tasks(todo, env_id, label)
                                         for label in VARIANTS}, PANELS,
                                 study.out / f"curves-{env_id}.png",
                                 title=f"SAC on {env_id}: log-std clamp and temperature",
                                 logy=["train/alpha"])
              for env_id in envs]
    broken = [f"- {t.name}: {why}" for t in todo
              if (r := store.get(t.name)) is not None and (why := _broke(r))]
    sections = [
        ("The claim", CLAIM),
        ("Final values", table + "\n\n" + _suite.progress(todo, store) + " Mean [95% bootstrap "
         "interval] over seeds (NaN/inf values counted apart). Log std, entropy, alpha: the last "
         "logged training window; lowest log std: the lowest stored window mean over training; "
         "return: the last evaluation and the best one. The clamp's floor -20 is a standard "
         "deviation of 2e-9 on [-1, 1]. 'differs from clamped': per seed, the first stored step "
         "at which the unclamped run's curves differ from those of the clamped run with the same "
         "seed and alpha ('never': the clamp did not act in that run)."),
        ("The answer", _suite.answer_section(answer_parts(store, todo, envs), study.out, RULE)),
        ("Training curves", "\n\n".join(_report.image(c, c.stem) for c in curves)),
        ("Runs that broke", "\n".join(broken) or "None."),
        ("Settings", "Pendulum: " + json.dumps(settings("Pendulum-v1", quick))
         + ". Locomotion envs (over SAC's MuJoCo preset): "
         + json.dumps(settings(_suite.LOCOMOTION[0], quick)) + "."),
    ]
    study.write("Entropy collapse: the log-std clamp", sections, measured=__doc__ or "",
                command=_suite.command(NAME, study, envs, ENVS, seeds))
    return table


def lowest(r: dict) -> float | None:
    """The lowest stored window mean of a run's log std (None where it has none finite)."""
    v = _suite.curve(r, "train/log_std_mean")[1]
    return float(np.nanmin(v)) if len(v) and np.isfinite(v).any() else None


def best_return(r: dict) -> float | None:
    return r.get("best_return")


RULE = ("How the verdicts are decided (means over the stored seeds): *collapse without the "
        "clamp* holds where the unclamped runs' lowest log std falls below -20, the clamp's floor "
        "(below it the clamp would have acted; above it the clamp cannot have changed the run), "
        "or where most of them broke; *the clamp acts* where most unclamped runs depart from "
        "their clamped twins (the same seed and temperature) at some stored step.")


def answer_parts(store: Any, todo: list[_suite.Task], envs: tuple[str, ...]) -> list[_suite.Part]:
    """Per env: whether the unclamped log std collapses (learned and fixed temperature) and
    whether the clamp changed any run."""
    parts = []
    for env_id in envs:
        for label, temperature in (("no-clamp-learned", "learned alpha"),
                                   (f"no-clamp-a{SMALL_ALPHA:g}", f"alpha = {SMALL_ALPHA:g}")):
            sel = variant_tasks(todo, env_id, label)
            stored = [r for t in sel if (r := store.get(t.name)) is not None]
            low = _suite.values(store, sel, lowest)
            broke = sum(_broke(r) is not None for r in stored)
            mean = _suite.mean_of(low)
            twin = label.removeprefix("no-")
            pairs = [(r, store.get(t.name.replace(slug(label), slug(twin), 1))) for t in sel
                     if (r := store.get(t.name)) is not None]
            pairs = [(a, b) for a, b in pairs if b is not None]
            departs = sum(first_difference(a, b) is not None for a, b in pairs)
            parts.append(_suite.Part(
                env_id, f"collapse without the clamp ({temperature})",
                f"lowest log std {_suite.ci_cell(low)}; final entropy "
                f"{_suite.ci_cell(_suite.values(store, sel, 'train/entropy'))}; "
                f"{broke} of {len(stored)} broke",
                None if not stored else (mean is not None and mean < -20.0)
                or 2 * broke > len(stored)))
            best = [_suite.ci_cell(_suite.values(store, tasks, best_return))
                    for tasks in (sel, variant_tasks(todo, env_id, twin))]
            parts.append(_suite.Part(
                env_id, f"the clamp acts ({temperature})",
                f"{departs} of {len(pairs)} unclamped runs depart from their clamped twin; best "
                f"return {best[0]} unclamped, {best[1]} clamped",
                None if not pairs else 2 * departs > len(pairs)))
    return parts


def final_table(store: Any, todo: list[_suite.Task], envs: tuple[str, ...]) -> str:
    """The final values per env and variant, mean [interval] over seeds, with the runs that broke
    and where each unclamped run first differs from its clamped twin."""
    rows = []
    for env_id in envs:
        for label in VARIANTS:
            sel = variant_tasks(todo, env_id, label)
            stored = [r for t in sel if (r := store.get(t.name)) is not None]
            rows.append([
                env_id, label, f"{len(stored)} of {len(sel)}",
                _suite.ci_cell(_suite.values(store, sel, "train/log_std_mean")),
                _suite.ci_cell(_suite.values(store, sel, lowest)),
                *(_suite.ci_cell(_suite.values(store, sel, k))
                  for k in ("train/entropy", "train/alpha", "eval/return")),
                _suite.ci_cell(_suite.values(store, sel, lambda r: r.get("best_return"))),
                sum(_broke(r) is not None for r in stored),
                _twin_summary(store, sel, label),
            ])
    headers = ["env", "variant", "seeds", "final log std", "lowest log std", "final entropy",
               "final alpha", "final return", "best return", "broke", "differs from clamped"]
    return _report.markdown_table(headers, rows)
