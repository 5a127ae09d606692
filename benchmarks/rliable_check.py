"""helmsman's statistics against rliable's: rliable's published example, the largest differences
of the point estimates and intervals on random score matrices, and the time of each.

Needs rliable (``pip install -e ".[stats]"``).

    python -m benchmarks.rliable_check --out benchmarks/out/rliable_check.json
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import tyro

from benchmarks.common import args_record, run_main, write_json
from helmsman.tools import stats
from helmsman.tools.report import markdown_table
from helmsman.tools.stats import Bootstrap


@dataclass(frozen=True)
class Args:
    out: str = "benchmarks/out/rliable_check.json"
    """JSON file for the results (a Markdown table is printed too)."""
    reps: int = 10_000
    """Bootstrap resamples of the aggregate intervals (the report's default)."""
    seed: int = 0
    """Seed of the bootstrap and of the random score matrices."""


SHAPES = ((10, 1), (5, 16), (7, 3), (25, 4))


def published() -> list[list[object]]:
    """rliable's tests/rliable/metrics_test.py: its score matrices and the numbers it asserts."""
    _, metrics = stats.rliable_modules() or (None, None)
    x = np.array([[1, 2], [2, 2], [1, 1], [2, 1]])
    y = np.array([[1, 1], [2, 2], [3, 3]])
    rows = []
    for name, scores, want in (("x", x, 1.5), ("y", y, 2.0)):
        ours = stats.aggregate(scores)
        rows.append([f"IQM, mean, median of rliable's {name}", want,
                     ", ".join(f"{v:g}" for v in ours[:3]),
                     f"{metrics.aggregate_iqm(scores):g}"])
    rows.append(["P(x > y)", "1/3", f"{stats.probability_of_improvement(x, y):.15f}",
                 f"{metrics.probability_of_improvement(x, y):.15f}"])
    return rows


def timed(fn, *args) -> tuple[stats.Estimate, float]:
    start = time.perf_counter()
    est = fn(*args)
    return est, time.perf_counter() - start


def compare(args: Args) -> list[list[object]]:
    """Per shape: the largest |helmsman - rliable| of the points and bounds, and both times."""
    rng = np.random.default_rng(args.seed)
    rows = []
    for shape in SHAPES:
        x = rng.normal(size=shape)
        y = rng.normal(size=shape) + 0.2
        for what, fn, inputs, reps in (("aggregate", stats.aggregate_interval, (x,), args.reps),
                                       ("P(X > Y)", stats.improvement_interval, (x, y),
                                        min(args.reps, stats.COMPARE_REPS))):
            ours, t_ours = timed(fn, *inputs, Bootstrap(args.reps, args.seed))
            theirs, t_theirs = timed(fn, *inputs, Bootstrap(args.reps, args.seed,
                                                             use_rliable=True))
            rows.append([f"{what} {shape[0]}x{shape[1]}", reps,
                         float(np.max(np.abs(ours.point - theirs.point))),
                         float(max(np.max(np.abs(ours.low - theirs.low)),
                                   np.max(np.abs(ours.high - theirs.high)))),
                         round(t_ours, 3), round(t_theirs, 3)])
    return rows


def main() -> None:
    args = tyro.cli(Args)
    if stats.rliable_modules() is None:
        raise SystemExit("rliable does not import; pip install -e '.[stats]'.")
    first = published()
    second = compare(args)
    print(markdown_table(["check", "published", "helmsman", "rliable"], first))
    print()
    print(markdown_table(["statistic, runs x envs", "reps", "max point diff", "max CI bound diff",
                          "helmsman s", "rliable s"], second))
    write_json(args.out, {"args": args_record(args), "published": first, "compare": second})


if __name__ == "__main__":
    run_main(main)
