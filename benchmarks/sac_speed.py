"""SAC speed on HalfCheetah-v5 shapes: helmsman beside Stable-Baselines3, same settings, one run.

1. ``updates``: gradient updates per second with a pre-filled replay buffer (updates only), at
   batch 256 and 1024; obs 17, action 6, two 256x256 critics and a 256x256 actor.
2. ``e2e``: env steps per second of a whole training run on HalfCheetah-v5 (one update per
   step after ``learning_starts``), everything included.

Measurements alternate between the libraries (A, B, A, B, ...) and the table shows medians
and the ratio helmsman / SB3.

    python benchmarks/sac_speed.py --out benchmarks/out/sac_speed.json
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
import warnings

import numpy as np
import torch
from common import parse_seeds, write_json

import helmsman
from helmsman.algos.sac import Optimizers, SACAgent, make_adam, make_config, update
from helmsman.buffers import ReplayBuffer

OBS, ACT = 17, 6


def helmsman_updates(batch: int, n: int) -> float:
    cfg = make_config("HalfCheetah-v5", batch_size=batch)
    torch.manual_seed(0)
    agent = SACAgent(OBS, ACT, -np.ones(ACT), np.ones(ACT), cfg)
    opt = Optimizers(make_adam(agent.actor.parameters(), 3e-4), make_adam(agent.critic.parameters(), 3e-4),
                     make_adam([agent.log_alpha], 3e-4))
    buf = ReplayBuffer(100_000, OBS, ACT)
    rng = np.random.default_rng(0)
    for _ in range(20_000):
        buf.add(rng.standard_normal(OBS), rng.uniform(-1, 1, ACT), rng.standard_normal(), rng.standard_normal(OBS),
                False, False)
    for _ in range(20):  # warm-up
        update(agent, opt, buf.sample(batch), cfg, -float(ACT))
    t0 = time.perf_counter()
    for _ in range(n):
        update(agent, opt, buf.sample(batch), cfg, -float(ACT))
    return n / (time.perf_counter() - t0)


def sb3_updates(batch: int, n: int) -> float:
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", "HalfCheetah-v5", batch_size=batch, buffer_size=100_000, learning_starts=0,
                seed=0, device="cpu", policy_kwargs=dict(net_arch=[256, 256]), verbose=0)
    rng = np.random.default_rng(0)
    rb = model.replay_buffer
    for _ in range(20_000):
        rb.add(rng.standard_normal((1, OBS)), rng.standard_normal((1, OBS)), rng.uniform(-1, 1, (1, ACT)),
               rng.standard_normal(1), np.zeros(1), [{}])
    model._setup_learn(total_timesteps=1)
    model.train(gradient_steps=20, batch_size=batch)  # warm-up
    t0 = time.perf_counter()
    model.train(gradient_steps=n, batch_size=batch)
    return n / (time.perf_counter() - t0)


def helmsman_e2e(steps: int, learning_starts: int, seed: int) -> float:
    run_dir = tempfile.mkdtemp(prefix="helmsman-speed-")
    t0 = time.perf_counter()
    helmsman.train("sac", "HalfCheetah-v5", steps=steps, seed=seed, run_dir=run_dir, learning_starts=learning_starts,
                   eval_every=10 * steps, eval_episodes=1, tensorboard=False)
    sps = steps / (time.perf_counter() - t0)
    shutil.rmtree(run_dir)
    return sps


def sb3_e2e(steps: int, learning_starts: int, seed: int) -> float:
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", "HalfCheetah-v5", learning_starts=learning_starts, seed=seed, device="cpu",
                policy_kwargs=dict(net_arch=[256, 256]), verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reps", type=int, default=3, help="repetitions per measurement and library")
    parser.add_argument("--updates", type=int, default=300, help="updates per timing")
    parser.add_argument("--e2e-steps", type=int, default=6_000)
    parser.add_argument("--e2e-learning-starts", type=int, default=1_000)
    parser.add_argument("--e2e-seeds", default="0")
    parser.add_argument("--out", default="benchmarks/out/sac_speed.json")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    rows: dict[str, dict[str, list[float]]] = {}
    for batch in (256, 1024):
        key = f"updates/s, batch {batch}"
        rows[key] = {"helmsman": [], "sb3": []}
        for _ in range(args.reps):
            rows[key]["helmsman"].append(helmsman_updates(batch, args.updates))
            rows[key]["sb3"].append(sb3_updates(batch, args.updates))
            print(key, {k: round(v[-1], 1) for k, v in rows[key].items()}, flush=True)
    key = f"e2e env steps/s ({args.e2e_steps} steps, {args.e2e_learning_starts} random)"
    rows[key] = {"helmsman": [], "sb3": []}
    for seed in parse_seeds(args.e2e_seeds):
        rows[key]["helmsman"].append(helmsman_e2e(args.e2e_steps, args.e2e_learning_starts, seed))
        rows[key]["sb3"].append(sb3_e2e(args.e2e_steps, args.e2e_learning_starts, seed))
        print(key, {k: round(v[-1], 1) for k, v in rows[key].items()}, flush=True)

    print("\n| measurement | helmsman (median) | SB3 (median) | helmsman / SB3 |")
    print("| --- | --- | --- | --- |")
    summary = {}
    for key, r in rows.items():
        h, s = statistics.median(r["helmsman"]), statistics.median(r["sb3"])
        summary[key] = {"helmsman": h, "sb3": s, "ratio": h / s}
        print(f"| {key} | {h:.1f} | {s:.1f} | {h / s:.2f}x |")
    write_json(args.out, {"benchmark": "sac_speed", "args": vars(args), "raw": rows, "summary": summary})


if __name__ == "__main__":
    main()
