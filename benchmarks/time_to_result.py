"""Time to a result (issue 17): the wall clock from the start of a run until its deterministic
evaluation first reaches the env's threshold, and its return at fixed wall-clock budgets.

The default command (CrossQ with its ``mujoco`` preset and nothing else: ``--compile auto``,
``--precision auto``) on 3 seeds beside sb3-contrib CrossQ with the same settings on seed 0; then
helmsman's forced fastest recipe (bf16 products and ``--compile``) on 3 seeds (and the recipe
without ``--compile``, measured before it, at the end of the plan), helmsman SAC and
Stable-Baselines3 SAC on seed 0; on
HalfCheetah-v5, Hopper-v5, Walker2d-v5 and Ant-v5. Each job runs in resumable chunks of
``--eval-every`` env steps (the sample-efficiency harness's runners:
``benchmarks.sample_efficiency``) until its wall time (learning and evaluations, one torch thread,
two jobs at a time) passes ``--budget-min``; jobs run in pairs, helmsman beside its peer, so both
see the same load.

    python -m benchmarks.time_to_result run --jobs 2 --only HalfCheetah
    python -m benchmarks.time_to_result report          # tables, and return-vs-wall-time plots

A job that ended at a smaller ``--budget-min`` goes on from its checkpoint when rerun with a larger
one.
"""

from __future__ import annotations

import fnmatch
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from benchmarks import sample_efficiency
from benchmarks.common import end_workers_with_the_driver, machine, run_main
from benchmarks.sample_efficiency import Job, load_progress, out_of_time, run_job
from helmsman.tools.report import markdown_table

THRESHOLDS = {
    "HalfCheetah-v5": 7_000.0,
    "Hopper-v5": 2_800.0,
    "Walker2d-v5": 3_000.0,
    "Ant-v5": 3_000.0,
}
BUDGETS_MIN = (10, 20, 40)
DEFAULT = ("crossq", "")  # the default command: CrossQ with the env's preset, compile and
# precision auto (bf16 + compile on bf16 hardware, float32 + compile on AVX2)
FASTEST = ("crossq", "bf16c")  # helmsman's fastest recipe: (algorithm, sample_efficiency variant)
EARLIER = ("crossq", "bf16")  # the fastest recipe before --compile, kept in the tables beside it
RECIPES = (DEFAULT, FASTEST)  # whose 3-seed mean time the report states


def plan(seeds: int = 3) -> list[Job]:
    """Per env: the default command beside sb3-contrib CrossQ (seed 0), then its other seeds;
    then per env helmsman's forced fastest recipe, helmsman SAC beside SB3 SAC (seed 0), and the
    recipe's other seeds; pairs stay adjacent so two jobs at a time run side by side."""
    jobs = []
    for env in THRESHOLDS:
        jobs += [Job("helmsman", DEFAULT[0], env, 0, DEFAULT[1]), Job("sb3", "crossq", env, 0)]
        jobs += [Job("helmsman", DEFAULT[0], env, s, DEFAULT[1]) for s in range(1, seeds)]
    for env in THRESHOLDS:
        jobs += [
            Job("helmsman", *FASTEST[:1], env, 0, FASTEST[1]),
            Job("helmsman", "sac", env, 0),
            Job("sb3", "sac", env, 0),
        ]
        jobs += [Job("helmsman", *FASTEST[:1], env, s, FASTEST[1]) for s in range(1, seeds)]
    for env in THRESHOLDS:
        jobs += [Job("helmsman", *EARLIER[:1], env, s, EARLIER[1]) for s in range(seeds)]
    return jobs


def timeline(progress: dict) -> list[tuple[float, int, float]]:
    """``(cumulative wall s, env step, eval return)`` after each evaluated chunk (a chunk whose time
    a kill lost counts as the mean of the known ones; a chunk a kill cut short before its
    evaluation adds its time but no point)."""
    known = [c["wall_s"] for c in progress["chunks"] if c["wall_s"] is not None]
    fill = sum(known) / max(len(known), 1)
    out, wall = [], 0.0
    for c in progress["chunks"]:
        wall += c["wall_s"] if c["wall_s"] is not None else fill
        if c["eval_return"] is not None:
            out.append((wall, c["step"], c["eval_return"]))
    return out


def first_at(points: list[tuple[float, int, float]], threshold: float) -> float | None:
    return next((w for w, _, r in points if r >= threshold), None)


def at_budget(
    points: list[tuple[float, int, float]], seconds: float, complete: bool
) -> float | None:
    """The last evaluation within ``seconds`` of wall time; None before the first one, or when the
    job has not run that long (unless it is ``complete``: it ran all its env steps sooner)."""
    if not points or (points[-1][0] < seconds and not complete):
        return None
    within = [r for w, _, r in points if w <= seconds]
    return within[-1] if within else None


def label(job: Job) -> str:
    lib = (
        "sb3-contrib"
        if job.lib == "sb3" and job.algo == "crossq"
        else "SB3"
        if job.lib == "sb3"
        else "helmsman"
    )
    return f"{lib} {job.kind}"


def report(root: Path, jobs: list[Job], out: Path | None, steps: int) -> str:
    lines = [machine(), ""]
    for env, threshold in THRESHOLDS.items():
        rows, series = [], []
        for job in (j for j in jobs if j.env == env):
            progress = load_progress(root / job.name)
            points = timeline(progress)
            if not points:
                continue
            first = first_at(points, threshold)
            complete = progress["done"] and points[-1][1] >= steps
            budgets = [at_budget(points, 60 * m, complete) for m in BUDGETS_MIN]
            rows.append(
                [
                    label(job),
                    job.seed,
                    "-" if first is None else f"{first / 60:.1f}",
                    *("-" if b is None else f"{b:.0f}" for b in budgets),
                    f"{points[-1][1]:,}",
                    f"{points[-1][0] / 60:.1f}",
                ]
            )
            series.append((label(job), job.seed, points))
        if not rows:
            continue
        lines += [f"**{env}** (threshold {threshold:,.0f})", ""]
        lines.append(
            markdown_table(
                [
                    "run",
                    "seed",
                    f"min to >= {threshold:,.0f}",
                    *(f"return at {m} min" for m in BUDGETS_MIN),
                    "env steps done",
                    "wall min done",
                ],
                rows,
            )
        )
        for recipe in RECIPES:
            name = label(Job("helmsman", recipe[0], env, 0, recipe[1]))
            times = [first_at(p, threshold) for n, _, p in series if n == name]
            if not times:
                continue
            reached = [t for t in times if t is not None]
            mean = (f"{np.mean(reached) / 60:.1f} min" if len(reached) == len(times)
                    else f"{len(times) - len(reached)} seed(s) not yet")
            lines.append(f"\n{name}, {len(times)} seed(s): mean time to the threshold {mean}.")
        lines.append("")
        if out is not None:
            plot(env, threshold, series, out / f"time_to_result-{env}.png")
            lines += [f"![{env}](time_to_result-{env}.png)", ""]
    return "\n".join(lines)


def plot(env: str, threshold: float, series: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, seed, points in series:
        ax.plot([w / 60 for w, _, _ in points], [r for _, _, r in points], marker=".",
                label=f"{name} s{seed}")
    ax.axhline(threshold, color="grey", ls="--", lw=0.8)
    for m in BUDGETS_MIN:
        ax.axvline(m, color="grey", ls=":", lw=0.6)
    ax.set(xlabel="wall time (min)", ylabel="deterministic eval return", title=env)
    ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@dataclass(frozen=True)
class Matrix(sample_efficiency.Matrix):
    root: str = "benchmarks/out/time_to_result"
    """Folder of the job folders."""
    steps: int = 1_000_000
    """Env steps at most per job (and its replay capacity); the wall budget ends a job first."""
    eval_every: int = 5_000
    """Env steps per chunk; each chunk ends with a 10-episode evaluation and a checkpoint."""
    budget_min: float = 40.0
    """Wall-clock budget per job, minutes (learning and evaluations)."""

    def jobs_matching(self) -> list[Job]:
        return [j for j in plan(self.seeds) if fnmatch.fnmatch(j.name, f"*{self.only}*")]


@dataclass(frozen=True)
class RunArgs(Matrix, sample_efficiency.RunArgs):
    """Run (or resume) the jobs not done yet, in the order of plan()."""


@dataclass(frozen=True)
class ReportArgs(Matrix):
    """Print the tables; write the plots (and report.md) into --out."""

    out: str = "benchmarks/out/time_to_result/report"
    """Folder for report.md and the PNG plots."""


def main() -> None:
    args = tyro.extras.subcommand_cli_from_dict({"run": RunArgs, "report": ReportArgs},
                                                description=__doc__,
                                                prog="python -m benchmarks.time_to_result")
    root, jobs = Path(args.root), args.jobs_matching()
    if isinstance(args, ReportArgs):
        out = Path(args.out)
        text = report(root, jobs, out, args.steps)
        (out / "report.md").write_text(text + "\n")
        print(text)
        return
    todo = [
        j
        for j in jobs
        if not load_progress(root / j.name)["done"]
        or not out_of_time(load_progress(root / j.name), 60.0 * args.budget_min)
    ]
    print(f"{len(todo)} of {len(jobs)} jobs to run, {args.jobs} at a time", flush=True)
    context = multiprocessing.get_context("spawn")
    n = len(todo)
    with ProcessPoolExecutor(args.jobs, mp_context=context, max_tasks_per_child=1) as pool:
        end_workers_with_the_driver(pool)
        for line in pool.map(
            run_job,
            todo,
            [root] * n,
            [args.steps] * n,
            [args.eval_every] * n,
            [60.0 * args.budget_min] * n,
        ):
            print(line, flush=True)


if __name__ == "__main__":
    run_main(main)
