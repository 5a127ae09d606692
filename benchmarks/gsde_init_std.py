"""How wide is PPO's gSDE exploration at initialization? For each env, PPO's actor as its preset
builds it with ``gsde=True``: the initial per-action std ``sigma_a(s) = ||z(s) * sigma_a||`` at
states of random-action episodes, and the share of samples that land outside ``[-1, 1]`` (PPO's
Gaussian is clipped there), for helmsman's initialization (each noise std exp(init_log_std) /
sqrt(H)) and for SB3's PPO (each exp(init_log_std), sqrt(H) times larger), beside the plain policy's
std exp(init_log_std). benchmarks/RESULTS.md, "PPO's gSDE noise at initialization".

    python -m benchmarks.gsde_init_std Pendulum-v1 Reacher-v5 HalfCheetah-v5 Hopper-v5
"""

from __future__ import annotations

import math
import sys

import gymnasium as gym
import numpy as np
import torch

from helmsman.algos import get
from helmsman.onpolicy import make_actor


def random_states(env_id: str, n: int, seed: int = 0) -> np.ndarray:
    env = gym.make(env_id)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    states = []
    while len(states) < n:
        states.append(obs)
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return np.asarray(states, dtype=np.float32)


def measure(env_id: str, states: int = 2048, seed: int = 0) -> dict[str, float]:
    cfg = get("ppo").make_config(env_id, gsde=True, seed=seed)
    env = gym.make(env_id)
    low, high = env.action_space.low, env.action_space.high
    obs_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    torch.manual_seed(seed)
    actor = make_actor(obs_dim, action_dim, low, high, cfg)
    obs = torch.as_tensor(random_states(env_id, states, seed))
    width = cfg.hidden[-1]
    out = {"H": float(width), "init_log_std": cfg.init_log_std, "plain_std": math.exp(cfg.init_log_std)}
    with torch.no_grad():
        dist = actor.dist(actor.obs_norm(obs))
        out["rms_z"] = float(actor.trunk(actor.obs_norm(obs)).square().mean(-1).sqrt().mean())
        for name, scale in (("helmsman", 1.0), ("sb3", math.sqrt(width))):
            std = dist.std * scale
            draws = dist.mean + std * torch.randn((64, *std.shape), generator=torch.Generator().manual_seed(seed))
            out[f"{name}_std"] = float(std.mean())
            out[f"{name}_clipped"] = float((draws.abs() > 1).float().mean())
    return out


def main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    print("| env | H | rms z(s) | plain std | helmsman gSDE std | clipped | SB3 PPO gSDE std | clipped |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for env_id in argv or ["Pendulum-v1", "Reacher-v5", "HalfCheetah-v5", "Hopper-v5"]:
        m = measure(env_id)
        print(f"| {env_id} | {m['H']:.0f} | {m['rms_z']:.3f} | {m['plain_std']:.2f} | {m['helmsman_std']:.3f} | "
              f"{100 * m['helmsman_clipped']:.0f}% | {m['sb3_std']:.2f} | {100 * m['sb3_clipped']:.0f}% |")


if __name__ == "__main__":
    main(sys.argv[1:])
