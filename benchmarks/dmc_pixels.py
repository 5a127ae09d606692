"""SAC from pixels on the DeepMind Control Suite at 100k env steps (issue 43): helmsman's ``drq``
preset (DrQ's encoder, random shift, 84x84 frames stacked 3, the PlaNet benchmark's action repeat)
on 3 seeds, beside Stable-Baselines3's SAC ``CnnPolicy`` with the same settings on seed 0, and
DrQ's published table.

A job is (library, task, seed), run in resumable chunks of 10k env steps in its own folder under
``--root``: after each chunk it is evaluated (10 deterministic episodes), checkpointed, and its
wall time recorded in ``progress.json`` (the sample-efficiency harness's records,
``benchmarks.sample_efficiency``). Rerun the same command after a cut: what is done is not run
again, and a cut job goes on from its last chunk. ``report`` prints the table.

    python -m benchmarks.dmc_pixels run --jobs 2 --only '*cartpole*'
    python -m benchmarks.dmc_pixels report
    python -m benchmarks.dmc_pixels run --jobs 1 --only 'helmsman-cartpole-swingup-s1-b512' \
        --batch-size 512   # DrQ's paper batch, beside the preset's 128
    python -m benchmarks.dmc_pixels run --jobs 2 --only 'helmsman-cartpole-swingup-s[12]*' \
        --set augment_k=2 augment_m=2   # other settings of the preset, in folders of their own

The SB3 peer has the preset's hyperparameters (lr, batch, buffer, warm-up, tau, gamma, initial
temperature, 1024-wide layers) and SB3's own image handling: its ``CnnPolicy`` (a Nature CNN per
actor and critic) and no augmentation, which SB3 does not offer.
"""

from __future__ import annotations

import fnmatch
import multiprocessing
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import tyro

from benchmarks.common import SB3Policy, end_workers_with_the_driver, machine, run_main
from benchmarks.sample_efficiency import (
    load_progress,
    record_chunk,
    save_progress,
    sb3_resume,
    sb3_save,
    steps_done,
)
from helmsman.algos import get
from helmsman.algos.sac import DMC_DRQ
from helmsman.tools.report import markdown_table
from helmsman.training.config import env_family
from helmsman.training.envs import EnvRef, parse_env_kwargs
from helmsman.training.evaluation import evaluate_policy
from helmsman.training.lifecycle import torch_threads
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import EVAL_SEED_OFFSET, RunDir

ENV_STEPS = 100_000
EVAL_ENV_STEPS = 10_000
# DrQ's own evaluation curves (github.com/denisyarats/drq, data/dmc_planet_bench.csv: 10 seeds,
# batch 512): mean and standard deviation at the evaluation nearest 100k env steps (96k).
DRQ_TABLE = {
    "dm_control/cartpole-swingup-v0": (759, 88),
    "dm_control/reacher-easy-v0": (600, 191),
    "dm_control/cheetah-run-v0": (361, 66),
}
TARGET = {"dm_control/cartpole-swingup-v0": 750.0}


@dataclass(frozen=True)
class Job:
    lib: str
    env: str
    seed: int
    batch_size: int | None = None
    """A batch other than the preset's 128 (DrQ's paper used 512), named in the folder."""
    extra: tuple[str, ...] = ()
    """helmsman settings beside the preset's (``KEY=VALUE``, values read as Python literals),
    named in the folder."""

    @property
    def name(self) -> str:
        batch = "" if self.batch_size is None else f"-b{self.batch_size}"
        extra = "".join(f"-{kv}" for kv in self.extra)
        return f"{self.lib}-{env_family(self.env)}-s{self.seed}{batch}{extra}"

    def settings(self) -> dict[str, Any]:
        """``extra`` as config fields (read as ``--env-kwargs`` reads its entries)."""
        return parse_env_kwargs(self.extra)

    @property
    def repeat(self) -> int:
        return int(DMC_DRQ[env_family(self.env)]["action_repeat"])

    @property
    def steps(self) -> int:
        """Agent steps (each ``repeat`` env steps) of the 100k env-step budget."""
        return ENV_STEPS // self.repeat

    @property
    def eval_every(self) -> int:
        return EVAL_ENV_STEPS // self.repeat


def plan(seeds: int = 3, batch_size: int | None = None,
         extra: tuple[str, ...] = ()) -> list[Job]:
    """Per task: helmsman seed 0 beside SB3 seed 0 (they run side by side), then seeds 1-2; with
    ``extra`` helmsman settings, helmsman alone (SB3 has no such settings)."""
    jobs = []
    for env in DRQ_TABLE:
        jobs += [Job("helmsman", env, 0, batch_size, extra)]
        jobs += [] if extra else [Job("sb3", env, 0, batch_size)]
        jobs += [Job("helmsman", env, s, batch_size, extra) for s in range(1, seeds)]
    return jobs


def helmsman_config(job: Job, run_dir: Path, threads: int) -> Any:
    """The ``drq`` preset with this benchmark's cadence; the buffer holds every transition, as
    DrQ's 100k one does at this budget."""
    batch = {} if job.batch_size is None else {"batch_size": job.batch_size}
    return get("sac").make_config(
        job.env, "drq", steps=job.steps, seed=job.seed, run_dir=str(run_dir),
        eval_every=job.eval_every, checkpoint_every=job.eval_every, buffer_size=job.steps,
        tensorboard=False, threads=threads, progress=False, **batch, **job.settings())


def run_helmsman(job: Job, folder: Path, threads: int) -> None:
    """Chunks of ``eval_every`` agent steps, each resumed from the run's ``last.pt`` (bit-exact)."""
    spec, run_dir = get("sac"), folder / "run"
    progress = load_progress(folder)
    while (done := steps_done(progress)) < job.steps:
        resume = RunDir(run_dir).last.is_file()
        if resume:
            cfg = spec.config_from_run(run_dir)
        else:
            shutil.rmtree(run_dir, ignore_errors=True)  # a start killed before its first checkpoint
            cfg = helmsman_config(job, run_dir, threads)
        t0 = time.perf_counter()
        stop = (done // job.eval_every + 1) * job.eval_every
        result = spec.train(cfg, resume=resume, stop_at=stop)
        evals = dict(read_metrics(run_dir).get("eval/return", []))
        wall = time.perf_counter() - t0 if result.step > done else None
        record_chunk(folder, progress, result.step, wall, evals.get(result.step))
        if result.step < min(stop, job.steps):  # SIGTERM or Ctrl-C: checkpointed, stop here
            return


class Frames(gym.ObservationWrapper):
    """helmsman's flat pixel observation as the ``(84, 84, 9)`` image SB3's ``CnnPolicy`` takes."""

    def __init__(self, env: gym.Env, shape: tuple[int, int, int]) -> None:
        super().__init__(env)
        self.shape = shape
        self.observation_space = gym.spaces.Box(0, 255, shape, np.uint8)

    def observation(self, observation: Any) -> np.ndarray:
        return np.asarray(observation, dtype=np.uint8).reshape(self.shape)


def sb3_env(job: Job) -> gym.Env:
    cfg = get("sac").make_config(job.env, "drq")
    ref = EnvRef(job.env, pixels="on", pixels_size=cfg.pixels_size, frame_stack=cfg.frame_stack,
                 action_repeat=cfg.action_repeat)
    return Frames(ref.make(), (cfg.pixels_size, cfg.pixels_size, 3 * cfg.frame_stack))


def sb3_model(job: Job, env: gym.Env) -> Any:
    """SB3's SAC ``CnnPolicy`` with the preset's hyperparameters."""
    from stable_baselines3 import SAC

    cfg = get("sac").make_config(job.env, "drq")
    return SAC("CnnPolicy", env, learning_rate=cfg.critic_lr, buffer_size=job.steps,
               learning_starts=cfg.learning_starts, batch_size=job.batch_size or cfg.batch_size,
               tau=cfg.tau,
               gamma=cfg.gamma, train_freq=1, gradient_steps=1, ent_coef=f"auto_{cfg.init_alpha}",
               policy_kwargs=dict(net_arch=list(cfg.hidden)), seed=job.seed, device="cpu",
               verbose=0)


def run_sb3(job: Job, folder: Path, threads: int) -> None:
    """Chunks of ``eval_every`` agent steps; resumes from its saved model and replay buffer (after
    a restart a fresh episode begins: equivalent, not identical, to an uninterrupted run)."""
    from stable_baselines3 import SAC

    with torch_threads(threads):
        env, eval_env = sb3_env(job), sb3_env(job)
        progress = load_progress(folder)
        model = sb3_resume(folder, SAC, env) or sb3_model(job, env)
        while model.num_timesteps < job.steps:
            t0 = time.perf_counter()
            model.learn(total_timesteps=job.eval_every, reset_num_timesteps=False)
            r = evaluate_policy(SB3Policy(model), eval_env, 10, job.seed + EVAL_SEED_OFFSET)
            wall = time.perf_counter() - t0
            record_chunk(folder, progress, sb3_save(folder, model), wall, float(r["mean_return"]))


def run_job(job: Job, root: Path, threads: int) -> str:
    folder = root / job.name
    if (root / "HOLD").exists():
        return f"{job.name}: held ({root / 'HOLD'} exists)"
    folder.mkdir(parents=True, exist_ok=True)
    progress = load_progress(folder)
    if progress["done"]:
        return f"{job.name}: done already"
    t0 = time.perf_counter()
    (run_helmsman if job.lib == "helmsman" else run_sb3)(job, folder, threads)
    progress = load_progress(folder)
    if steps_done(progress) < job.steps:  # stopped by a signal: a rerun goes on
        return f"{job.name}: stopped at step {steps_done(progress)}"
    progress["done"] = True
    save_progress(folder, progress)
    return f"{job.name}: finished ({time.perf_counter() - t0:.0f} s this session)"


def final_return(progress: dict, steps: int) -> float | None:
    chunks = [c for c in progress["chunks"] if c["step"] >= steps]
    return chunks[0]["eval_return"] if chunks else None


def report(root: Path, jobs: list[Job]) -> str:
    rows = []
    for env in dict.fromkeys(j.env for j in jobs):
        for lib in ("helmsman", "sb3"):
            mine = [j for j in jobs if j.env == env and j.lib == lib]
            finals, partial = [], []
            for job in mine:
                progress = load_progress(root / job.name)
                value = final_return(progress, job.steps)
                if value is not None:
                    finals.append(value)
                elif evaluated := [c for c in progress["chunks"] if c["eval_return"] is not None]:
                    last = evaluated[-1]
                    partial.append(f"s{job.seed} {last['eval_return']:.0f} at "
                                   f"{last['step'] * job.repeat:,}")
            mean = f"{np.mean(finals):.0f}" if finals else "-"
            drq = DRQ_TABLE[env]
            rows.append([env.split("/")[-1], lib, f"{len(finals)} of {len(mine)}", mean,
                         ", ".join(f"{v:.0f}" for v in finals) or "-",
                         "; ".join(partial) or "-", f"{drq[0]} +- {drq[1]}"])
    table = markdown_table(["task", "library", "runs at 100k", "mean return", "per seed",
                            "cut runs (return at env step)", "DrQ's table"], rows)
    curves = []
    for job in jobs:
        chunks = load_progress(root / job.name)["chunks"]
        if chunks:
            points = ", ".join(f"{c['step'] * job.repeat // 1000}k {c['eval_return']:.0f}"
                               for c in chunks if c["eval_return"] is not None)
            wall = sum(c["wall_s"] or 0.0 for c in chunks) / 60
            curves.append(f"- {job.name} ({wall:.0f} min): {points}")
    return f"{machine()}\n\n{table}\n\nEvaluation return by env step:\n\n" + "\n".join(curves)


@dataclass
class Args:
    command: tyro.conf.Positional[str] = "run"
    """run or report"""
    root: Path = Path("benchmarks/out/dmc-pixels")
    jobs: int = 2
    """Jobs at a time (each with 2 // jobs torch threads, at least 1)."""
    only: str = "*"
    """fnmatch pattern over job names (helmsman-cartpole-swingup-s0, sb3-...)."""
    seeds: int = 3
    batch_size: int | None = None
    """Train at this batch instead of the preset's 128 (``512``: DrQ's paper), in folders of
    their own (``...-s0-b512``)."""
    set: tuple[str, ...] = ()
    """helmsman settings beside the preset's, as KEY=VALUE (``augment_k=2``), in folders of
    their own (``...-s0-augment_k=2``); SB3 does not run with them."""


def main() -> None:
    args = tyro.cli(Args)
    jobs = [j for j in plan(args.seeds, args.batch_size, args.set)
            if fnmatch.fnmatch(j.name, args.only)]
    if args.command == "report":
        print(report(args.root, jobs))
        return
    threads = max(1, 2 // args.jobs)
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(args.jobs, mp_context=ctx) as pool:
        end_workers_with_the_driver(pool)
        for line in pool.map(run_job, jobs, [args.root] * len(jobs), [threads] * len(jobs)):
            print(line, flush=True)


if __name__ == "__main__":
    run_main(main)
