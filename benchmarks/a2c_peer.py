"""helmsman A2C beside Stable-Baselines3 A2C with the same settings on one env (issue 45, item 7).

Both run SB3's A2C defaults (n_steps 5, RMSprop lr 7e-4 alpha 0.99 eps 1e-5, gamma 0.99,
gae_lambda 1, ent_coef 0, vf_coef 0.5, max_grad_norm 0.5, no advantage normalization, separate
64x64 tanh policy and value networks, orthogonal weights, log-std from 0) on ``--num-envs``
parallel envs, no observation or reward normalization; seeds are interleaved (seed 0 of each
library, then seed 1, ...), one process, ``--threads`` torch threads. Each evaluation is 10
deterministic episodes with resets seeded 1,000,000 + i. One difference cannot be removed:
helmsman's Gaussian lives on the normalized action scale [-1, 1], SB3's on the env's own
(InvertedPendulum's is [-3, 3]), so log-std 0 is a wider initial policy in helmsman's units (std
3 in the env's); ``helmsman-a2c-sb3std`` starts helmsman at SB3's initial std in env units
(``init_log_std = -log(scale)``), which leaves only the scale of the mean's steps different.

    python -m benchmarks.a2c_peer --seeds 0-1 --steps 50000 --out benchmarks/out/a2c_peer.json
"""

from __future__ import annotations

import shutil
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import tyro

import helmsman
from benchmarks.common import SB3Policy, args_record, run_main, write_json
from helmsman.algos import get
from helmsman.tools.report import markdown_table
from helmsman.tools.sweep import parse_seeds
from helmsman.training.envs import make_env
from helmsman.training.evaluation import evaluate_policy
from helmsman.training.lifecycle import torch_threads
from helmsman.training.runs import EVAL_SEED_OFFSET

EVAL_EPISODES = 10


@dataclass(frozen=True)
class Args:
    env: str = "InvertedPendulum-v5"
    """Gymnasium environment id."""
    seeds: str = "0-1"
    """Seeds: a range (0-1), a list (0,3) or both."""
    steps: int = 50_000
    """Env steps per run (summed over the parallel envs)."""
    num_envs: int = 8
    """Parallel envs of both libraries (RL Zoo's A2C runs 8 to 16)."""
    eval_every: int = 10_000
    """Env steps between evaluations (a multiple of num_envs)."""
    threads: int = 1
    """Torch CPU threads for both libraries (1 is fastest for 64x64 networks)."""
    out: str = "benchmarks/out/a2c_peer.json"
    """JSON path."""


def run_helmsman(args: Args, seed: int, sb3_std: bool = False) -> dict:
    """helmsman A2C at its defaults (SB3's); ``sb3_std``: the initial std SB3's has in env
    units."""
    run_dir = tempfile.mkdtemp(prefix="helmsman-a2c-")
    space = make_env(args.env).action_space
    init_log_std = -float(np.log((space.high - space.low) / 2.0).mean()) if sb3_std else 0.0
    t0 = time.perf_counter()
    run = helmsman.train("a2c", args.env, preset=None, steps=args.steps, seed=seed,
                         run_dir=run_dir, num_envs=args.num_envs, eval_every=args.eval_every,
                         eval_episodes=EVAL_EPISODES, tensorboard=False, progress=False,
                         device="cpu", init_log_std=init_log_std)
    wall = time.perf_counter() - t0
    curve = [(s, v) for s, v in run.metrics()["eval/return"]]
    shutil.rmtree(run_dir)
    return {"curve": curve, "wall_s": wall}


def run_sb3(args: Args, seed: int) -> dict:
    """SB3's ``A2C("MlpPolicy", env)`` with helmsman A2C's config spelled out (its defaults are
    SB3's, so this is SB3's default A2C), on a ``DummyVecEnv`` of ``num_envs`` envs."""
    import torch
    from stable_baselines3 import A2C
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    cfg = get("a2c").make_config(args.env, None)
    eval_env = make_env(args.env)
    curve: list[tuple[int, float]] = []

    def evaluate(model) -> float:  # noqa: ANN001
        policy = SB3Policy(model)
        return evaluate_policy(policy, eval_env, EVAL_EPISODES, seed + EVAL_SEED_OFFSET)[
            "mean_return"]

    class Eval(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % args.eval_every == 0:
                curve.append((self.num_timesteps, evaluate(self.model)))
            return True

    env = DummyVecEnv([lambda: make_env(args.env)] * args.num_envs)
    model = A2C("MlpPolicy", env, learning_rate=cfg.lr, n_steps=cfg.n_steps, gamma=cfg.gamma,
                gae_lambda=cfg.gae_lambda, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef,
                max_grad_norm=cfg.max_grad_norm, rms_prop_eps=cfg.rms_prop_eps,
                use_rms_prop=cfg.use_rms_prop, normalize_advantage=cfg.norm_adv,
                policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]),
                                   activation_fn=torch.nn.Tanh, log_std_init=0.0),
                seed=seed, device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=Eval())
    wall = time.perf_counter() - t0
    if not curve or curve[-1][0] != model.num_timesteps:  # the final evaluation, as helmsman's
        curve.append((model.num_timesteps, evaluate(model)))
    return {"curve": curve, "wall_s": wall}


RUNNERS = {
    "helmsman-a2c": run_helmsman,
    "helmsman-a2c-sb3std": lambda args, seed: run_helmsman(args, seed, sb3_std=True),
    "sb3-a2c": run_sb3,
}


def main() -> None:
    args = tyro.cli(Args, description=__doc__, prog="python -m benchmarks.a2c_peer")
    get("a2c").make_config(args.env, None, num_envs=args.num_envs)  # a bad env fails first
    results: dict[str, dict[int, dict]] = {lib: {} for lib in RUNNERS}
    with torch_threads(args.threads):
        for seed in parse_seeds(args.seeds):
            for lib, runner in RUNNERS.items():  # interleaved
                r = runner(args, seed)
                r["final"] = r["curve"][-1][1]
                results[lib][seed] = r
                print(f"{lib:19s} seed {seed}: final {r['final']:7.1f}  wall {r['wall_s']:.0f}s  "
                      f"curve {[round(v, 1) for _, v in r['curve']]}", flush=True)
    rows = []
    for lib, runs in results.items():
        finals = np.array([r["final"] for r in runs.values()])
        walls = [r["wall_s"] for r in runs.values()]
        rows.append([lib, len(finals), f"{finals.mean():.1f} +- {finals.std():.1f}",
                     ", ".join(f"{v:.1f}" for v in finals), f"{np.median(walls):.0f}"])
    print("\n" + markdown_table(["library", "seeds", "final eval return (mean +- std)",
                                 "per seed", "wall s / run (median)"], rows))
    write_json(args.out, {"benchmark": "a2c_peer", "args": args_record(args), "results": results})


if __name__ == "__main__":
    run_main(main)
