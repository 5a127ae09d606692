"""Goal-conditioned manipulation: helmsman SAC + HER beside Stable-Baselines3 SAC + HerReplayBuffer.

Both libraries get helmsman's ``fetch`` preset for SAC (HER ``future`` with k = 4, observations
normalized by running statistics (SB3: ``VecNormalize``, rewards left alone), gamma 0.95, lr 1e-3,
1,000 warm-up steps, batch 256, 64x64 networks) and the same deterministic evaluation
(``eval/success_rate`` over seeded episodes). Each finished run is written to the JSON at once,
so a rerun of the same command skips what is done (``--force`` redoes it); runs are interleaved
(helmsman seed 0, SB3 seed 0, helmsman seed 1, ...).

    python -m benchmarks.her_fetch --env FetchReach-v4 --seeds 0-2 --steps 10000
    python -m benchmarks.her_fetch --env FetchPush-v4 --seeds 0-2 --steps 100000 --eval-every 10000
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from benchmarks.common import SB3Policy, args_record, run_main, write_json
from helmsman.algos import get
from helmsman.errors import HelmsmanError
from helmsman.tools.report import markdown_table
from helmsman.tools.sweep import parse_seeds
from helmsman.training.envs import EnvRef, dict_layout
from helmsman.training.evaluation import evaluate_policy
from helmsman.training.lifecycle import torch_threads
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import EVAL_SEED_OFFSET

LIBS = ("helmsman", "sb3")


@dataclass(frozen=True)
class Args:
    env: str = "FetchReach-v4"
    """A Gymnasium-Robotics goal env (pip install -e ".[robotics]")."""
    seeds: str = "0-2"
    """Seeds: a range (0-2), a list (0,3) or both."""
    steps: int = 10_000
    """Env steps per run."""
    eval_every: int = 1_000
    """Env steps between evaluations."""
    eval_episodes: int = 20
    """Episodes per evaluation (resets seeded 1,000,000 + i)."""
    threshold: float = 0.95
    """Success rate whose first crossing is reported."""
    libs: str = "helmsman,sb3"
    """Comma-separated libraries among helmsman, sb3."""
    threads: int = 1
    """Torch threads per run."""
    out: str = ""
    """JSON path (default: benchmarks/out/her-ENV.json); helmsman's run folders go beside it."""
    force: bool = False
    """Redo runs the JSON already holds."""


def run_helmsman(args: Args, seed: int, run_dir: Path) -> dict:
    import helmsman

    t0 = time.perf_counter()
    helmsman.train("sac", args.env, steps=args.steps, seed=seed, run_dir=str(run_dir),
                   eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                   threads=args.threads, tensorboard=False,
                   resume=(run_dir / "config.json").exists())
    return {"curve": read_metrics(run_dir)["eval/success_rate"], "wall_s": time.perf_counter() - t0}


def run_sb3(args: Args, seed: int) -> dict:
    from stable_baselines3 import SAC, HerReplayBuffer
    from stable_baselines3.common.callbacks import BaseCallback

    cfg = get("sac").make_config(args.env)  # the fetch preset: the settings both libraries get
    if not cfg.her:
        raise HelmsmanError(f"{args.env} has no HER preset in helmsman; use a Fetch task.")
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    # SB3 reads the Dict observations itself; VecNormalize is RL Zoo's `normalize` (observations
    # only)
    raw = DummyVecEnv([lambda: EnvRef(args.env)._make(None)])
    vec = (
        VecNormalize(raw, norm_obs=True, norm_reward=False, clip_obs=10.0) if cfg.norm_obs else raw
    )
    eval_env = EnvRef(args.env).make()  # evaluated as helmsman evaluates: on the flat vector
    layout = dict_layout(eval_env).layout
    curve: list[tuple[int, float]] = []

    class FlatView:  # SB3's policy takes the Dict; the evaluation hands it helmsman's flat vector
        def __init__(self, model):
            self.inner = SB3Policy(model, vec if cfg.norm_obs else None)

        def act(self, obs, deterministic=True):
            return self.inner.act({k: obs[s] for k, s in layout.items()}, deterministic)

    class Eval(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % args.eval_every == 0:
                r = evaluate_policy(
                    FlatView(self.model), eval_env, args.eval_episodes, seed + EVAL_SEED_OFFSET
                )
                curve.append((self.num_timesteps, r["success_rate"]))
            return True

    with torch_threads(args.threads):
        model = SAC(
            "MultiInputPolicy",
            vec,
            learning_rate=cfg.actor_lr,
            buffer_size=cfg.buffer_size,
            learning_starts=cfg.learning_starts,
            batch_size=cfg.batch_size,
            tau=cfg.tau,
            gamma=cfg.gamma,
            train_freq=1,
            gradient_steps=int(cfg.utd_ratio),
            ent_coef="auto",
            seed=seed,
            device="cpu",
            replay_buffer_class=HerReplayBuffer,
            replay_buffer_kwargs=dict(
                n_sampled_goal=cfg.her_k, goal_selection_strategy=cfg.her_strategy
            ),
            policy_kwargs=dict(net_arch=list(cfg.hidden), n_critics=cfg.n_critics),
            verbose=0,
        )
        t0 = time.perf_counter()
        model.learn(total_timesteps=args.steps, callback=Eval())
    return {"curve": curve, "wall_s": time.perf_counter() - t0}


def main() -> None:
    args = tyro.cli(Args, description=__doc__, prog="python -m benchmarks.her_fetch")
    libs = args.libs.split(",")
    if unknown := sorted(set(libs) - set(LIBS)):
        raise HelmsmanError(f"unknown --libs {', '.join(unknown)}; choose from {', '.join(LIBS)}.")
    out = Path(args.out or f"benchmarks/out/her-{args.env}.json")
    previous = json.loads(out.read_text()) if out.exists() and not args.force else {}
    settings = {k: v for k, v in args_record(args).items() if k not in ("seeds", "libs", "force")}
    # else the old runs are not comparable
    same = {k: previous.get("args", {}).get(k) for k in settings} == settings
    results: dict[str, dict[str, dict]] = previous.get("results", {}) if same else {}
    for seed in parse_seeds(args.seeds):
        for lib in libs:
            if str(seed) in results.get(lib, {}):
                continue
            run_dir = out.with_suffix("") / f"helmsman-seed{seed}"
            r = run_helmsman(args, seed, run_dir) if lib == "helmsman" else run_sb3(args, seed)
            r["first_step_at_threshold"] = next(
                (s for s, v in r["curve"] if v >= args.threshold), None
            )
            results.setdefault(lib, {})[str(seed)] = r
            print(
                f"{lib:9s} seed {seed}: success {[v for _, v in r['curve']]}  wall "
                f"{r['wall_s']:.0f}s",
                flush=True,
            )
            write_json(
                out, {"benchmark": "her_fetch", "args": args_record(args), "results": results}
            )

    rows = []
    for lib in libs:
        runs = list(results.get(lib, {}).values())
        if not runs:
            continue
        finals = np.array([r["curve"][-1][1] for r in runs])
        reached = [r["first_step_at_threshold"] for r in runs]
        first = ", ".join("never" if s is None else f"{s:,}" for s in reached)
        rows.append(
            [
                lib,
                len(runs),
                f"{finals.mean():.2f} +- {finals.std():.2f}",
                first,
                f"{np.median([r['wall_s'] for r in runs]):.0f}",
            ]
        )
    print(f"\nSAC + HER on {args.env}, {args.steps:,} steps\n")
    print(
        markdown_table(
            [
                "library",
                "seeds",
                "final success rate (mean +- std)",
                f"first step with success >= {args.threshold} (per seed)",
                "wall s / run (median)",
            ],
            rows,
        )
    )


if __name__ == "__main__":
    run_main(main)
