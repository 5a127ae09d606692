"""Entropy collapse: SAC with and without the clamp of the actor's log-std to [-20, 2].

The seed warns that an unconstrained log-std head lets "early training noise" drive
``log sigma -> -inf``: the policy "collapses into a deterministic Dirac delta distribution
before it has sufficiently explored", and recommends the clamp ``log sigma in [-20, 2]``. This
study trains SAC on Pendulum-v1 in four variants, over several seeds:

- ``clamp`` or ``no-clamp`` (``log_std_clamp=False``: no bound at all on the log-std);
- with the temperature ``alpha`` learned towards the target entropy ``-dim(A)`` (SAC's
  default), or fixed at ``alpha = 0.001``, which leaves the entropy bonus almost no weight.

It records ``train/log_std_mean`` (mean log-std of the actor on replay states),
``train/entropy`` (``-E[log pi]``, exact Jacobian), ``train/alpha`` and ``eval/return`` over
training. A run that raises, or logs a NaN or inf, is kept as a finding: the report gives the
step it broke at and why.
"""

from __future__ import annotations

import math
from pathlib import Path

from helmsman.studies import _report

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


def _twin_summary(
    label: str, sel: list[_report.RunOutcome], outcomes: list[_report.RunOutcome]
) -> str | None:
    """For an unclamped variant: per seed, the step its run first departs from the clamped one."""
    if not label.startswith("no-clamp"):
        return None
    twin = label.removeprefix("no-")
    cells = []
    for o in sel:
        match = [t for t in outcomes if t.label == twin and t.seed == o.seed]
        step = first_difference(o, match[0]) if match else None
        cells.append(
            "never" if match and step is None else (f"step {step:,}" if step is not None else "?")
        )
    return ", ".join(cells)


def _broke(o: _report.RunOutcome) -> str | None:
    """How a run broke: the first non-finite logged step and/or the exception, else ``None``."""
    step = o.first_non_finite(WATCHED)
    parts = [f"non-finite metric from step {step:,}"] if step is not None else []
    if o.error is not None:
        last = max((s for pairs in o.metrics.values() for s, _ in pairs), default=0)
        parts.append(f"stopped after step {last:,}: {o.error}")
    return "; ".join(parts) or None


def first_difference(a: _report.RunOutcome, b: _report.RunOutcome) -> int | None:
    """The first step at which two runs logged different values (timings aside), else ``None``.

    Without the clamp the computation is the same, float for float, until a log-std leaves
    ``[-20, 2]``; so an unclamped run that matches its clamped twin never needed the clamp.
    A value that one run logged and the other did not (it stopped earlier) counts as different.
    """

    def rows(o: _report.RunOutcome) -> dict[tuple[str, int], float]:
        return {
            (k, s): v
            for k, pairs in o.metrics.items()
            if not k.startswith("time/")
            for s, v in pairs
        }

    ra, rb = rows(a), rows(b)

    def same(x: float | None, y: float | None) -> bool:
        return x is not None and y is not None and (x == y or (math.isnan(x) and math.isnan(y)))

    return min(
        (
            step
            for key, step in ra.keys() | rb.keys()
            if not same(ra.get((key, step)), rb.get((key, step)))
        ),
        default=None,
    )


def run(out: Path, quick: bool = False, seed: int = 0) -> str:
    """Train every (variant, seed), write ``out/report.md`` and plots, return the table."""
    study = _report.StudyRun(NAME, Path(out), quick, seed)
    env_id = "Pendulum-v1"
    n_seeds = 1 if quick else 3
    settings = _report.sac_settings(quick)
    outcomes = [
        _report.train_run(study.out, "sac", label, env_id, s, settings, **overrides)
        for label, overrides in VARIANTS.items()
        for s in range(seed, seed + n_seeds)
    ]
    table = final_table(outcomes)
    curves = _report.plot_runs(
        outcomes, PANELS, study.out / "curves.png", ncols=2,
        title=f"SAC on {env_id}: log-std clamp and temperature",
        dashed=[label for label in VARIANTS if label.startswith("no-clamp")], logy=["train/alpha"],
    )
    broken = [f"- {o.label} seed {o.seed}: {_broke(o)}" for o in outcomes if _broke(o)]
    sections = [
        ("Final values", table + "\n\nMean \u00b1 std over seeds (NaN/inf values left out, with "
         "the count of those kept). Log std, entropy, alpha: the last logged training window; "
         "lowest log std: the lowest window mean over training; return: the last evaluation "
         "and the best one. The clamp's floor -20 is a standard deviation of 2e-9 on [-1, 1]. "
         "'differs from clamped': per seed, the first logged step at which the unclamped run's "
         "metrics differ from those of the clamped run with the same seed and alpha ('never': "
         "the clamp did not act in that run)."),
        ("Training curves", _report.image(curves, "training curves")),
        ("Runs that broke", "\n".join(broken) or "None."),
        _report.settings_section(settings, "Pendulum's preset"),
    ]
    study.write("Entropy collapse: the log-std clamp", sections, measured=__doc__ or "")
    return table


def final_table(outcomes: list[_report.RunOutcome]) -> str:
    """The final values per variant, mean +- std over seeds, with the runs that broke and where
    each unclamped run first differs from its clamped twin."""
    rows = []
    for label in VARIANTS:
        sel = [o for o in outcomes if o.label == label]
        log_std = [o.curve("train/log_std_mean")[1] for o in sel]
        rows.append([
            label, len(sel),
            _report.mean_std([o.last("train/log_std_mean") for o in sel]),
            _report.mean_std([float(v.min()) if len(v) else None for v in log_std]),
            *(_report.mean_std([o.last(k) for o in sel])
              for k in ("train/entropy", "train/alpha", "eval/return")),
            _report.mean_std([o.best("eval/return") for o in sel]),
            sum(_broke(o) is not None for o in sel),
            _twin_summary(label, sel, outcomes),
        ])
    headers = ["variant", "seeds", "final log std", "lowest log std", "final entropy",
               "final alpha", "final return", "best return", "broke", "differs from clamped"]
    return _report.markdown_table(headers, rows)
