"""Reports over run folders: learning curves with bootstrap bands and final-return statistics.

::

    helmsman report sweeps/hopper [more folders] --out sweeps/hopper/report [--x wall_time]

How the numbers are made (Agarwal et al. 2021, "Deep RL at the Edge of the Statistical Precipice",
arXiv 2108.13264):

- Runs are the folders holding a ``config.json`` at or under the given paths. They are grouped
  into settings by their config without the fields that change neither what is learned nor what
  is measured (``BOOKKEEPING``: seed, run_dir, progress, threads, device, tensorboard,
  log_every, checkpoint_every); a setting is labelled by the fields that differ between settings.
- The final return of a run is the last ``eval/return`` in its ``metrics.csv`` (``--metric``
  picks another metric): a run that finished logs it at its last step. A run that stopped
  earlier is kept, at its last evaluation, and named in the report.
- Per setting: mean, median and IQM of the final returns, and 95% intervals of the IQM and of
  the mean, computed as rliable computes them (see :mod:`helmsman.tools.stats`): the IQM is the
  25% trimmed mean with whole runs dropped (``scipy.stats.trim_mean(x, 0.25)``, rliable's
  ``aggregate_iqm``: of 10 runs the 3rd to 8th count), the intervals are percentile intervals of
  rliable's stratified bootstrap (10,000 resamples of the runs with replacement, ``--reps``;
  seed 0, ``--seed``, so a report is reproducible), drawn by helmsman's implementation of
  rliable's draws (the same numbers, faster) or, with ``--rliable``, by rliable itself. The
  median is the runs' median.
  Where every run logged ``eval/action_jerk`` at its final evaluation, the table adds its mean:
  the smoothness of the evaluated actions (mean |a_t - a_{t-1}| on the [-1, 1] scale) there.
- Methods: the settings that share an algorithm and the fields that tell settings apart on each
  env (one method run on several envs). With reference scores (``--normalize``: each env's
  random and expert score) each method's normalized scores over its envs get rliable's IQM, mean,
  median and optimality gap with their intervals. Without them, returns of different envs are
  not aggregated (their scales differ); the per-setting table is per env.
- Probability of improvement P(X > Y) between each two methods over the envs both ran (the
  share of run pairs X wins on each env, ties half, averaged over envs; no normalization
  needed), with an interval from 2,000 independent resamples of both (fewer with a smaller
  ``--reps``). ``performance_profiles.png``: rliable's performance profiles, the fraction of
  runs scoring above each threshold with 95% bands (2,000 resamples): one panel of normalized
  scores with references, else one panel per env.
- Learning curves: each run's metric is linearly interpolated (``np.interp``, no extrapolation)
  onto one grid per setting that spans only the x range every run of the setting covers (from the
  latest first point to the earliest last point): the union of the runs' x values there, or 200
  even points when that union is larger. The line is the mean over runs, the band a pointwise 95%
  percentile bootstrap of that mean (2,000 resamples, seed 0). ``--x wall_time`` is seconds since
  each run's first logged row (a resumed run's pause counts).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np

from helmsman.errors import HelmsmanError
from helmsman.tools.stats import Bootstrap, aggregate_interval

BOOKKEEPING = ("seed", "run_dir", "progress", "threads", "device", "tensorboard", "log_every",
               "checkpoint_every")
CONFIDENCE = 0.95
TABLE_REPS = 10_000
CURVE_REPS = 2_000
CURVE_POINTS = 200
SEED = 0
JERK = "eval/action_jerk"
"""The smoothness column of the table (mean |a_t - a_t-1| on the [-1, 1] scale, at the final
value's evaluation)."""


# -- statistics ------------------------------------------------------------------------------------
def iqm(values: Any, axis: int = -1) -> Any:
    """Interquartile mean along ``axis``: the 25% trimmed mean, ``int(n / 4)`` whole values
    dropped from each end, as ``scipy.stats.trim_mean(values, 0.25, axis)`` and rliable's
    ``aggregate_iqm`` compute it (the same partition, so the same result)."""
    x = np.moveaxis(np.asarray(values, dtype=float), axis, -1)
    n = x.shape[-1]
    if n == 0:
        raise ValueError("the IQM of no values is undefined")
    low = int(0.25 * n)
    return np.mean(np.partition(x, (low, n - low - 1), axis=-1)[..., low:n - low], axis=-1)


def bootstrap_ci(values: Any, statistic: Callable[..., Any] = np.mean, *,
                 strata: Sequence[Any] | None = None, reps: int = TABLE_REPS,
                 confidence: float = CONFIDENCE, seed: int = SEED) -> tuple[Any, Any]:
    """Percentile-bootstrap interval of ``statistic(values, axis=0)`` over the runs (axis 0).

    ``values``: ``[n]`` or ``[n, ...]`` (a curve: ``[n, points]``); ``statistic(samples, axis)``
    reduces that axis (``np.mean``, ``np.median``, :func:`iqm`). With ``strata`` (a label per run)
    runs are resampled within their stratum, as rliable's stratified bootstrap does per task.
    Returns ``(low, high)``, scalars for ``[n]`` values.
    """
    x = np.asarray(values, dtype=float)
    n = x.shape[0]
    rng = np.random.default_rng(seed)
    if strata is None:
        labels = np.zeros(n, dtype=int)
    else:
        labels = np.unique(np.asarray(strata), return_inverse=True)[1]
    idx = np.empty((reps, n), dtype=int)  # resampled run indices: [reps, n]
    for label in np.unique(labels):
        members = np.flatnonzero(labels == label)
        idx[:, members] = rng.choice(members, size=(reps, members.size))
    flat = x.reshape(n, -1)  # [n, M]
    stats = np.empty((reps, flat.shape[1]))
    chunk = max(1, 4_000_000 // (reps * n))  # bound the [reps, n, chunk] temporary
    for j in range(0, flat.shape[1], chunk):
        stats[:, j:j + chunk] = statistic(flat[:, j:j + chunk][idx], axis=1)
    tail = 50.0 * (1.0 - confidence)
    low, high = np.percentile(stats, [tail, 100.0 - tail], axis=0)
    if x.ndim == 1:
        return float(low[0]), float(high[0])
    return low.reshape(x.shape[1:]), high.reshape(x.shape[1:])


# -- text -----------------------------------------------------------------------------------------
def fmt(x: Any, digits: int = 3) -> str:
    """A number for a table: ``digits`` significant digits, thousands separators for large
    values, scientific notation for tiny ones; ``None`` shows as an em dash."""
    if x is None:
        return "\u2014"
    if isinstance(x, str):
        return x
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return f"{int(x):,}"
    x = float(x)
    if not math.isfinite(x):
        return str(x)
    if x != 0 and abs(x) < 10.0 ** -(digits - 1):
        return f"{x:.{digits - 1}e}"
    if abs(x) >= 10.0**digits:
        return f"{x:,.0f}"
    return f"{x:.{digits}g}"


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown pipe table, padded so it also reads in a terminal.

    Cells go through :func:`fmt`; a column whose cells are all numbers (or ``None``) is
    right-aligned. A ``|`` in a header or a cell (``mean |u|``) is escaped, so it does not end
    the cell.
    """
    headers = [str(h).replace("|", "\\|") for h in headers]
    cells = [[fmt(c).replace("|", "\\|") for c in row] for row in rows]
    for row in cells:
        if len(row) != len(headers):
            raise ValueError(f"a row has {len(row)} cells for {len(headers)} headers: {row}")
    numeric = [
        all(row[j] is None or isinstance(row[j], (int, float, np.number)) for row in rows)
        and bool(rows)
        for j in range(len(headers))
    ]
    widths = [max([len(h), *(len(row[j]) for row in cells)]) for j, h in enumerate(headers)]

    def line(values: Sequence[str]) -> str:
        padded = [
            v.rjust(w) if num else v.ljust(w)
            for v, w, num in zip(values, widths, numeric, strict=True)
        ]
        return "| " + " | ".join(padded) + " |"

    rule = (
        "|"
        + "|".join(
            ("-" * (w + 1) + ":") if num else ("-" * (w + 2))
            for w, num in zip(widths, numeric, strict=True)
        )
        + "|"
    )
    return "\n".join([line(headers), rule, *(line(row) for row in cells)])


# -- runs ------------------------------------------------------------------------------------------
@dataclass
class RunData:
    """One run folder's metric series and final value."""

    path: Path
    algo: str
    config: dict[str, Any]
    steps: np.ndarray
    x: np.ndarray
    y: np.ndarray
    jerk: float | None = None
    """``eval/action_jerk`` at the final value's step (None where the run did not log it there)."""

    @property
    def final_step(self) -> int:
        return int(self.steps[-1])

    @property
    def final(self) -> float:
        return float(self.y[-1])

    @property
    def complete(self) -> bool:
        return self.final_step >= int(self.config.get("steps", 0))


def find_runs(paths: Sequence[str | os.PathLike]) -> list[Path]:
    """Run folders (folders with a ``config.json``) at or under ``paths``, each once, in order."""
    if not paths:
        raise HelmsmanError("pass at least one run folder or sweep folder to report on.")
    found: dict[Path, None] = {}
    for p in map(Path, paths):
        if not p.exists():
            raise HelmsmanError(f"{str(p)!r} does not exist; pass run folders or a sweep folder.")
        if (p / "config.json").is_file():
            hits = [p]
        else:
            hits = sorted(c.parent for c in p.rglob("config.json"))
        for run in hits:
            found.setdefault(run.resolve(), None)
    if not found:
        raise HelmsmanError("no run folders (folders with a config.json) under "
                            f"{', '.join(map(str, paths))}.")
    return list(found)


def load_run(path: Path, metric: str, x: Literal["steps", "wall_time"]) -> RunData | None:
    """The run's ``metric`` rows from ``metrics.csv`` (None when it logged none); a
    :class:`HelmsmanError` naming the file when a row is malformed."""
    from helmsman.training.runs import RunDir, read_config

    algo, config = read_config(path)
    file = RunDir(path).metrics
    if not file.is_file():
        return None
    with file.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("wall_time")]
    mine = [r for r in rows if r["metric"] == metric]
    if not mine:
        return None
    try:
        steps = np.array([int(r["step"]) for r in mine])
        y = np.array([float(r["value"]) for r in mine])
        times = np.array([float(r["wall_time"]) for r in mine])
        start = min(float(r["wall_time"]) for r in rows)
    except (TypeError, ValueError):
        raise HelmsmanError(f"{file} has a malformed row (cut by a crash, or edited)") from None
    xs = steps.astype(float) if x == "steps" else times - start
    jerk = None
    if metric != JERK:
        at_end = [r["value"] for r in rows if r["metric"] == JERK and r["step"] == mine[-1]["step"]]
        try:
            jerk = float(at_end[-1]) if at_end else None
        except ValueError:
            raise HelmsmanError(f"{file} has a malformed row (cut by a crash, or edited)") from None
    return RunData(path, algo, config, steps, xs, y, jerk)


@dataclass
class Setting:
    """Runs sharing one config (up to :data:`BOOKKEEPING`)."""

    label: str
    fields: dict[str, Any]
    config: dict[str, Any]
    runs: list[RunData] = field(default_factory=list)
    method: str = ""
    """The label without the env: what this setting shares with its peers on other envs."""

    def summary(self, boot: Bootstrap | None = None) -> dict[str, Any]:
        """The setting's numbers: rliable's IQM and mean of the final values (one env: a
        ``[runs, 1]`` matrix) with their stratified bootstrap intervals, the runs' median."""
        finals = np.array([r.final for r in self.runs])
        jerks = [r.jerk for r in self.runs]
        est = aggregate_interval(finals[:, None], boot or Bootstrap(TABLE_REPS, SEED))
        return {
            "label": self.label, "fields": self.fields, "n": len(finals),
            "mean": float(est.point[1]), "median": float(np.median(finals)),
            "iqm": float(est.point[0]),
            "iqm_ci": [float(est.low[0]), float(est.high[0])],
            "mean_ci": [float(est.low[1]), float(est.high[1])],
            "action_jerk": None if None in jerks else float(np.mean(cast(list[float], jerks))),
            "runs": [{"run_dir": str(r.path), "seed": r.config.get("seed"),
                      "final_step": r.final_step, "final": r.final, "complete": r.complete,
                      "action_jerk": r.jerk} for r in self.runs],
        }

    def curve(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """``(x, mean, low, high)`` on the common grid, or None when the runs share no x range."""
        lo, hi = max(r.x[0] for r in self.runs), min(r.x[-1] for r in self.runs)
        if lo > hi:
            return None
        grid = np.unique(np.concatenate([r.x[(r.x >= lo) & (r.x <= hi)] for r in self.runs]))
        if grid.size > CURVE_POINTS or grid.size == 0:
            grid = np.linspace(lo, hi, CURVE_POINTS if hi > lo else 1)
        ys = np.stack([np.interp(grid, r.x, r.y) for r in self.runs])  # [n, points]
        low, high = bootstrap_ci(ys, np.mean, reps=CURVE_REPS)
        return grid, ys.mean(0), low, high


def group_runs(runs: Sequence[RunData]) -> list[Setting]:
    """Settings (runs with equal configs up to bookkeeping), labelled by what tells them apart: the
    algorithm and the env where the runs span several, then the fields that differ between the
    settings of the same algorithm on the same env (not every field of every algorithm)."""
    groups: dict[str, list[RunData]] = {}
    for run in runs:
        key = json.dumps(_setting_config(run), sort_keys=True, default=str)
        groups.setdefault(key, []).append(run)
    configs = [_setting_config(g[0]) for g in groups.values()]
    algos, envs = {c["algo"] for c in configs}, {str(c.get("env")) for c in configs}
    settings = []
    for config, members in zip(configs, groups.values(), strict=True):
        peers = [c for c in configs
                 if c["algo"] == config["algo"] and c.get("env") == config.get("env")]
        fields = _differing(peers, config)
        prefix = (([algo_label(config["algo"])] if len(algos) > 1 else [])
                  + ([str(config.get("env"))] if len(envs) > 1 else []))
        label = " ".join(prefix + [f"{k}={format_value(v)}" for k, v in fields.items()])
        label = label or f"{algo_label(config['algo'])} {config.get('env')}"
        method = " ".join(([algo_label(config["algo"])] if len(algos) > 1 else [])
                          + [f"{k}={format_value(v)}" for k, v in fields.items()])
        ordered = sorted(members, key=lambda r: (r.config.get("seed", 0), str(r.path)))
        settings.append(Setting(label, fields, config, ordered,
                                method or algo_label(config["algo"])))
    return sorted(settings, key=lambda s: s.label)


def _differing(peers: Sequence[dict[str, Any]], config: dict[str, Any]) -> dict[str, Any]:
    """``config``'s values of the fields that differ among ``peers`` (one algorithm, one env); the
    learning rates that move together (as ``helmsman sweep --grid lr=`` sets them) as one ``lr``."""
    names = [k for k in dict.fromkeys(k for c in peers for k in c) if k not in ("algo", "env")]
    differ = [k for k in names if len({json.dumps(c.get(k), default=str) for c in peers}) > 1]
    lrs = [k for k in differ if k.endswith("_lr")]
    collapse = len(lrs) > 1 and all(len({c.get(k) for k in lrs}) == 1 for c in peers)
    fields = {k: config.get(k) for k in differ if not (collapse and k in lrs)}
    return {"lr": config.get(lrs[0]), **fields} if collapse else fields


def algo_label(name: Any) -> str:
    """How the registry names algorithm ``name`` in text (``CrossQ``, ``DQN-grid``)."""
    from helmsman.algos import ALGORITHMS

    return ALGORITHMS[name].config.label if name in ALGORITHMS else str(name).upper()


def _setting_config(run: RunData) -> dict[str, Any]:
    return {"algo": run.algo, **{k: v for k, v in run.config.items() if k not in BOOKKEEPING}}


def format_value(value: Any) -> str:
    """Short text for a config value: ``0.0003``, ``64x64``, ``true``, ``none``."""
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "none"
    if isinstance(value, (list, tuple)):
        return "x".join(format_value(v) for v in value)
    return repr(value) if isinstance(value, float) else str(value)


def _num(v: float) -> str:
    return f"{v:,.1f}" if abs(v) >= 10 else f"{v:.3g}"


# -- the report ------------------------------------------------------------------------------------
@dataclass
class Report:
    """A written report: its per-setting table (Markdown), per-setting numbers, files, notes, and
    the comparison sections (``(heading, Markdown)``: the aggregate over normalized scores and
    the probability of improvement, where the runs allow them)."""

    table: str
    settings: list[dict[str, Any]]
    files: list[Path]
    notes: list[str]
    sections: list[tuple[str, str]] = field(default_factory=list)


def make_table(summaries: Sequence[dict[str, Any]], metric: str,
               confidence: float = CONFIDENCE) -> str:
    """The Markdown table of per-setting final-value statistics, with the mean ``eval/action_jerk``
    at the same evaluation where every setting's runs logged it."""
    jerk = all(s.get("action_jerk") is not None for s in summaries)
    pct = f"{100 * confidence:g}%"
    lines = [
        f"| setting | runs | mean {metric} | median | IQM | IQM {pct} CI | mean {pct} CI |"
        + (f" mean {JERK} |" if jerk else ""),
        "|---|---:|---:|---:|---:|---:|---:|" + ("---:|" if jerk else ""),
    ]
    for s in summaries:
        lines.append(
            f"| {s['label']} | {s['n']} | {_num(s['mean'])} | {_num(s['median'])} "
            f"| {_num(s['iqm'])} | [{_num(s['iqm_ci'][0])}, {_num(s['iqm_ci'][1])}] "
            f"| [{_num(s['mean_ci'][0])}, {_num(s['mean_ci'][1])}] |"
            + (f" {s['action_jerk']:.3g} |" if jerk else "")
        )
    return "\n".join(lines)


def report(paths: Sequence[str | os.PathLike], out: str | os.PathLike,
           x: Literal["steps", "wall_time"] = "steps", metric: str = "eval/return", *,
           boot: Bootstrap | None = None,
           normalize: str | Mapping[str, tuple[float, float]] | None = None) -> Report:
    """Write ``learning_curves.png``, ``performance_profiles.png``, ``report.md`` and
    ``report.json`` for the runs under ``paths``.

    ``boot``: the bootstrap's resamples, seed and coverage (10,000 resamples, seed 0, 95% by
    default). ``normalize``: each env's ``(random, expert)`` reference scores, or the
    ``--normalize`` text that :func:`helmsman.tools.stats.parse_references` reads.
    """
    from helmsman.tools.stats import backend, references

    if x not in ("steps", "wall_time"):
        raise HelmsmanError(f"unknown x axis {x!r}; use steps or wall_time.")
    boot = boot or Bootstrap(TABLE_REPS, SEED)
    refs = references(normalize)
    runs, notes = _load_runs(paths, metric, x)
    settings = group_runs(runs)
    if refs is not None:
        from helmsman.tools.compare import check_references

        check_references(settings, refs)
    summaries = [s.summary(boot) for s in settings]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    title = _title(settings)
    png = out / "learning_curves.png"
    notes += _plot(settings, png, x, metric, title)
    compared = _compare(settings, refs, boot, metric, out / "performance_profiles.png")
    notes += compared.notes

    table = make_table(summaries, metric, boot.confidence)
    md = [f"# Report: {title}", "", f"Final {metric} per setting (the last value each run logged).",
          "", table, "", f"![learning curves]({png.name})", ""]
    for heading, body in compared.sections:
        md += [f"## {heading}", "", body, ""]
    md += ["## How these are computed", "", _method_text(), ""]
    if notes:
        md += ["## Notes", "", *[f"- {n}" for n in notes], ""]
    (out / "report.md").write_text("\n".join(md))
    payload = {
        "metric": metric, "x": x, "final": f"last {metric} of each run",
        "confidence": boot.confidence,
        "bootstrap": {"method": "percentile, stratified by env (rliable's StratifiedBootstrap)",
                      "reps": boot.reps, "seed": boot.seed, "compare_reps": boot.compare_reps,
                      "curve_reps": CURVE_REPS, "backend": backend(boot.use_rliable)},
        "iqm": "25% trimmed mean, whole runs dropped (rliable's aggregate_iqm)",
        "references": None if refs is None else {k: list(v) for k, v in refs.items()},
        "settings": summaries, **compared.payload, "notes": notes,
    }
    (out / "report.json").write_text(json.dumps(payload, indent=2))
    files = [png, *compared.files, out / "report.md", out / "report.json"]
    return Report(table, summaries, files, notes, compared.sections)


def _title(settings: Sequence[Setting]) -> str:
    """``SAC on Pendulum-v1``: the algorithm and env every setting shares, else ``runs``."""
    shared = {k: settings[0].config.get(k) for k in ("algo", "env")
              if len({s.config.get(k) for s in settings}) == 1}
    parts = (([algo_label(shared["algo"])] if "algo" in shared else [])
             + ([str(shared["env"])] if "env" in shared else []))
    return " on ".join(parts) or "runs"


@dataclass
class _Compared:
    sections: list[tuple[str, str]] = field(default_factory=list)
    payload: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)


def _compare(settings: Sequence[Setting], refs: Mapping[str, tuple[float, float]] | None,
             boot: Bootstrap, metric: str, png: Path) -> _Compared:
    """The report's method comparisons (see :mod:`helmsman.tools.compare`): the aggregate over
    normalized scores, or the sentence why there is none; the probability of improvement
    between methods; the performance profiles."""
    from helmsman.tools import compare

    found = compare.methods(settings)
    done = _Compared()
    envs = list(dict.fromkeys(str(s.config.get("env")) for s in settings))
    if refs is not None:
        rows, notes = compare.aggregate_rows(found, refs, boot)
        done.notes += notes
        done.payload["aggregate"] = rows
        if rows:
            done.sections.append(("Aggregate over normalized scores", (
                "Scores normalized by the reference scores, (x - random) / (expert - random); "
                "rliable's estimators over each method's runs and envs:\n\n"
                + compare.aggregate_table(rows, boot.confidence))))
    elif len(envs) > 1:
        done.notes.append(
            f"The runs span {len(envs)} envs ({', '.join(envs)}) whose returns have different "
            "scales, so they are not aggregated; pass --normalize ENV=RANDOM:EXPERT,... (or a "
            ".json/.toml file of {env: [random, expert]}) to aggregate normalized scores.")
    rows, notes = compare.improvement_rows(found, boot)
    done.notes += notes
    done.payload["probability_of_improvement"] = rows
    if rows:
        done.sections.append(("Probability of improvement", (
            "P(X > Y): the chance that a run of X beats a run of Y on the same env (ties half), "
            "averaged over the envs both ran:\n\n"
            + compare.improvement_table(rows, boot.confidence))))
    panels = compare.profile_panels(found, refs, metric)
    if panels:
        done.files.append(compare.plot_profiles(panels, png, boot))
        done.sections.append(("Performance profiles", f"![performance profiles]({png.name})"))
    return done


def _load_runs(paths: Sequence[str | os.PathLike], metric: str,
               x: Literal["steps", "wall_time"]) -> tuple[list[RunData], list[str]]:
    """The runs under ``paths`` that logged ``metric``, and notes on those left out or cut short."""
    notes: list[str] = []
    runs = []
    for path in find_runs(paths):
        try:
            run = load_run(path, metric, x)
        except HelmsmanError as exc:  # one damaged run does not sink the report
            notes.append(f"{exc}; left out.")
            continue
        if run is None:
            notes.append(f"{path} has no {metric} rows; left out.")
        else:
            runs.append(run)
    if not runs:
        raise HelmsmanError(
            f"none of the run folders under {', '.join(map(str, paths))} logged {metric!r}."
        )
    notes += [f"{r.path} stopped at step {r.final_step:,} of {int(r.config.get('steps', 0)):,}; "
              "its final value is its last one." for r in runs if not r.complete]
    return runs, notes


def _plot(settings: Sequence[Setting], png: Path, x: str, metric: str, title: str) -> list[str]:
    """Mean curves with bootstrap bands into ``png`` (Agg canvas: no display, no global backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    envs = list(dict.fromkeys(str(st.config.get("env")) for st in settings))  # one panel per env
    rows, cols = -(-len(envs) // 3), min(len(envs), 3)
    fig = Figure(figsize=(7.5 if len(envs) == 1 else 5.0 * cols, 4.5 * rows), layout="constrained")
    FigureCanvasAgg(fig)
    notes = []
    for i, env in enumerate(envs):
        ax = fig.add_subplot(rows, cols, i + 1)
        for st in (st for st in settings if str(st.config.get("env")) == env):
            curve = st.curve()
            if curve is None:
                notes.append(f"{st.label}: its runs share no {x} range, so it has no curve.")
                continue
            grid, mean, low, high = curve
            (line,) = ax.plot(grid, mean, label=f"{st.label} (n={len(st.runs)})",
                              marker="o" if grid.size < 3 else None)
            ax.fill_between(grid, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
        wall = "wall time (s since each run's first logged row)"
        ax.set_xlabel("environment steps" if x == "steps" else wall)
        ax.set_ylabel(f"{metric} (mean, 95% bootstrap CI)")
        ax.set_title(title if len(envs) == 1 else env)
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize="small")
    if len(envs) > 1:
        fig.suptitle(title)
    fig.savefig(png, dpi=120)
    return notes


def _method_text() -> str:
    """The module docstring's account of the method, for report.md."""
    return (__doc__ or "").split("arXiv 2108.13264):", 1)[-1].strip()


__all__ = ["BOOKKEEPING", "Report", "bootstrap_ci", "find_runs", "format_value", "group_runs",
           "iqm", "report"]
