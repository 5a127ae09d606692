"""On-policy sample efficiency on InvertedPendulum-v5 (or ``--env``): helmsman PPO and TRPO beside
Stable-Baselines3 PPO and sb3-contrib TRPO with identical settings (helmsman's presets for the
env), plus helmsman REINFORCE's curve. Runs are interleaved (seed 0 of each library, then seed
1, ...), one process, ``--threads`` torch threads.

    python -m benchmarks.onpolicy_invpendulum --seeds 0-2 --steps 100000 --out \
        benchmarks/out/onpolicy_invpendulum.json
    python -m benchmarks.onpolicy_invpendulum --env HalfCheetah-v5 --libs helmsman-ppo,sb3-ppo \
        --seeds 0 --steps 200000 --eval-every 20000 --threshold 1500 \
        --out benchmarks/out/ppo_halfcheetah.json
"""

from __future__ import annotations

import shutil
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import tyro

import helmsman
from benchmarks.common import (
    SB3Policy,
    args_record,
    first_reach_summary,
    first_reaching,
    run_main,
    write_json,
)
from helmsman.algos import get
from helmsman.errors import HelmsmanError
from helmsman.tools.report import markdown_table
from helmsman.tools.sweep import parse_seeds
from helmsman.training.envs import make_env
from helmsman.training.evaluation import evaluate_policy
from helmsman.training.lifecycle import torch_threads
from helmsman.training.runs import EVAL_SEED_OFFSET

# every evaluation: deterministic episodes seeded 1,000,000 + i, obs statistics frozen
EVAL_EPISODES = 10


def run_helmsman(algo: str, env_id: str, seed: int, steps: int, eval_every: int) -> dict:
    run_dir = tempfile.mkdtemp(prefix=f"helmsman-{algo}-")
    t0 = time.perf_counter()
    run = helmsman.train(algo, env_id, steps=steps, seed=seed, run_dir=run_dir,
                         eval_every=eval_every, eval_episodes=EVAL_EPISODES, tensorboard=False,
                         device="cpu")
    wall = time.perf_counter() - t0
    curve = [(s, v) for s, v in run.metrics()["eval/return"]]
    shutil.rmtree(run_dir)
    return {"curve": curve, "wall_s": wall, "sps": steps / wall}


def run_sb3(algo: str, env_id: str, seed: int, steps: int, eval_every: int) -> dict:
    """SB3 PPO or sb3-contrib TRPO given helmsman's preset for ``env_id``: separate 64x64 tanh
    policy and value networks, state-independent log-std from 0, ``VecNormalize`` for
    observations and rewards. One difference cannot be removed: helmsman's Gaussian lives on the
    normalized action scale [-1, 1], SB3's on the env's own (InvertedPendulum's is [-3, 3]), so
    log-std 0 is a wider initial policy in helmsman's units."""
    import torch
    from stable_baselines3 import PPO as SB3PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    eval_env = make_env(env_id)
    curve: list[tuple[int, float]] = []
    env = VecNormalize(
        DummyVecEnv([lambda: make_env(env_id)]), norm_obs=True, norm_reward=True, gamma=0.99
    )

    def evaluate(model) -> float:  # noqa: ANN001
        return evaluate_policy(
            SB3Policy(model, env), eval_env, EVAL_EPISODES, seed + EVAL_SEED_OFFSET
        )["mean_return"]

    class Eval(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every == 0:
                curve.append((self.num_timesteps, evaluate(self.model)))
            return True

    policy_kwargs = dict(
        net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh, log_std_init=0.0
    )
    if algo == "ppo":
        cfg = get("ppo").make_config(env_id)
        model = SB3PPO(
            "MlpPolicy",
            env,
            learning_rate=lambda f: cfg.lr * f,
            n_steps=cfg.n_steps,
            batch_size=cfg.batch_size,
            n_epochs=cfg.n_epochs,
            gamma=cfg.gamma,
            gae_lambda=cfg.gae_lambda,
            clip_range=cfg.clip_coef,
            ent_coef=cfg.ent_coef,
            vf_coef=cfg.vf_coef,
            max_grad_norm=cfg.max_grad_norm,
            policy_kwargs=policy_kwargs,
            seed=seed,
            device="cpu",
            verbose=0,
        )
    else:
        from sb3_contrib import TRPO as SB3TRPO

        cfg = get("trpo").make_config(env_id)
        model = SB3TRPO(
            "MlpPolicy",
            env,
            learning_rate=cfg.critic_lr,
            n_steps=cfg.n_steps,
            batch_size=cfg.batch_size,
            gamma=cfg.gamma,
            gae_lambda=cfg.gae_lambda,
            cg_max_steps=cfg.cg_iters,
            cg_damping=cfg.cg_damping,
            line_search_shrinking_factor=cfg.backtrack_coef,
            line_search_max_iter=cfg.backtrack_iters,
            n_critic_updates=cfg.value_epochs,
            target_kl=cfg.max_kl,
            policy_kwargs=policy_kwargs,
            seed=seed,
            device="cpu",
            verbose=0,
        )
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, callback=Eval())
    wall = time.perf_counter() - t0
    if not curve or curve[-1][0] != steps:  # the final evaluation, as helmsman's
        curve.append((model.num_timesteps, evaluate(model)))
    return {"curve": curve, "wall_s": wall, "sps": steps / wall}


RUNNERS = {  # library-algorithm -> (runner, algorithm)
    "helmsman-ppo": (run_helmsman, "ppo"),
    "sb3-ppo": (run_sb3, "ppo"),
    "helmsman-trpo": (run_helmsman, "trpo"),
    "sb3contrib-trpo": (run_sb3, "trpo"),
    "helmsman-reinforce": (run_helmsman, "reinforce"),
}


@dataclass(frozen=True)
class Args:
    env: str = "InvertedPendulum-v5"
    """Gymnasium environment id; both libraries get helmsman's presets for it."""
    threshold: float = 1000.0
    """Return whose first crossing is reported."""
    seeds: str = "0-2"
    """Seeds: a range (0-2), a list (0,3) or both."""
    steps: int = 100_000
    """Env steps per run."""
    eval_every: int = 5_000
    """Env steps between evaluations (10 deterministic episodes, resets seeded 1,000,000 + i)."""
    libs: str = ",".join(RUNNERS)
    """Comma-separated runs among helmsman-ppo, sb3-ppo, helmsman-trpo, sb3contrib-trpo,
    helmsman-reinforce."""
    threads: int = 1
    """Torch CPU threads for every library (1 is fastest for 64x64 networks)."""
    out: str = "benchmarks/out/onpolicy_invpendulum.json"
    """JSON path."""


def main() -> None:
    args = tyro.cli(Args, description=__doc__, prog="python -m benchmarks.onpolicy_invpendulum")
    libs = args.libs.split(",")
    if unknown := sorted(set(libs) - set(RUNNERS)):
        raise HelmsmanError(
            f"unknown --libs {', '.join(unknown)}; choose from {', '.join(RUNNERS)}."
        )
    for lib in libs:  # a bad env or a broken algorithm fails before the first run
        get(RUNNERS[lib][1]).make_config(args.env)
    results: dict[str, dict[int, dict]] = {lib: {} for lib in libs}
    with torch_threads(args.threads):
        for seed in parse_seeds(args.seeds):
            for lib in libs:  # interleaved
                runner, algo = RUNNERS[lib]
                r = runner(algo, args.env, seed, args.steps, args.eval_every)
                r["final"] = r["curve"][-1][1]
                r["first_step_at_threshold"] = first_reaching(r["curve"], args.threshold)
                results[lib][seed] = r
                print(
                    f"{lib:19s} seed {seed}: final {r['final']:7.1f}  first >= "
                    f"{args.threshold:.0f} at "
                    f"{r['first_step_at_threshold']}  wall {r['wall_s']:.0f}s  {r['sps']:.0f} "
                    "steps/s",
                    flush=True,
                )

    rows = []
    for lib in libs:
        rs = list(results[lib].values())
        finals = np.array([r["final"] for r in rs])
        n_reached = sum(r["first_step_at_threshold"] is not None for r in rs)
        rows.append(
            [
                lib,
                len(rs),
                f"{finals.mean():.1f} +- {finals.std():.1f}",
                f"{n_reached}/{len(rs)}",
                first_reach_summary(rs),
                f"{np.median([r['wall_s'] for r in rs]):.0f}",
                f"{np.median([r['sps'] for r in rs]):.0f}",
            ]
        )
    t = f"{args.threshold:.0f}"
    print(
        "\n"
        + markdown_table(
            [
                "library",
                "seeds",
                "final eval return (mean +- std)",
                f"seeds reaching {t}",
                f"first step >= {t} (median, max)",
                "wall s / run (median)",
                "steps/s (median)",
            ],
            rows,
        )
    )
    write_json(args.out,
               {"benchmark": "onpolicy_invpendulum", "args": args_record(args), "results": results})


if __name__ == "__main__":
    run_main(main)
