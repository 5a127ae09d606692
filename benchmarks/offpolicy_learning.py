"""Off-policy sample efficiency: helmsman SAC or TD3 beside Stable-Baselines3, same settings.

Both libraries get helmsman's preset for the env and the same deterministic evaluation. helmsman's
seeds run as a helmsman sweep (run folders in ``--sweep-dir``); runs are interleaved (helmsman
seed 0, SB3 seed 0, helmsman seed 1, ...), or all side by side with ``--parallel``.

    python -m benchmarks.offpolicy_learning --algo td3 --env Pendulum-v1 --seeds 0-2 --steps 15000
    python -m benchmarks.offpolicy_learning --algo td3 --env HalfCheetah-v5 --seeds 0 --steps \
        100000 \
        --eval-every 10000 --eval-episodes 5 --parallel
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import tyro

from benchmarks.common import (
    SB3Policy,
    args_record,
    first_reach_summary,
    first_reaching,
    run_main,
    sweep_curves,
    write_json,
)
from helmsman.algos import get
from helmsman.errors import HelmsmanError
from helmsman.tools.report import markdown_table
from helmsman.tools.sweep import parse_seeds, sweep
from helmsman.training.envs import make_env
from helmsman.training.evaluation import evaluate_policy
from helmsman.training.lifecycle import torch_threads
from helmsman.training.runs import EVAL_SEED_OFFSET

LIBS = ("helmsman", "sb3")


@dataclass(frozen=True)
class Args:
    algo: Literal["sac", "td3"] = "td3"
    """Algorithm, the same in both libraries."""
    env: str = "Pendulum-v1"
    """Gymnasium environment id; both libraries get helmsman's preset for it."""
    seeds: str = "0-2"
    """Seeds: a range (0-2), a list (0,3) or both."""
    steps: int = 15_000
    """Env steps per run."""
    eval_every: int = 1_000
    """Env steps between evaluations (deterministic episodes, resets seeded 1,000,000 + i)."""
    eval_episodes: int = 10
    """Episodes per evaluation."""
    threshold: float = -200.0
    """Return whose first crossing is reported."""
    libs: str = "helmsman,sb3"
    """Comma-separated libraries among helmsman, sb3."""
    threads: int = 0
    """Torch threads per run (0: torch's default; 1 with --parallel)."""
    parallel: bool = False
    """Run all jobs at once, one process each: same machine, same time, fair wall times."""
    out: str = ""
    """JSON path (default: benchmarks/out/ALGO-ENV.json)."""
    sweep_dir: str = ""
    """Sweep folder of helmsman's run folders (default: the JSON path without .json); rerunning
    the same command resumes or reuses its runs."""


def run_helmsman(args: Args, seeds: Sequence[int], threads: int, sweep_dir: str) -> dict[int, dict]:
    """helmsman's runs of ``seeds`` as one sweep (a local Ray, one trial per seed, all at once)."""
    result = sweep(
        args.algo,
        args.env,
        seeds=seeds,
        steps=args.steps,
        out=sweep_dir,
        overrides={
            "eval_every": args.eval_every,
            "eval_episodes": args.eval_episodes,
            "tensorboard": False,
        },
        cpus_per_trial=threads,
        num_cpus=threads * len(seeds),
    )
    return sweep_curves(result)


def run_sb3(
    algo: str, env_id: str, seed: int, steps: int, eval_every: int, episodes: int, threads: int
) -> dict:
    from stable_baselines3 import SAC, TD3
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise

    cfg = get(algo).make_config(env_id)
    eval_env = make_env(env_id)
    curve: list[tuple[int, float]] = []

    class Eval(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every == 0:
                r = evaluate_policy(
                    SB3Policy(self.model), eval_env, episodes, seed + EVAL_SEED_OFFSET
                )
                curve.append((self.num_timesteps, r["mean_return"]))
            return True

    with torch_threads(threads):
        env = make_env(env_id)
        common = dict(buffer_size=cfg.buffer_size, learning_starts=cfg.learning_starts,
                      batch_size=cfg.batch_size, tau=cfg.tau, gamma=cfg.gamma, train_freq=1,
                      gradient_steps=int(cfg.utd_ratio), seed=seed, device="cpu",
                      policy_kwargs=dict(net_arch=list(cfg.hidden)), verbose=0)
        if algo == "sac":
            model = SAC("MlpPolicy", env, learning_rate=cfg.actor_lr, ent_coef="auto", **common)
        else:
            # SB3 scales its noise to the action space; helmsman adds it on [-1, 1]: the same for
            # symmetric unit bounds (HalfCheetah), scaled by the half-range here to match elsewhere.
            half = (env.action_space.high - env.action_space.low) / 2.0
            noise = NormalActionNoise(
                np.zeros(env.action_space.shape), cfg.exploration_noise * half
            )
            model = TD3("MlpPolicy", env, learning_rate=cfg.actor_lr, action_noise=noise,
                        policy_delay=cfg.policy_delay, target_policy_noise=cfg.target_noise,
                        target_noise_clip=cfg.target_noise_clip, **common)
        t0 = time.perf_counter()
        model.learn(total_timesteps=steps, callback=Eval())
    return {"curve": curve, "wall_s": time.perf_counter() - t0}


def main() -> None:
    args = tyro.cli(Args, description=__doc__, prog="python -m benchmarks.offpolicy_learning")
    libs = args.libs.split(",")
    if unknown := sorted(set(libs) - set(LIBS)):
        raise HelmsmanError(f"unknown --libs {', '.join(unknown)}; choose from {', '.join(LIBS)}.")
    seeds = parse_seeds(args.seeds)
    threads = 1 if args.parallel and not args.threads else args.threads
    # a sweep trial's CPUs: torch's default for 0
    trial_threads = threads or torch.get_num_threads()
    sweep_dir = args.sweep_dir or (
        args.out or f"benchmarks/out/{args.algo}-{args.env}.json"
    ).removesuffix(".json")
    sb3_call = (args.algo, args.env)
    sb3_rest = (args.steps, args.eval_every, args.eval_episodes, threads)
    results: dict[str, dict[int, dict]] = {lib: {} for lib in libs}

    def done(lib: str, runs: dict[int, dict]) -> None:
        for seed, r in runs.items():
            r["final"] = r["curve"][-1][1]
            r["first_step_at_threshold"] = first_reaching(r["curve"], args.threshold)
            results[lib][seed] = r
            print(
                f"{lib:9s} seed {seed}: final {r['final']:8.1f}  first >= {args.threshold:.0f} at "
                f"{r['first_step_at_threshold']}  wall {r['wall_s']:.0f}s",
                flush=True,
            )

    if args.parallel:
        # SB3's runs are not helmsman trainings, so they get their own pool, started before the
        # sweep.
        with ProcessPoolExecutor(max(1, len(seeds) * ("sb3" in libs))) as pool:
            futures: dict[int, Future] = {}
            if "sb3" in libs:
                futures = {s: pool.submit(run_sb3, *sb3_call, s, *sb3_rest) for s in seeds}
            if "helmsman" in libs:
                done("helmsman", run_helmsman(args, seeds, trial_threads, sweep_dir))
            done("sb3", {s: f.result() for s, f in futures.items()})
    else:
        # interleaved; each helmsman seed is a one-trial sweep (its own local Ray)
        for seed in seeds:
            for lib in libs:
                if lib == "helmsman":
                    done(lib, run_helmsman(args, [seed], trial_threads, sweep_dir))
                else:
                    done(lib, {seed: run_sb3(*sb3_call, seed, *sb3_rest)})

    print(f"\n{args.algo.upper()} {args.env}, {args.steps:,} steps\n")
    rows = []
    for lib in libs:
        rs = list(results[lib].values())
        finals = np.array([r["final"] for r in rs])
        rows.append(
            [
                lib,
                len(rs),
                f"{finals.mean():.1f} +- {finals.std():.1f}",
                f"{finals.min():.1f}",
                f"{(finals >= args.threshold).sum()}/{len(rs)}",
                first_reach_summary(rs),
                f"{np.median([r['wall_s'] for r in rs]):.0f}",
            ]
        )
    t = f"{args.threshold:.0f}"
    print(
        markdown_table(
            [
                "library",
                "seeds",
                "final eval return (mean +- std)",
                "min final",
                f"seeds >= {t}",
                f"first step >= {t} (median, max)",
                "wall s / run (median)",
            ],
            rows,
        )
    )
    out = args.out or f"benchmarks/out/{args.algo}-{args.env}.json"
    write_json(
        out,
        {
            "benchmark": "offpolicy_learning",
            "args": args_record(args),
            "sweep_dir": sweep_dir,
            "results": results,
        },
    )


if __name__ == "__main__":
    run_main(main)
