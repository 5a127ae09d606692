"""The statistics papers publish with rliable: IQM, mean, median and optimality gap with stratified
bootstrap confidence intervals, probability of improvement, performance profiles, and the
reference scores that put returns of different envs on one scale.

Agarwal et al. 2021 ("Deep RL at the Edge of the Statistical Precipice", arXiv 2108.13264) and
their library ``rliable`` define the estimators over a ``[runs, tasks]`` score matrix (a task is
an env here):

- IQM: ``scipy.stats.trim_mean(scores, 0.25, axis=None)``, the mean of the flattened scores
  after dropping ``int(0.25 * N)`` whole values from each end (rliable's ``aggregate_iqm``). With
  10 runs on one env, the 3rd and 8th run count fully and the 1st, 2nd, 9th and 10th not at all.
- mean: the mean over tasks of each task's mean over runs; median: the median over tasks of
  those means (with one env it is the mean); optimality gap: ``1 - mean(min(scores, 1))``, how
  far the runs fall short of the expert score, so it needs normalized scores.
- Confidence intervals: rliable's ``StratifiedBootstrap`` resamples the runs of each task with
  replacement (tasks are strata, never mixed) and takes the percentile interval of the
  statistic over the resamples (arch's ``conf_int(method="percentile")``). rliable draws its
  resamples from NumPy's global legacy generator, so a seed is set on that generator around each
  call (and the caller's state put back): ``np.random.seed(seed)``, then one
  ``get_interval_estimates`` call for one set of runs. Each set gets its own call, so adding a
  set to a report does not move another set's interval.
- Probability of improvement P(X > Y): per task the Mann-Whitney U of X's runs over Y's, divided
  by ``n_x * n_y`` (ties count half), averaged over tasks; its interval resamples X's and Y's runs
  independently (rliable's ``StratifiedIndependentBootstrap``). It compares ranks within each
  task, so it needs no normalization.
- Performance profile: the fraction of all runs (and tasks) whose score exceeds each threshold
  tau, with pointwise bootstrap bands (rliable's ``create_performance_profile``).

This module's own implementation runs the same formulas on the same draws (NumPy's legacy
``RandomState(seed)``, one ``choice(n_runs, (n_runs, n_tasks))`` per resample and argument, in
rliable's order), so its numbers are rliable's (the point estimates to the bit, the intervals
to rounding: ``tests/test_stats.py`` holds it to rliable's on the same inputs and seed). It is
the default because rliable's bootstrap calls its statistic once per resample in Python (with
SciPy's Mann-Whitney test for each env of each resample of the probability of improvement),
which makes a report of a few settings take tens of seconds, where reducing each chunk of
resamples at once takes a fraction of one; it needs NumPy alone (no SciPy, no arch).
``Bootstrap(use_rliable=True)`` (``helmsman report --rliable``) has rliable itself compute every
number instead (``pip install 'helmsman[stats]'``).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from helmsman.errors import HelmsmanError

CONFIDENCE = 0.95
ESTIMATORS = ("iqm", "mean", "median", "optimality_gap")
"""The aggregate estimators, in the order :func:`aggregate` returns them."""
COMPARE_REPS = 2_000
"""Resamples of the probability of improvement and of the profiles' bands at most: rliable's
default for profiles, and what its paper's notebook uses for the probability of improvement."""
PROFILE_POINTS = 101
INSTALL = "pip install 'helmsman[stats]'"


# -- the estimators on one score matrix -----------------------------------------------------------
def trim_mean25(scores: Any) -> float:
    """``scipy.stats.trim_mean(scores, 0.25, axis=None)`` step for step (the same partition and
    mean, so the same bits): whole values are trimmed, ``int(0.25 * N)`` from each end."""
    a = np.asarray(scores).ravel()
    if a.size == 0:
        raise ValueError("the IQM of no values is undefined")
    low = int(0.25 * a.size)
    high = a.size - low
    kept = np.partition(a, (low, high - 1))[low:high]
    return float(np.mean(kept.astype(np.float64, copy=False)))


def aggregate(scores: Any, gamma: float = 1.0) -> np.ndarray:
    """``[iqm, mean, median, optimality gap]`` of a ``[runs, tasks]`` matrix, as rliable's
    ``aggregate_iqm``, ``aggregate_mean``, ``aggregate_median`` and
    ``aggregate_optimality_gap`` compute them."""
    x = _matrix(scores)
    task_means = np.mean(x, axis=0, keepdims=False)
    return np.array([trim_mean25(x), np.mean(task_means, axis=0), np.median(task_means, axis=0),
                     gamma - np.mean(np.minimum(x, gamma))])


def probability_of_improvement(x: Any, y: Any) -> float:
    """P(X > Y) averaged over tasks: per task the share of (x run, y run) pairs that X wins, a tie
    counting half (the Mann-Whitney U over ``n_x * n_y``, as rliable computes it with SciPy)."""
    x, y = _matrix(x), _matrix(y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"x has {x.shape[1]} tasks and y {y.shape[1]}; they must be the same")
    per_task = []
    for task in range(x.shape[1]):
        a, b = x[:, task], y[:, task]
        if np.array_equal(a, b):
            per_task.append(0.5)
            continue
        wins = np.sum(a[:, None] > b[None, :]) + 0.5 * np.sum(a[:, None] == b[None, :])
        per_task.append(wins / (a.size * b.size))
    return float(np.mean(per_task))


def score_distribution(scores: Any, taus: Any) -> np.ndarray:
    """The performance profile: for each ``tau``, the fraction of all scores above it."""
    x = _matrix(scores)
    return np.array([np.mean(x > tau) for tau in np.asarray(taus, dtype=float)])


def _matrix(scores: Any) -> np.ndarray:
    x = np.asarray(scores, dtype=float)
    if x.ndim != 2 or x.size == 0:
        raise ValueError(f"scores must be a non-empty [runs, tasks] matrix, not shape {x.shape}")
    return x


# -- the backend ----------------------------------------------------------------------------------
_RLIABLE: dict[str, Any] = {}


def rliable_modules() -> tuple[Any, Any] | None:
    """``(rliable.library, rliable.metrics)``, or None when rliable is missing or fails to import
    (an arch older than the installed pandas, say): the report then uses the fallback."""
    if "modules" not in _RLIABLE:
        try:
            from rliable import library, metrics
        except Exception as exc:  # any import failure: the fallback computes the same numbers
            _RLIABLE["modules"], _RLIABLE["error"] = None, f"{type(exc).__name__}: {exc}"
        else:
            _RLIABLE["modules"] = (library, metrics)
    return _RLIABLE["modules"]


def backend(use_rliable: bool = False) -> str:
    """What computes the numbers: ``rliable X.Y.Z`` or helmsman's implementation."""
    if use_rliable and rliable_modules() is not None:
        from importlib.metadata import version

        return f"rliable {version('rliable')}"
    return "helmsman (rliable's estimators and draws)"


@contextmanager
def global_seed(seed: int) -> Iterator[None]:
    """Seed NumPy's global legacy generator (rliable draws from it) and restore it afterwards."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


# -- interval estimates ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Bootstrap:
    """How the intervals are drawn: resamples, seed, coverage, and whether rliable draws them."""

    reps: int = 10_000
    seed: int = 0
    confidence: float = CONFIDENCE
    use_rliable: bool = False
    """Have rliable itself compute the numbers (it must import); else this module's
    implementation, which draws the same resamples and gives the same numbers, much faster."""

    def __post_init__(self) -> None:
        if self.reps < 1:
            raise HelmsmanError(f"--reps {self.reps} makes no bootstrap; pass 1 or more "
                                "(rliable's default is 50000).")
        if not 0.0 < self.confidence < 1.0:
            raise HelmsmanError(f"a confidence of {self.confidence} is not a probability "
                                "strictly between 0 and 1; pass 0.95, say.")

    @property
    def compare_reps(self) -> int:
        return min(self.reps, COMPARE_REPS)

    def rliable(self) -> tuple[Any, Any] | None:
        """rliable's modules where :attr:`use_rliable` asks for them (a :class:`HelmsmanError`
        when rliable does not import), else None."""
        if not self.use_rliable:
            return None
        modules = rliable_modules()
        if modules is None:
            error = _RLIABLE.get("error", "")
            why = ("is not installed" if "No module named 'rliable'" in error
                   else f"failed to import ({error})")
            raise HelmsmanError(f"--rliable needs rliable, which {why}; {INSTALL}, or leave out "
                                "--rliable: helmsman's implementation draws the same resamples.")
        return modules


@dataclass(frozen=True)
class Estimate:
    """Point estimates and their interval bounds, one entry per statistic."""

    point: np.ndarray
    low: np.ndarray
    high: np.ndarray


def aggregate_interval(scores: Any, boot: Bootstrap) -> Estimate:
    """:func:`aggregate` of a ``[runs, tasks]`` matrix with stratified bootstrap intervals: one
    ``rliable.library.get_interval_estimates`` call (or the fallback's same computation)."""
    x = _matrix(scores)
    modules = boot.rliable()
    if modules is None:
        return _fallback([x], aggregate, _aggregate_many, boot, boot.reps)
    library, metrics = modules

    def func(s: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(s), metrics.aggregate_mean(s),
                         metrics.aggregate_median(s), metrics.aggregate_optimality_gap(s)])

    with global_seed(boot.seed):
        point, ci = library.get_interval_estimates(
            {"x": x}, func, reps=boot.reps, confidence_interval_size=boot.confidence)
    return Estimate(np.asarray(point["x"], dtype=float), ci["x"][0], ci["x"][1])


def improvement_interval(x: Any, y: Any, boot: Bootstrap) -> Estimate:
    """P(X > Y) with its interval (``boot.compare_reps`` independent resamples of X and Y)."""
    x, y = _matrix(x), _matrix(y)
    modules = boot.rliable()
    if modules is None:
        return _fallback([x, y], lambda a, b: np.array([probability_of_improvement(a, b)]),
                         _improvement_many, boot, boot.compare_reps)
    library, metrics = modules
    with global_seed(boot.seed):
        point, ci = library.get_interval_estimates(
            {"x,y": [x, y]}, metrics.probability_of_improvement, reps=boot.compare_reps,
            confidence_interval_size=boot.confidence)
    return Estimate(np.atleast_1d(np.asarray(point["x,y"], dtype=float)),
                    np.atleast_1d(ci["x,y"][0]), np.atleast_1d(ci["x,y"][1]))


def profile_interval(scores: Any, taus: Any, boot: Bootstrap) -> Estimate:
    """The performance profile at ``taus`` with pointwise bands (``boot.compare_reps``)."""
    x, taus = _matrix(scores), np.asarray(taus, dtype=float)
    modules = boot.rliable()
    if modules is None:
        return _fallback([x], lambda s: score_distribution(s, taus),
                         lambda s: (s.reshape(s.shape[0], -1, 1) > taus).mean(axis=1),
                         boot, boot.compare_reps)
    library, _ = modules
    with global_seed(boot.seed):
        point, ci = library.create_performance_profile(
            {"x": x}, taus, reps=boot.compare_reps, confidence_interval_size=boot.confidence)
    return Estimate(np.asarray(point["x"], dtype=float), ci["x"][0], ci["x"][1])


def _fallback(arrays: Sequence[np.ndarray], one: Callable[..., np.ndarray],
              many: Callable[..., np.ndarray], boot: Bootstrap, reps: int) -> Estimate:
    """The percentile interval of ``one`` over ``reps`` stratified resamples of ``arrays``, drawn
    as rliable draws them; ``many`` computes the statistic for a chunk ``[c, runs, tasks]``."""
    point = np.atleast_1d(np.asarray(one(*arrays), dtype=float))
    results = np.zeros((reps, point.size))
    rng = np.random.RandomState(boot.seed)
    # bound the temporaries: a chunk of resamples of all arrays (their pairs, for two arrays)
    size = math.prod(a.shape[0] for a in arrays) * arrays[0].shape[1]
    chunk = max(1, 4_000_000 // max(size, 1))
    for start in range(0, reps, chunk):
        count = min(chunk, reps - start)
        draws = [[rng.choice(a.shape[0], a.shape, replace=True) for a in arrays]
                 for _ in range(count)]
        tasks = np.arange(arrays[0].shape[1])
        samples = [a[np.stack([d[i] for d in draws]), tasks]  # [count, runs, tasks]: per task
                   for i, a in enumerate(arrays)]  # the runs of that task, as rliable resamples
        results[start:start + count] = np.asarray(many(*samples)).reshape(count, point.size)
    alpha = (1.0 - boot.confidence) / 2  # arch's two-sided percentile interval
    low, high = np.percentile(results, [100 * alpha, 100 * (1.0 - alpha)], axis=0)
    return Estimate(point, low, high)


def _aggregate_many(s: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """:func:`aggregate` of each of ``s``'s ``[runs, tasks]`` resamples: ``[c, 4]``."""
    flat = s.reshape(s.shape[0], -1)
    low = int(0.25 * flat.shape[1])
    high = flat.shape[1] - low
    iqm = np.partition(flat, (low, high - 1), axis=1)[:, low:high].mean(axis=1)
    task_means = s.mean(axis=1)
    og = gamma - np.minimum(flat, gamma).mean(axis=1)
    return np.stack([iqm, task_means.mean(axis=1), np.median(task_means, axis=1), og], axis=1)


def _improvement_many(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """:func:`probability_of_improvement` of each pair of resamples, ``[c, n_x, m]`` and
    ``[c, n_y, m]``."""
    a, b = x[:, :, None, :], y[:, None, :, :]
    wins = (a > b).sum(axis=(1, 2)) + 0.5 * (a == b).sum(axis=(1, 2))  # [c, m]
    return (wins / (x.shape[1] * y.shape[1])).mean(axis=1)


# -- reference scores -----------------------------------------------------------------------------
References = Mapping[str, tuple[float, float]]
"""Each env's ``(random, expert)`` scores: a normalized score is ``(x - random) / (expert -
random)``, so 0 is the random policy's and 1 the expert's."""


def parse_references(spec: str) -> dict[str, tuple[float, float]]:
    """``--normalize``: a ``.json`` or ``.toml`` file mapping each env to ``[random, expert]`` (or
    to ``{random = .., expert = ..}``), or inline ``ENV=RANDOM:EXPERT`` pairs joined by commas."""
    path = Path(spec)
    if path.suffix.lower() in (".json", ".toml"):
        table = _read_reference_file(path)
    else:
        table = {}
        for item in filter(None, (s.strip() for s in spec.split(","))):
            env, sep, pair = item.rpartition("=")
            random, colon, expert = pair.partition(":")
            if not (sep and env and colon):
                raise HelmsmanError(
                    f"--normalize {item!r} is not ENV=RANDOM:EXPERT; write it as, say, "
                    "Pendulum-v1=-1200:-150 (pairs joined by commas), or give a .json/.toml file.")
            table[env.strip()] = [random, expert]
    if not table:
        raise HelmsmanError("--normalize names no env; pass ENV=RANDOM:EXPERT pairs or a file.")
    return {str(env): _reference(str(env), value) for env, value in table.items()}


def references(value: str | Mapping[str, Any] | None) -> dict[str, tuple[float, float]] | None:
    """Validated reference scores from ``--normalize`` text (:func:`parse_references`) or from a
    mapping of env to ``(random, expert)``; None stays None."""
    if value is None:
        return None
    if isinstance(value, str):
        return parse_references(value)
    return {str(env): _reference(str(env), v) for env, v in value.items()}


def _read_reference_file(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise HelmsmanError(f"--normalize file {str(path)!r} does not exist; pass a .json or .toml "
                            "file of {env: [random, expert]}.")
    try:
        if path.suffix.lower() == ".json":
            table = json.loads(path.read_text())
        else:
            if sys.version_info >= (3, 11):
                import tomllib
            else:  # pragma: no cover - Python 3.10
                import tomli as tomllib
            table = tomllib.loads(path.read_text())
    except ValueError as exc:  # json.JSONDecodeError and tomllib.TOMLDecodeError
        raise HelmsmanError(f"{path} is not valid {path.suffix[1:].upper()} ({exc}); fix it to "
                            "map each env to [random, expert].") from None
    if not isinstance(table, dict):
        raise HelmsmanError(f"{path} holds no table; write it as {{env: [random, expert]}}.")
    return table


def _reference(env: str, value: Any) -> tuple[float, float]:
    """One env's ``(random, expert)``, validated."""
    if isinstance(value, Mapping):
        value = [value.get("random"), value.get("expert")]
    try:
        random, expert = (float(v) for v in value)
    except (TypeError, ValueError):
        raise HelmsmanError(f"the reference scores of {env} must be two numbers, random and "
                            f"expert, not {value!r}.") from None
    if not (math.isfinite(random) and math.isfinite(expert)) or random == expert:
        raise HelmsmanError(f"the reference scores of {env} ({random:g}, {expert:g}) must be "
                            "finite and differ; give the random policy's and the expert's.")
    return random, expert


def normalize(scores: Any, reference: tuple[float, float]) -> np.ndarray:
    """``(scores - random) / (expert - random)``."""
    random, expert = reference
    return (np.asarray(scores, dtype=float) - random) / (expert - random)


__all__ = ["Bootstrap", "ESTIMATORS", "Estimate", "aggregate", "aggregate_interval", "backend",
           "improvement_interval", "normalize", "parse_references", "probability_of_improvement",
           "profile_interval", "references", "score_distribution", "trim_mean25"]
