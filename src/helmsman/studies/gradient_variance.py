"""Gradient variance: score-function versus pathwise estimates of the policy gradient.

The seed says that with a differentiable critic the pathwise (reparameterization) gradient
"slashes gradient variance by orders of magnitude" compared with the score function. This
study measures it on objectives ``Q(a)`` whose expectation under the policy
``a ~ N(mu, diag(sigma^2))`` has a closed form, so the true gradient
``g = d/d(mu, log sigma) E[Q(a)]`` (``2A`` numbers) is known exactly:

- ``quadratic``: ``Q(a) = -(a - a*)^T H (a - a*) + c`` with a random SPD ``H`` (eigenvalues in
  ``[0.5, 2]``), ``a* ~ U(-1, 1)^A`` and ``c = 0``;
  ``E[Q] = -(mu - a*)^T H (mu - a*) - sum_i H_ii sigma_i^2 + c``.
- ``sines k``: ``Q(a) = sum_i sin(k a_i + phi_i)``, ``phi_i ~ U(0, 2 pi)``;
  ``E[Q] = sum_i exp(-k^2 sigma_i^2 / 2) sin(k mu_i + phi_i)``. ``k = 1`` is smooth on the
  policy's scale, ``k = 4`` wiggles within it (``k sigma = 2``).

The same estimators are measured on real training too: at snapshots of SAC on HalfCheetah-v5 and
Hopper-v5 (early, middle and late), the gradient of ``E_s E_a[Q(s, a)]`` with respect to every
actor parameter, with SAC's own critics as Q (:mod:`helmsman.studies.real_gradients`).

On the synthetic objectives, the policy has ``mu ~ U(-0.5, 0.5)^A`` and ``sigma = 0.5`` in every
dimension. From a batch
of ``B`` actions, four estimators of ``g``:

- ``score``: ``mean_b Q(a_b) grad log pi(a_b)`` (REINFORCE without a baseline);
- ``score-loo``: ``mean_b (Q(a_b) - mean_{j != b} Q(a_j)) grad log pi(a_b)``, the leave-one-out
  baseline: it is independent of ``a_b``, so the estimator stays unbiased (needs ``B >= 2``);
- ``score-oracle``: the exact ``E[Q]`` as a constant baseline, what a perfect state-value
  function would offer (unbiased, not available in practice);
- ``pathwise``: ``mean_b grad Q(mu + sigma * eps_b)``, by autograd through ``Q``.

Each estimator is drawn ``R`` times independently in float64 (the repetitions are a batch
dimension). Its variance is the trace of its covariance across repetitions (the sum of the
``2A`` component variances); its bias is its mean minus the closed-form ``g``, in standard
errors. Score and pathwise estimates share the same draws.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from helmsman.core.distributions import DiagGaussian
from helmsman.studies import _report, _suite

NAME = "gradient-variance"
ESTIMATORS = ("score", "score-loo", "score-oracle", "pathwise")
SIGMA = 0.5
CHUNK_ELEMENTS = 1 << 21  # actions per chunk of repetitions: ~16 MB per float64 tensor


# -- objectives with a closed-form expectation ----------------------------------------------------
@dataclass(frozen=True)
class Quadratic:
    """``Q(a) = -(a - target)^T H (a - target) + offset``; ``target: [A]``, ``hessian: [A, A]``."""

    target: torch.Tensor
    hessian: torch.Tensor
    offset: float = 0.0
    name: str = "quadratic"

    @classmethod
    def random(cls, dim: int, generator: torch.Generator) -> Quadratic:
        """A random SPD ``H = U diag(lambda) U^T`` (``lambda ~ U(0.5, 2)``), ``a* ~ U(-1, 1)``."""
        kw: dict[str, Any] = dict(dtype=torch.float64, generator=generator)
        u, _ = torch.linalg.qr(torch.randn(dim, dim, **kw))
        eig = 0.5 + 1.5 * torch.rand(dim, **kw)
        target = 2.0 * torch.rand(dim, **kw) - 1.0
        return cls(target, (u * eig) @ u.T)

    def value(self, a: torch.Tensor) -> torch.Tensor:
        """``a: [..., A] -> [...]``."""
        d = a - self.target
        return -((d @ self.hessian) * d).sum(-1) + self.offset

    def expected_value(self, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
        """``E[Q(a)]`` under ``N(mean, diag(exp(log_std)^2))``: ``[A], [A] -> []``."""
        d = mean - self.target
        var = torch.exp(2.0 * log_std)
        return -(d @ self.hessian @ d) - (torch.diagonal(self.hessian) * var).sum() + self.offset

    def expected_grad(self, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
        """Closed-form ``(dE/dmean, dE/dlog_std)``: ``[2A]``.

        ``(-2 H (mu - a*), -2 H_ii sigma_i^2)``.
        """
        g_mean = -2.0 * self.hessian @ (mean - self.target)
        g_log_std = -2.0 * torch.diagonal(self.hessian) * torch.exp(2.0 * log_std)
        return torch.cat([g_mean, g_log_std])


@dataclass(frozen=True)
class Sines:
    """``Q(a) = sum_i sin(freq * a_i + phase_i)``; ``phase: [A]``."""

    freq: float
    phase: torch.Tensor

    @property
    def name(self) -> str:
        """The family's label, ``sines k=FREQ``."""
        return f"sines k={self.freq:g}"

    @classmethod
    def random(cls, dim: int, generator: torch.Generator, freq: float = 1.0) -> Sines:
        """Sines of frequency ``freq`` with phases ``phi ~ U(0, 2 pi)^A``."""
        return cls(freq, 2.0 * math.pi * torch.rand(dim, dtype=torch.float64, generator=generator))

    def value(self, a: torch.Tensor) -> torch.Tensor:
        """``a: [..., A] -> [...]``."""
        return torch.sin(self.freq * a + self.phase).sum(-1)

    def _damping(self, log_std: torch.Tensor) -> torch.Tensor:
        # E[exp(i k a)] = exp(i k mu - k^2 sigma^2 / 2): the Gaussian's characteristic function
        return torch.exp(-0.5 * self.freq**2 * torch.exp(2.0 * log_std))

    def expected_value(self, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
        """``E[Q(a)] = sum_i exp(-k^2 sigma_i^2 / 2) sin(k mu_i + phi_i)``: ``[A], [A] -> []``."""
        return (self._damping(log_std) * torch.sin(self.freq * mean + self.phase)).sum()

    def expected_grad(self, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
        """Closed-form ``(dE/dmean, dE/dlog_std)``: ``[2A]``."""
        k, damp, arg = self.freq, self._damping(log_std), self.freq * mean + self.phase
        g_mean = k * damp * torch.cos(arg)
        g_log_std = -(k**2) * torch.exp(2.0 * log_std) * damp * torch.sin(arg)
        return torch.cat([g_mean, g_log_std])


Objective = Quadratic | Sines
FAMILIES: dict[str, Callable[[int, torch.Generator], Objective]] = {
    "quadratic": Quadratic.random,
    "sines k=1": lambda dim, gen: Sines.random(dim, gen, 1.0),
    "sines k=4": lambda dim, gen: Sines.random(dim, gen, 4.0),
}


def policy_params(dim: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """The study's policy: ``mean ~ U(-0.5, 0.5)^A``, ``log_std = log 0.5``; each ``[A]``."""
    mean = torch.rand(dim, dtype=torch.float64, generator=generator) - 0.5
    return mean, torch.full((dim,), math.log(SIGMA), dtype=torch.float64)


# -- the estimators -------------------------------------------------------------------------------
def draw_estimates(objective: Objective, mean: torch.Tensor, log_std: torch.Tensor, batch: int,
                   reps: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """``reps`` independent estimates of ``d/d(mean, log_std) E[Q]`` from ``batch`` actions each.

    Returns ``{estimator: [reps, 2A]}`` (float64); ``score-loo`` is absent for ``batch = 1``.
    Repetitions are processed in chunks of about :data:`CHUNK_ELEMENTS` actions.
    """
    dim = mean.numel()
    chunk = max(1, CHUNK_ELEMENTS // (batch * dim))
    expected = objective.expected_value(mean, log_std)
    parts: dict[str, list[torch.Tensor]] = {
        name: [] for name in ESTIMATORS if batch > 1 or name != "score-loo"
    }
    for start in range(0, reps, chunk):
        r = min(chunk, reps - start)
        # One leaf per repetition: the sum of the repetitions' losses then has, as its gradient
        # with respect to leaf k, exactly repetition k's estimate.
        mean_leaf = mean.expand(r, 1, dim).clone().requires_grad_(True)
        log_std_leaf = log_std.expand(r, 1, dim).clone().requires_grad_(True)
        dist = DiagGaussian(mean_leaf.expand(r, batch, dim), log_std_leaf.expand(r, batch, dim))
        action = dist.rsample(generator=generator)  # [r, B, A], a = mu + sigma * eps
        q = objective.value(action)  # [r, B]
        g_mean, g_log_std = torch.autograd.grad(q.sum() / batch, (mean_leaf, log_std_leaf))
        parts["pathwise"].append(torch.cat([g_mean, g_log_std], -1).squeeze(1))

        with torch.no_grad():
            score = torch.cat(dist.score(action.detach()), -1)  # [r, B, 2A], grad log pi(a)
            q = q.detach()
            parts["score"].append((q.unsqueeze(-1) * score).mean(1))
            parts["score-oracle"].append(((q - expected).unsqueeze(-1) * score).mean(1))
            if batch > 1:
                loo = (q.sum(1, keepdim=True) - q) / (batch - 1)  # mean of the other B - 1
                parts["score-loo"].append(((q - loo).unsqueeze(-1) * score).mean(1))
    return {name: torch.cat(chunks) for name, chunks in parts.items()}


@dataclass(frozen=True)
class Stats:
    """An estimator's spread and bias over its repetitions."""

    variance: float
    """Trace of the covariance of one estimate (sum of its ``2A`` component variances)."""
    bias: float
    """``||mean of the estimates - true gradient||``."""
    bias_se: float
    """The size ``bias`` has from sampling alone: ``sqrt(sum_i SE_i^2) = sqrt(variance / R)``."""
    max_z: float
    """``max_i |mean_i - g_i| / SE_i`` over the components."""


def summarize(estimates: torch.Tensor, true_grad: torch.Tensor) -> Stats:
    """:class:`Stats` of ``estimates: [R, 2A]`` against ``true_grad: [2A]``."""
    reps = estimates.shape[0]
    var = estimates.var(0, correction=1)  # [2A]
    err = estimates.mean(0) - true_grad
    se = torch.sqrt(var / reps)
    # a component with no spread at all (none here) would divide 0 by 0
    z = torch.where(se > 0, err.abs() / se.clamp_min(1e-300), torch.zeros_like(err))
    return Stats(float(var.sum()), float(err.norm()), float(se.norm()), float(z.max()))


# -- the study ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Row:
    """One (family, action dim, batch size) cell of the study: each estimator's stats."""

    family: str
    dim: int
    batch: int
    grad_norm: float
    stats: dict[str, Stats]


def measure(families: dict[str, Callable[[int, torch.Generator], Objective]], dims: tuple[int, ...],
            batches: tuple[int, ...], reps: int, seed: int) -> list[Row]:
    """Every estimator's :class:`Stats` for every (objective family, action dim, batch size).

    The objective and policy of a (family, dim) pair depend only on ``seed`` and the pair; each
    batch size gets its own independent draws.
    """
    rows = []
    for f, (family, make) in enumerate(families.items()):
        for dim in dims:
            gen = torch.Generator().manual_seed(seed * 1_000_003 + 1_000 * f + dim)
            objective = make(dim, gen)
            mean, log_std = policy_params(dim, gen)
            true_grad = objective.expected_grad(mean, log_std)
            for batch in batches:
                est = draw_estimates(objective, mean, log_std, batch, reps, gen)
                stats = {name: summarize(e, true_grad) for name, e in est.items()}
                rows.append(Row(family, dim, batch, float(true_grad.norm()), stats))
    return rows


def _ratio(row: Row, name: str) -> float | None:
    if name not in row.stats:
        return None
    return row.stats[name].variance / row.stats["pathwise"].variance


VARIANCE_HEADERS = [
    "Q",
    "A",
    "B",
    *(f"var {n}" for n in ESTIMATORS),
    "score/path",
    "loo/path",
    "oracle/path",
    "max |z|",
]


def variance_table(rows: list[Row]) -> str:
    """The main table: variance of each estimator, ratios to pathwise, worst bias in SE."""
    body = []
    for r in rows:
        var = [r.stats[n].variance if n in r.stats else None for n in ESTIMATORS]
        ratios = [_ratio(r, n) for n in ("score", "score-loo", "score-oracle")]
        body.append(
            [r.family, r.dim, r.batch, *var, *ratios, max(s.max_z for s in r.stats.values())]
        )
    return _report.markdown_table(VARIANCE_HEADERS, body)


def bias_table(rows: list[Row]) -> str:
    """``||mean - true|| (sampling scale)`` per estimator, beside ``||true gradient||``."""
    body = []
    for r in rows:
        cells = [
            f"{_report.fmt(r.stats[n].bias)} ({_report.fmt(r.stats[n].bias_se)})"
            if n in r.stats
            else None
            for n in ESTIMATORS
        ]
        body.append([r.family, r.dim, r.batch, r.grad_norm, *cells])
    return _report.markdown_table(["Q", "A", "B", "|g|", *ESTIMATORS], body)


def plot_variance(rows: list[Row], path: Path) -> Path:
    """Log-log variance against batch size: one panel per (family, dim), a line per estimator."""
    families = list(dict.fromkeys(r.family for r in rows))
    dims = sorted({r.dim for r in rows})
    fig, axes = _report.figure(len(families), len(dims), panel=(3.6, 2.9))
    for i, family in enumerate(families):
        for j, dim in enumerate(dims):
            ax = axes[i, j]
            sel = [r for r in rows if r.family == family and r.dim == dim]
            for name in ESTIMATORS:
                pts = [(r.batch, r.stats[name].variance) for r in sel if name in r.stats]
                ax.loglog(*zip(*pts, strict=True), marker="o", ms=3, label=name)
            ax.set_title(f"{family}, A={dim}", fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
            if i == len(families) - 1:
                ax.set_xlabel("batch size B")
            if j == 0:
                ax.set_ylabel("total variance")
    axes[0, 0].legend(fontsize=7)
    return _report.save_figure(fig, path)


def plot_ratio(rows: list[Row], batch: int, path: Path) -> Path:
    """Variance ratio of each score estimator to pathwise against action dim, at one batch size."""
    families = list(dict.fromkeys(r.family for r in rows))
    fig, axes = _report.figure(1, len(families), panel=(3.6, 3.0))
    for j, family in enumerate(families):
        ax = axes[0, j]
        sel = sorted(
            (r for r in rows if r.family == family and r.batch == batch), key=lambda r: r.dim
        )
        for name in ("score", "score-loo", "score-oracle"):
            ax.loglog([r.dim for r in sel], [_ratio(r, name) for r in sel], marker="o", ms=3,
                      label=f"{name} / pathwise")
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.set_xticks([r.dim for r in sel], [str(r.dim) for r in sel])
        ax.minorticks_off()
        ax.set_title(f"{family}, B={batch}", fontsize=9)
        ax.set_xlabel("action dim A")
        ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].set_ylabel("variance ratio")
    axes[0, 0].legend(fontsize=7)
    return _report.save_figure(fig, path)


def findings(rows: list[Row]) -> str:
    """Plain statements of the measured ratios, per objective family, and of the bias check."""
    lines = []
    for family in dict.fromkeys(r.family for r in rows):
        sel = [r for r in rows if r.family == family]
        lines.append(f"- **{family}**: variance of each score estimator over that of pathwise")
        for name in ("score", "score-loo", "score-oracle"):
            have = [(r, ratio) for r in sel if (ratio := _ratio(r, name)) is not None]
            lo, hi = min(have, key=lambda x: x[1]), max(have, key=lambda x: x[1])
            wins = sum(ratio > 1.0 for _, ratio in have)
            lines.append(
                f"  - {name}: from {_report.fmt(lo[1])} (A={lo[0].dim}, B={lo[0].batch}) to "
                f"{_report.fmt(hi[1])} (A={hi[0].dim}, B={hi[0].batch}); pathwise has the lower "
                f"variance in {wins} of {len(have)} settings."
            )
    worst = max(((s.max_z, r, n) for r in rows for n, s in r.stats.items()), key=lambda x: x[0])
    comps = sum(2 * r.dim * len(r.stats) for r in rows)
    lines.append(
        f"- **Bias**: the largest deviation of any estimator's mean from the closed form, over "
        f"{comps:,} gradient components, is {_report.fmt(worst[0])} standard errors ({worst[2]}, "
        f"{worst[1].family}, A={worst[1].dim}, B={worst[1].batch})."
    )
    return "\n".join(lines)


ORDERS = 100.0
"""'Orders of magnitude': a variance ratio of at least two of them."""
RULE = ("How the verdicts are decided: each part holds where the score estimator's variance is at "
        f"least {ORDERS:g} times the pathwise one's (two orders of magnitude) in most of the "
        "settings measured: every (action dimension, batch) on a synthetic objective; every "
        "(snapshot, seed) at the training batch of 256 on an env (all batches where 256 was not "
        "measured). 'With a baseline' is the leave-one-out baseline on the synthetic objectives "
        "and b(s) = the mean of Q(s, a) over K separate draws of the policy on the envs.")


def answer_parts(rows: list[Row], measured: list[dict[str, Any]]) -> list[_suite.Part]:
    """The variance ratio with and without a baseline, per synthetic objective and per env."""
    def part(where: str, name: str, ratios: list[float]) -> _suite.Part:
        if not ratios:
            return _suite.Part(where, name, "\u2014", None)
        wins = sum(r >= ORDERS for r in ratios)
        return _suite.Part(
            where, name, f"score/pathwise variance {_report.fmt(min(ratios))} to "
            f"{_report.fmt(max(ratios))} (median {_report.fmt(float(np.median(ratios)))}; "
            f">= {ORDERS:g} in {wins} of {len(ratios)})", 2 * wins > len(ratios))

    parts = []
    for family in dict.fromkeys(r.family for r in rows):
        sel = [r for r in rows if r.family == family]
        where = f"synthetic {family}"
        for name, est in (("orders of magnitude lower, no baseline", "score"),
                          ("orders of magnitude lower, with a baseline", "score-loo")):
            parts.append(part(where, name, [x for r in sel if (x := _ratio(r, est)) is not None]))
    for env_id in dict.fromkeys(m["env"] for m in measured):
        cells = [row for m in measured if m["env"] == env_id for row in m["rows"]]
        at = [row for row in cells if row["batch"] == 256] or cells
        for name, key in (("orders of magnitude lower, no baseline", "ratio_score"),
                          ("orders of magnitude lower, with a baseline", "ratio_baseline")):
            parts.append(part(env_id, name, [float(row[key]) for row in at]))
    return parts


def synthetic_rows(store: Any, seed: int, quick: bool) -> list[Row]:
    """The synthetic objectives' rows: measured once and stored in the results file (under
    ``synthetic-...``), read back from it afterwards."""
    name = f"synthetic-seed{seed}" + ("-quick" if quick else "")
    stored = store.get(name)
    if stored is None:
        dims = (1, 6, 17)  # 17: Humanoid's action dimension
        batches = (1, 16, 256) if quick else (1, 4, 16, 64, 256)
        reps = 300 if quick else 10_000
        rows = measure(FAMILIES, dims, batches, reps, seed)
        stored = {"reps": reps, "rows": [
            {**{k: v for k, v in asdict(r).items() if k != "stats"},
             "stats": {n: asdict(st) for n, st in r.stats.items()}} for r in rows]}
        store.put(name, stored)
    return [Row(r["family"], r["dim"], r["batch"], r["grad_norm"],
                {n: Stats(**st) for n, st in r["stats"].items()}) for r in stored["rows"]]


def real_tasks(envs: tuple[str, ...], seeds: list[int], quick: bool) -> list[_suite.Task]:
    """The shared SAC baseline on each env and seed, with its snapshots early, middle and late."""
    return _suite.study_tasks(envs, seeds, lambda env_id, s: [
        _suite.base_sac(env_id, s, _suite.locomotion_settings(quick), True, quick)])


def measurement_name(task: _suite.Task, step: int) -> str:
    """The stored name of the measurement of ``task``'s snapshot at ``step``."""
    return f"grad-{task.env}-s{task.seed}-step{step}"


def measure_real(store: Any, todo: list[_suite.Task], quick: bool, deadline: float | None,
                 seed: int) -> None:
    """Store every stored baseline's snapshot measurements under :func:`measurement_name`: those
    the training took of itself (``measured``, with the study's draws' seed), else measured here
    from the snapshot files where they are still on this machine (until ``deadline``)."""
    from helmsman.studies.real_gradients import MEASURE_SEED

    for t in todo:
        result = store.get(t.name)
        for step in t.snapshots:
            name = measurement_name(t, step)
            if name in store or result is None or "error" in result:
                continue
            taken = (result.get("measured") or {}).get(str(step)) if seed == MEASURE_SEED else None
            if taken is not None:
                found = taken
            else:
                if deadline is not None and time.time() > deadline:
                    continue
                run_dir = store.out.parent / result["run"]
                shot = run_dir / "snapshots" / _suite.snapshot_name(step)
                if not shot.is_file():
                    _report.log(f"  {name}: no snapshot {shot} on this machine; not measured")
                    continue
                _report.log(f"  {name}: measuring")
                found = _suite.measure_snapshots(run_dir, [step], quick, seed)[str(step)]
            found = {k: v for k, v in found.items() if k != "sizes"}
            store.put(name, {**found, "env": t.env, "seed": t.seed, "step": step,
                             "code": result.get("code") if taken else _report.code_version(),
                             "cpu": result.get("cpu") if taken else _report.cpu_model()})


def run(out: Path, quick: bool = False, seed: int = 0, envs: tuple[str, ...] = (), jobs: int = 1,
        report_only: bool = False, hours: float | None = None, seeds: int | None = None) -> str:
    """Measure the synthetic objectives and the snapshots of real SAC training (training the
    baseline where no study stored it), write ``out/report.md`` with plots from
    ``out/results.json``, and return the variance tables."""
    study = _report.StudyRun(NAME, Path(out), quick, seed)
    out = study.out
    envs = tuple(envs) or (("Pendulum-v1",) if quick else _suite.LOCOMOTION)
    seed_list = list(range(seed, seed + (seeds or (1 if quick else _suite.SEEDS))))
    todo = real_tasks(envs, seed_list, quick)
    deadline = _suite.deadline_of(hours)  # one budget for the trainings and the measurements
    store = _suite.run_tasks(out, todo, jobs, deadline, report_only)
    rows = synthetic_rows(store, seed, quick)
    if not report_only:
        measure_real(store, todo, quick, deadline, seed)
    from helmsman.studies.real_gradients import table as real_table

    measured = [r for t in todo for k in t.snapshots if (r := store.get(measurement_name(t, k)))]
    real = real_table(measured) if measured else "None measured yet."
    table = variance_table(rows)
    variance_png = plot_variance(rows, out / "variance.png")
    ratio_png = plot_ratio(rows, 16, out / "ratio.png")
    reps = (store.get(f"synthetic-seed{seed}" + ("-quick" if quick else "")) or {})["reps"]
    notes = (
        f"R = {reps:,} repetitions per cell, so a variance is known to a few percent "
        f"(more for the heavy-tailed score estimators) and a ratio of variances to about twice "
        "that. All estimators' variances fall as 1/B, so their ratios barely depend on B. "
        "Adding a constant c to Q leaves every estimator's mean unchanged, and every variance "
        "but that of `score`, which grows by about c^2 E[|grad log pi|^2] / B: without a "
        "baseline the ratio depends on an arbitrary offset of the critic (c = 0 here)."
    )
    sections = [
        ("The claim", CLAIM),
        ("On real training: SAC's actor and critics at snapshots", REAL_NOTE + "\n\n" + real
         + "\n\n" + _suite.progress(todo, store)),
        ("The answer", _suite.answer_section(answer_parts(rows, measured), out, RULE)),
        ("Findings on synthetic objectives", findings(rows) + "\n\n" + notes),
        ("Variance (trace of the covariance of one batch's estimate)", table),
        (
            "Plots",
            _report.image(variance_png, "variance against batch size")
            + "\n\n"
            + _report.image(ratio_png, "variance ratio against action dimension"),
        ),
        ("Bias check: |mean - closed form| (its sampling scale sqrt(var / R))", bias_table(rows)),
    ]
    study.write("Gradient variance: score function versus pathwise", sections,
                measured=__doc__ or "", command=_suite.command(
                    NAME, study, envs, ("Pendulum-v1",) if quick else _suite.LOCOMOTION, seeds))
    return real + "\n\n" + table


CLAIM = ("With a differentiable critic, the pathwise (reparameterization) gradient \"slashes "
         "gradient variance by orders of magnitude\" compared with the score function.")
REAL_NOTE = (
    "At snapshots of the shared SAC baseline (early, middle and late in training: 20%, 50% and "
    "100% of its steps), the gradient with respect to every actor parameter of "
    "E_s E_a~pi[Q(s, a)] (Q the minimum of the twin critics, states from the run's replay "
    "buffer at that step) is estimated from batches of B states, one action each, by the score "
    "function without a baseline (`score`), with a baseline b(s) from 16 separate action draws "
    "per state (`score-baseline`), with the leave-one-out baseline over those 17 actions of one "
    "state (`score-loo`: 17 critic evaluations a state against pathwise's one, so it is not an "
    "equal budget), and by the pathwise estimator; the 'true' gradient is the pathwise one on "
    "8,192 states x 64 actions. Variance: the trace of the covariance over 200 repetitions; "
    "cosine: between one estimate and the true gradient, averaged over repetitions; max |z|: the "
    "score estimators' mean against the true gradient along its direction, in standard errors "
    "(unbiased: within about 3).")


__all__ = [
    "ESTIMATORS",
    "FAMILIES",
    "Quadratic",
    "Sines",
    "Stats",
    "draw_estimates",
    "measure",
    "run",
    "summarize",
]
