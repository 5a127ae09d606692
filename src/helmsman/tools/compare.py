"""The report's comparisons of methods: the aggregate table over normalized scores, the probability
of improvement between methods, and the performance-profile figure.

A *method* is what the report's settings share across envs: the algorithm and the values of the
fields that tell its settings apart on each env (``SAC lr=0.001`` on Pendulum-v1 and on
Hopper-v5 are one method on two tasks; each env keeps its own preset). A method's scores are a
``[runs, envs]`` matrix of final values, which rliable's estimators need rectangular: a method
with more runs on one env than on another is left out of what aggregates it, with a note.

Returns of different envs are on different scales, so the aggregate (IQM, mean, median and
optimality gap over all of a method's envs) is computed only on normalized scores, from the
reference scores the user gives (:func:`helmsman.tools.stats.parse_references`). The probability
of improvement compares ranks within each env, which normalization does not change, so it is
computed on the raw values over the envs both methods ran.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from helmsman.errors import HelmsmanError
from helmsman.tools import stats


class Setting(Protocol):
    """What a comparison reads of a :class:`helmsman.tools.report.Setting`."""

    config: dict[str, Any]
    runs: list[Any]
    """The runs, each with a ``final`` value, in seed order."""
    method: str


@dataclass
class Method:
    """One method's settings by env."""

    label: str
    by_env: dict[str, Setting]

    def scores(self, envs: Sequence[str]) -> np.ndarray | None:
        """The ``[runs, envs]`` final values on ``envs`` (runs in seed order), or None when the
        envs hold different numbers of runs."""
        columns = [[r.final for r in self.by_env[env].runs] for env in envs]
        if len({len(c) for c in columns}) != 1:
            return None
        return np.array(columns, dtype=float).T

    def by_env_scores(self, env: str) -> np.ndarray:
        """The ``[runs, 1]`` final values on one env (one env always has one number of runs)."""
        return np.array([[r.final] for r in self.by_env[env].runs], dtype=float)

    def runs_text(self) -> str:
        """``6 runs on Pendulum-v1, 4 on Hopper-v5``."""
        text = ", ".join(f"{len(s.runs)} on {env}" for env, s in self.by_env.items())
        return text.replace(" on ", " runs on ", 1)


def methods(settings: Sequence[Setting]) -> list[Method]:
    """The settings grouped into methods (by :attr:`Setting.method`), envs in order of first
    appearance."""
    found: dict[str, Method] = {}
    for s in settings:
        env = str(s.config.get("env"))
        method = found.setdefault(s.method, Method(s.method, {}))
        method.by_env[env] = s
    return list(found.values())


def check_references(settings: Sequence[Setting], refs: Mapping[str, tuple[float, float]]) -> None:
    """A :class:`HelmsmanError` naming the first env of the runs that ``refs`` lacks."""
    for s in settings:
        env = str(s.config.get("env"))
        if env not in refs:
            have = ", ".join(sorted(refs)) or "none"
            raise HelmsmanError(f"--normalize has no reference scores for {env} (it has {have}); "
                                f"add {env}=RANDOM:EXPERT to it.")


def aggregate_rows(found: Sequence[Method], refs: Mapping[str, tuple[float, float]],
                   boot: stats.Bootstrap) -> tuple[list[dict[str, Any]], list[str]]:
    """Per method: the four estimators of its normalized ``[runs, envs]`` scores with their
    intervals; and notes on the methods left out."""
    rows, notes = [], []
    for m in found:
        envs = list(m.by_env)
        scores = m.scores(envs)
        if scores is None:
            notes.append(f"{m.label} has {m.runs_text()}; rliable's stratified bootstrap "
                         "needs as many on every env, so it is left out of the aggregate.")
            continue
        normalized = np.stack([stats.normalize(scores[:, j], refs[env])
                               for j, env in enumerate(envs)], axis=1)
        est = stats.aggregate_interval(normalized, boot)
        row: dict[str, Any] = {"method": m.label, "envs": envs, "runs": int(scores.shape[0])}
        for i, name in enumerate(stats.ESTIMATORS):
            row[name] = float(est.point[i])
            row[f"{name}_ci"] = [float(est.low[i]), float(est.high[i])]
        rows.append(row)
    return rows, notes


def aggregate_table(rows: Sequence[dict[str, Any]], confidence: float) -> str:
    """The Markdown table of :func:`aggregate_rows`."""
    pct = f"{100 * confidence:g}%"
    names = {"iqm": "IQM", "optimality_gap": "optimality gap"}
    head = "| method | envs | runs per env |" + "".join(
        f" {names.get(name, name)} | {pct} CI |" for name in stats.ESTIMATORS)
    lines = [head, "|---|---|---:|" + "---:|---:|" * len(stats.ESTIMATORS)]
    for r in rows:
        cells = "".join(f" {_num(r[n])} | [{_num(r[n + '_ci'][0])}, {_num(r[n + '_ci'][1])}] |"
                        for n in stats.ESTIMATORS)
        lines.append(f"| {r['method']} | {', '.join(r['envs'])} | {r['runs']} |" + cells)
    return "\n".join(lines)


def improvement_rows(found: Sequence[Method],
                     boot: stats.Bootstrap) -> tuple[list[dict[str, Any]], list[str]]:
    """P(X > Y) with its interval for each pair of methods (in report order) over the envs both
    ran; notes on the pairs that share no env or whose runs are not rectangular."""
    rows, notes = [], []
    for i, x in enumerate(found):
        for y in found[i + 1:]:
            envs = [env for env in x.by_env if env in y.by_env]
            if not envs:
                continue
            sx, sy = x.scores(envs), y.scores(envs)
            if sx is None or sy is None:
                notes.append(f"{x.label} vs {y.label}: a method has different numbers of runs "
                             f"on {', '.join(envs)}, so their probability of improvement is "
                             "left out.")
                continue
            est = stats.improvement_interval(sx, sy, boot)
            rows.append({"x": x.label, "y": y.label, "envs": envs,
                         "probability": float(est.point[0]),
                         "ci": [float(est.low[0]), float(est.high[0])]})
    return rows, notes


def improvement_table(rows: Sequence[dict[str, Any]], confidence: float) -> str:
    """The Markdown table of :func:`improvement_rows`."""
    lines = [f"| X | Y | envs | P(X > Y) | {100 * confidence:g}% CI |", "|---|---|---|---:|---:|"]
    lines += [f"| {r['x']} | {r['y']} | {', '.join(r['envs'])} | {r['probability']:.3f} "
              f"| [{r['ci'][0]:.3f}, {r['ci'][1]:.3f}] |" for r in rows]
    return "\n".join(lines)


# -- performance profiles -------------------------------------------------------------------------
@dataclass
class Panel:
    """One axes of the profile figure: its title, x label, and each curve's score matrix."""

    title: str
    xlabel: str
    scores: dict[str, np.ndarray]


def profile_panels(found: Sequence[Method], refs: Mapping[str, tuple[float, float]] | None,
                   metric: str) -> list[Panel]:
    """One panel of normalized scores over every method's envs (with ``refs``), else one panel
    per env of the raw final values."""
    if refs is not None:
        curves = {}
        for m in found:
            envs = list(m.by_env)
            scores = m.scores(envs)
            if scores is not None:
                curves[m.label] = np.stack([stats.normalize(scores[:, j], refs[env])
                                            for j, env in enumerate(envs)], axis=1)
        return [Panel("all envs, normalized", "normalized score (tau)", curves)] if curves else []
    envs = list(dict.fromkeys(env for m in found for env in m.by_env))
    return [Panel(env, f"final {metric} (tau)",
                  {m.label: m.by_env_scores(env) for m in found if env in m.by_env})
            for env in envs]


def plot_profiles(panels: Sequence[Panel], png: Path, boot: stats.Bootstrap) -> Path:
    """rliable's performance profiles (the fraction of runs above each threshold, with
    pointwise bootstrap bands) into ``png``, drawn headless on an Agg canvas; with rliable its
    own ``plot_utils.plot_performance_profiles`` draws each panel."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cols = min(len(panels), 3)
    rows = -(-len(panels) // 3)
    fig = Figure(figsize=(5.5 * cols, 4.2 * rows), layout="constrained")
    FigureCanvasAgg(fig)
    for i, panel in enumerate(panels):
        ax = fig.add_subplot(rows, cols, i + 1)
        every = np.concatenate([s.ravel() for s in panel.scores.values()])
        low, high = float(every.min()), float(every.max())
        pad = 0.05 * (high - low) if high > low else 1.0
        taus = np.linspace(low - pad, high + pad, stats.PROFILE_POINTS)
        profiles, bands = {}, {}
        for label, scores in panel.scores.items():
            est = stats.profile_interval(scores, taus, boot)
            profiles[label], bands[label] = est.point, np.stack([est.low, est.high])
        _draw(ax, profiles, bands, taus, panel.xlabel, boot)
        ax.set_title(panel.title)
        ax.legend(fontsize="small")
    fig.savefig(png, dpi=120)
    return png


def _draw(ax: Any, profiles: dict[str, np.ndarray], bands: dict[str, np.ndarray],
          taus: np.ndarray, xlabel: str, boot: stats.Bootstrap) -> None:
    """One panel's curves: rliable's plotting function where rliable imports, else the same
    lines and bands by hand."""
    ylabel = "fraction of runs with score > tau"
    if boot.rliable() is not None:
        try:
            from rliable import plot_utils
        except Exception:  # its seaborn or pyplot failed: draw by hand
            plot_utils = None
        if plot_utils is not None:
            plot_utils.plot_performance_profiles(
                profiles, taus, performance_profile_cis=bands, ax=ax, xlabel=xlabel,
                ylabel=ylabel, labelsize="medium", ticklabelsize="small")
            return
    for i, (label, profile) in enumerate(profiles.items()):
        ax.plot(taus, profile, color=f"C{i}", linewidth=2.0, label=label)
        ax.fill_between(taus, bands[label][0], bands[label][1], color=f"C{i}", alpha=0.15)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_yticks([0.0, 0.25, 0.5, 0.75, 1.0])
    ax.grid(True, alpha=0.2)


def _num(v: float) -> str:
    """A table cell: one decimal from 10 up, else three significant digits (as the report's)."""
    return f"{v:,.1f}" if abs(v) >= 10 else f"{v:.3g}"


__all__ = ["Method", "aggregate_rows", "improvement_rows", "methods", "plot_profiles",
           "profile_panels"]
