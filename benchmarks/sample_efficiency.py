"""Sample efficiency at 100k env steps on MuJoCo (issue 8): classic SAC, CrossQ and TQC, with
Stable-Baselines3's SAC and sb3-contrib's CrossQ and TQC beside them (seed 0), same settings.

A job is (library, algorithm, env, seed), run in resumable chunks of ``--eval-every`` env steps
in its own folder under ``--root`` (see :func:`run_job`); ``report`` prints the tables, ``list``
each job's state. A file ``HOLD`` in ``--root`` keeps new jobs from starting.

    python -m benchmarks.sample_efficiency run --jobs 2
    python -m benchmarks.sample_efficiency run --only crossq-HalfCheetah-v5 --jobs 2
    python -m benchmarks.sample_efficiency report
"""

from __future__ import annotations

import fnmatch
import json
import multiprocessing
import os
import shutil
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import tyro

from benchmarks.common import SB3Policy, end_workers_with_the_driver, machine, run_main
from helmsman.algos import get
from helmsman.tools.report import markdown_table
from helmsman.training.checkpoints import atomic_write
from helmsman.training.envs import make_env
from helmsman.training.evaluation import evaluate_policy
from helmsman.training.lifecycle import torch_threads
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import EVAL_SEED_OFFSET, RunDir


def code_commit() -> str:
    """The commit of the helmsman source this process imported (a matrix may run from a
    worktree)."""
    import helmsman

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"],
                              cwd=Path(helmsman.__file__).parent, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


CODE_COMMIT = code_commit()
ENVS = ("HalfCheetah-v5", "Hopper-v5")
ALGOS = ("sac", "crossq", "tqc")
IN_SB3 = ("sac", "crossq", "tqc")  # SAC from Stable-Baselines3, the others from sb3-contrib
GOALS = {"HalfCheetah-v5": 7_000.0, "Hopper-v5": 2_800.0}  # the bar, as seed means
ANCHORS = {"HalfCheetah-v5": 6_515.0, "Hopper-v5": 2_613.0}  # Tianshou SAC at 100k, MuJoCo v3


# CrossQ's critic width (the paper's is 2048, ~9x slower per update than 512 on one thread):
# what a narrower or wider critic buys on HalfCheetah, seed 0. TQC's `paper`: the paper's five
# 3x512 critics (preset `mujoco-paper`, ~7x slower per update than the default two 256x256).
VARIANTS = {
    "w256": {"critic_hidden": (256, 256)},
    "w1024": {"critic_hidden": (1024, 1024)},
    "paper": {"preset": "mujoco-paper"},
    "bf16": {"precision": "bf16"},
    "bf16c": {"precision": "bf16", "compile": True},
}


@dataclass(frozen=True)
class Job:
    lib: str
    algo: str
    env: str
    seed: int
    variant: str = ""  # a key of VARIANTS: config overrides on top of the preset

    @property
    def kind(self) -> str:
        return f"{self.algo}-{self.variant}" if self.variant else self.algo

    @property
    def name(self) -> str:
        return f"{self.lib}-{self.kind}-{self.env}-s{self.seed}"


def plan(seeds: int = 3) -> list[Job]:
    """The queue: seed by seed, env by env; sb3-contrib runs seed 0 beside helmsman's twin; the
    CrossQ width variants come after seed 0 (256, cheap) and at the end (1024), with TQC on the
    paper's critics (seed 0, HalfCheetah)."""
    jobs = []
    for seed in range(seeds):
        for env in ENVS:
            for algo in ("crossq", "sac", "tqc"):
                jobs.append(Job("helmsman", algo, env, seed))
                if seed == 0 and algo in IN_SB3:
                    jobs.append(Job("sb3", algo, env, seed))
        if seed == 0:
            jobs.append(Job("helmsman", "crossq", ENVS[0], 0, "w256"))
    return jobs + [
        Job("helmsman", "tqc", ENVS[0], 0, "paper"),
        Job("helmsman", "crossq", ENVS[0], 0, "w1024"),
    ]


def helmsman_config(job: Job, steps: int, eval_every: int, run_dir: Path):
    """helmsman's own preset for the env (``mujoco``), with this benchmark's cadence. A 100k
    buffer holds every transition of a 100k-step run, as the default 1M would."""
    overrides = dict(VARIANTS.get(job.variant, {}))
    return get(job.algo).make_config(
        job.env,
        overrides.pop("preset", "auto"),
        steps=steps,
        seed=job.seed,
        run_dir=str(run_dir),
        eval_every=eval_every,
        eval_episodes=10,
        checkpoint_every=eval_every,
        buffer_size=steps,
        tensorboard=False,
        threads=1,
        progress=False,
        **overrides,
    )


# -- progress records -----------------------------------------------------------------------------
def load_progress(folder: Path) -> dict:
    path = folder / "progress.json"
    return json.loads(path.read_text()) if path.is_file() else {"chunks": [], "done": False}


def save_progress(folder: Path, progress: dict) -> None:
    # a kill mid-write leaves the old file
    atomic_write(folder / "progress.json", json.dumps(progress, indent=1))


def steps_done(progress: dict) -> int:
    """Env steps of the last recorded chunk (chunks are kept in step order)."""
    return progress["chunks"][-1]["step"] if progress["chunks"] else 0


def record_chunk(
    folder: Path, progress: dict, step: int, wall: float | None, eval_return: float | None
) -> None:
    progress["chunks"] = [c for c in progress["chunks"] if c["step"] < step]  # stays in step order
    progress["chunks"].append(
        {
            "step": step,
            "wall_s": None if wall is None else round(wall, 2),
            "eval_return": eval_return,
            "commit": CODE_COMMIT,
            "at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "load": round(os.getloadavg()[0], 2),
        }
    )
    save_progress(folder, progress)


# -- helmsman -------------------------------------------------------------------------------------
def out_of_time(progress: dict, wall_budget: float | None) -> bool:
    """Whether a job with a wall-clock budget has spent it (chunks' learning + evaluation time)."""
    return wall_budget is not None and total_wall(progress) >= wall_budget


def run_helmsman(
    job: Job, folder: Path, steps: int, eval_every: int, wall_budget: float | None = None
) -> None:
    """Resumes from its own ``last.pt``: the run is bit-identical to an uninterrupted one (the env
    is snapshotted mid-episode; ``tests/test_crossq_tqc.py`` checks this)."""
    spec = get(job.algo)
    run_dir = folder / "run"
    progress = load_progress(folder)
    while (done := steps_done(progress)) < steps and not out_of_time(progress, wall_budget):
        resume = RunDir(run_dir).last.is_file()
        if resume:
            cfg = spec.config_from_run(run_dir)
        else:
            shutil.rmtree(run_dir, ignore_errors=True)  # a start killed before its first checkpoint
            cfg = helmsman_config(job, steps, eval_every, run_dir)
        t0 = time.perf_counter()
        stop = min((done // eval_every + 1) * eval_every, steps)
        result = spec.train(cfg, resume=resume, stop_at=stop)
        evals = dict(read_metrics(run_dir).get("eval/return", []))
        # A checkpoint written just before a kill, with no progress record: its wall time is
        # unknown.
        wall = time.perf_counter() - t0 if result.step > done else None
        record_chunk(folder, progress, result.step, wall, evals.get(result.step))
        if result.step < stop:  # SIGTERM or Ctrl-C: checkpointed, stop here
            return
    progress["done"] = True
    save_progress(folder, progress)


# -- sb3-contrib ----------------------------------------------------------------------------------
def sb3_class(algo: str) -> type:
    """SB3's SAC or TD3, or sb3-contrib's CrossQ / TQC (imported here: they are an optional
    extra)."""
    from sb3_contrib import TQC, CrossQ
    from stable_baselines3 import SAC, TD3

    return {"sac": SAC, "td3": TD3, "crossq": CrossQ, "tqc": TQC}[algo]


def sb3_model(job: Job, env, steps: int):  # noqa: ANN001
    """SB3's or sb3-contrib's algorithm with helmsman's settings for the same algorithm and env."""
    cls = sb3_class(job.algo)
    cfg = helmsman_config(job, steps, steps, Path("unused"))
    common = dict(buffer_size=cfg.buffer_size, learning_starts=cfg.learning_starts,
                  batch_size=cfg.batch_size, gamma=cfg.gamma, train_freq=1,
                  gradient_steps=int(cfg.utd_ratio), seed=job.seed, device="cpu", verbose=0)
    if job.algo == "td3":
        from stable_baselines3.common.noise import NormalActionNoise

        action_dim = env.action_space.shape[0]
        noise = NormalActionNoise(np.zeros(action_dim), cfg.exploration_noise * np.ones(action_dim))
        return cls(
            "MlpPolicy",
            env,
            learning_rate=cfg.critic_lr,
            tau=cfg.tau,
            policy_delay=cfg.policy_delay,
            target_policy_noise=cfg.target_noise,
            target_noise_clip=cfg.target_noise_clip,
            action_noise=noise,
            policy_kwargs=dict(
                net_arch=dict(pi=list(cfg.hidden), qf=list(cfg.hidden)), n_critics=cfg.n_critics
            ),
            **common,
        )
    common["ent_coef"] = "auto"
    if job.algo == "crossq":
        kwargs = dict(net_arch=dict(pi=list(cfg.hidden), qf=list(cfg.critic_hidden)),
                      n_critics=cfg.n_critics, batch_norm_momentum=cfg.renorm_momentum,
                      renorm_warmup_steps=cfg.renorm_warmup_steps,
                      optimizer_kwargs=dict(betas=(cfg.adam_beta1, 0.999)))
        return cls("MlpPolicy", env, learning_rate=cfg.critic_lr, policy_delay=cfg.policy_delay,
                   policy_kwargs=kwargs, **common)
    if job.algo == "sac":  # helmsman's SAC critics have the actor's widths
        kwargs = dict(
            net_arch=dict(pi=list(cfg.hidden), qf=list(cfg.hidden)), n_critics=cfg.n_critics
        )
        return cls("MlpPolicy", env, learning_rate=cfg.critic_lr, tau=cfg.tau, policy_kwargs=kwargs,
                   **common)
    kwargs = dict(net_arch=dict(pi=list(cfg.hidden), qf=list(cfg.critic_hidden)),
                  n_critics=cfg.n_critics, n_quantiles=cfg.n_quantiles)
    return cls("MlpPolicy", env, learning_rate=cfg.critic_lr, tau=cfg.tau,
               top_quantiles_to_drop_per_net=cfg.top_quantiles_to_drop_per_net,
               policy_kwargs=kwargs, **common)


def sb3_latest(folder: Path) -> Path | None:
    """The newest saved chunk (``model.zip``, ``buffer.pkl``) of an SB3 job folder; None before the
    first."""
    latest = folder / "sb3_latest"
    return folder / latest.read_text().strip() if latest.is_file() else None


def sb3_resume(folder: Path, cls: type, env: Any) -> Any:
    """The SB3 model (with its replay buffer) of the newest saved chunk in ``folder``; None before
    the first."""
    ckpt = sb3_latest(folder)
    if ckpt is None:
        return None
    model = cls.load(ckpt / "model.zip", env=env, device="cpu")  # type: ignore[attr-defined]
    model.load_replay_buffer(ckpt / "buffer.pkl")
    return model


def sb3_save(folder: Path, model: Any) -> int:
    """Save ``model`` and its replay buffer as the newest chunk of ``folder`` (the older ones
    removed once it is written); returns its step."""
    step = int(model.num_timesteps)
    ckpt = folder / f"sb3_step{step}"
    ckpt.mkdir(exist_ok=True)
    model.save(ckpt / "model.zip")
    model.save_replay_buffer(ckpt / "buffer.pkl")
    atomic_write(folder / "sb3_latest", ckpt.name)
    for old in folder.glob("sb3_step*"):
        if old != ckpt:
            shutil.rmtree(old)
    return step


def run_sb3(
    job: Job, folder: Path, steps: int, eval_every: int, wall_budget: float | None = None
) -> None:
    """Resumes from its saved model and replay buffer; after a *restart* of the process (not
    between chunks) it begins a fresh episode and its RNG streams restart, so such a run is
    equivalent, not identical, to an uninterrupted one."""
    with torch_threads(1):
        _run_sb3(job, folder, steps, eval_every, wall_budget)


def _run_sb3(
    job: Job, folder: Path, steps: int, eval_every: int, wall_budget: float | None
) -> None:
    env, eval_env = make_env(job.env), make_env(job.env)
    progress = load_progress(folder)
    model = sb3_resume(folder, sb3_class(job.algo), env) or sb3_model(job, env, steps)
    while model.num_timesteps < steps and not out_of_time(progress, wall_budget):
        t0 = time.perf_counter()
        model.learn(total_timesteps=eval_every, reset_num_timesteps=False)
        r = evaluate_policy(SB3Policy(model), eval_env, 10, job.seed + EVAL_SEED_OFFSET)[
            "mean_return"
        ]
        wall = time.perf_counter() - t0
        record_chunk(folder, progress, sb3_save(folder, model), wall, float(r))
    progress["done"] = True
    save_progress(folder, progress)


RUNNERS = {"helmsman": run_helmsman, "sb3": run_sb3}


def run_job(
    job: Job, root: Path, steps: int, eval_every: int, wall_budget: float | None = None
) -> str:
    """Run (or resume) one job in ``root / job.name``, even after a killed process: after each chunk
    of ``eval_every`` env steps it is evaluated (10 deterministic episodes, resets seeded
    1,000,000 + i), checkpointed and its wall time (learning and evaluation) recorded in
    ``progress.json``; a chunk cut short by a kill is redone and counted once. With
    ``wall_budget`` (seconds) a job ends at the first chunk that brings its wall time past it."""
    folder = root / job.name
    if (root / "HOLD").exists():  # let the running jobs finish, start no new one
        return f"{job.name}: held ({root / 'HOLD'} exists)"
    folder.mkdir(parents=True, exist_ok=True)
    progress = load_progress(folder)
    if progress["done"]:
        # a job that ended at a smaller wall budget goes on when a rerun gives it a larger one
        if (
            wall_budget is None
            or out_of_time(progress, wall_budget)
            or steps_done(progress) >= steps
        ):
            return f"{job.name}: done already"
        progress["done"] = False
        save_progress(folder, progress)
    t0 = time.perf_counter()
    RUNNERS[job.lib](job, folder, steps, eval_every, wall_budget)
    return f"{job.name}: finished ({time.perf_counter() - t0:.0f} s this session)"


# -- the report -----------------------------------------------------------------------------------
def total_wall(progress: dict) -> float:
    """Seconds over the chunks (a chunk whose time a kill lost counts as the run's mean chunk)."""
    known = [c["wall_s"] for c in progress["chunks"] if c["wall_s"] is not None]
    return sum(known) / max(len(known), 1) * len(progress["chunks"])


def summary(root: Path, jobs: list[Job], steps: int) -> str:
    lines = [
        f"Deterministic evaluation return (10 episodes) at {steps:,} env steps; wall time per run "
        "(learning + evaluations, one torch thread, two runs at a time on the 2 cores).",
        "",
    ]
    for env in ENVS:
        lines += [
            f"**{env}** (goal: seed mean >= {GOALS[env]:,.0f}; Tianshou SAC anchor "
            f"{ANCHORS[env]:,.0f})",
            "",
        ]
        rows = []
        order = ["", *VARIANTS]
        kinds = list(
            dict.fromkeys(
                j.kind
                for j in sorted(jobs, key=lambda j: (ALGOS.index(j.algo), order.index(j.variant)))
            )
        )
        for lib in ("helmsman", "sb3"):
            for kind in kinds:
                group = [j for j in jobs if j.lib == lib and j.kind == kind and j.env == env]
                if not group:
                    continue
                finals, walls, partial = [], [], []
                for j in group:
                    p = load_progress(root / j.name)
                    evaluated = [c for c in p["chunks"] if c["eval_return"] is not None]
                    # a chunk a kill cut short has no evaluation
                    last = evaluated[-1] if evaluated else None
                    if p["done"] and last is not None:
                        finals.append((j.seed, last["eval_return"]))
                        walls.append(total_wall(p))
                    elif last is not None:
                        partial.append(
                            f"s{j.seed} at {last['step'] // 1000}k: {last['eval_return']:.0f}"
                        )
                values = np.array([v for _, v in finals])
                mean = f"{values.mean():.0f} +- {values.std():.0f}" if len(values) else "-"
                met = ("yes" if values.mean() >= GOALS[env] else "no") if len(values) else "-"
                label = (
                    ("SB3" if group[0].algo == "sac" else "sb3-contrib") if lib == "sb3" else lib
                )
                wall = f"{np.mean(walls):.0f}" if walls else "-"
                rows.append(
                    [
                        label,
                        kind,
                        f"{len(finals)}/{len(group)}",
                        ", ".join(f"s{s}: {v:.0f}" for s, v in finals) or "-",
                        mean,
                        met,
                        wall,
                        "; ".join(partial) or "-",
                    ]
                )
        lines += [
            markdown_table(
                [
                    "library",
                    "algorithm",
                    "seeds done",
                    "return per seed",
                    "mean +- std",
                    "goal met",
                    "wall s per run (mean)",
                    "in progress",
                ],
                rows,
            ),
            "",
        ]
    return "\n".join(lines)


def curves(root: Path, jobs: list[Job], eval_every: int) -> str:
    rows = []
    for j in jobs:
        p = load_progress(root / j.name)
        if p["chunks"]:
            values = ", ".join(
                f"{c['eval_return']:.0f}" for c in p["chunks"] if c["eval_return"] is not None
            )
            rows.append([j.name, values, f"{total_wall(p):.0f}"])
    return markdown_table(["run", f"eval return every {eval_every:,} steps", "wall s"], rows)


@dataclass(frozen=True)
class Matrix:
    root: str = "benchmarks/out/sample_efficiency"
    """Folder of the job folders."""
    seeds: int = 3
    """Seeds per (algorithm, env) for helmsman."""
    steps: int = 100_000
    """Env steps per job."""
    eval_every: int = 10_000
    """Env steps per chunk; each chunk ends with an evaluation and a checkpoint."""
    only: str = "*"
    """Shell pattern on job names, e.g. '*crossq-Hopper*'."""

    def jobs_matching(self) -> list[Job]:
        return [j for j in plan(self.seeds) if fnmatch.fnmatch(j.name, f"*{self.only}*")]


@dataclass(frozen=True)
class RunArgs(Matrix):
    """Run (or resume) the jobs not done yet, in the order of plan()."""

    jobs: int = 2
    """Jobs at a time, one process and one torch thread each."""


@dataclass(frozen=True)
class ReportArgs(Matrix):
    """Print the summary tables and every job's curve."""


@dataclass(frozen=True)
class ListArgs(Matrix):
    """Print each job and how far it got."""


def main() -> None:
    args = tyro.extras.subcommand_cli_from_dict(
        {"run": RunArgs, "report": ReportArgs, "list": ListArgs},
        description=__doc__,
        prog="python -m benchmarks.sample_efficiency",
    )
    root = Path(args.root)
    jobs = args.jobs_matching()
    if isinstance(args, ListArgs):
        for j in jobs:
            p = load_progress(root / j.name)
            print(j.name, "done" if p["done"] else f"at {steps_done(p)}")
        return
    if isinstance(args, ReportArgs):
        print(
            f"{machine()}\n\n{summary(root, jobs, args.steps)}\n"
            f"{curves(root, jobs, args.eval_every)}"
        )
        return
    todo = [j for j in jobs if not load_progress(root / j.name)["done"]]
    print(f"{len(todo)} of {len(jobs)} jobs to run, {args.jobs} at a time", flush=True)
    # Its own pool, not helmsman.tools.sweep: SB3 jobs mix in, and every job runs in resumable
    # chunks.
    # A fresh interpreter per job: a matrix that runs for hours (and sessions) picks up the code
    # as it is when each job starts. To keep edits of the main tree from reaching it, run it from
    # a fixed worktree (each chunk records the commit it ran):
    #   git worktree add ../bench HEAD && cd ../bench
    # PYTHONPATH=src python -m benchmarks.sample_efficiency run --root
    # /path/to/main/benchmarks/out/sample_efficiency
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(args.jobs, mp_context=context, max_tasks_per_child=1) as pool:
        end_workers_with_the_driver(pool)
        for line in pool.map(
            run_job,
            todo,
            [root] * len(todo),
            [args.steps] * len(todo),
            [args.eval_every] * len(todo),
        ):
            print(line, flush=True)


if __name__ == "__main__":
    run_main(main)
