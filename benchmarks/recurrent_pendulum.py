"""Recurrent PPO on Pendulum-v1 without its angular velocity (issue 43's partially observed target).

Three helmsman runs per seed, the same PPO settings (the RL Zoo's Pendulum recipe, which
sb3-contrib's RecurrentPPO uses for its ``PendulumNoVel-v1``: 4 envs, n_steps 1024, batch 256,
10 epochs, gamma 0.9, lr 1e-3 annealed, clip 0.2, observation and reward normalization; helmsman's
64x64 tanh layers; no gSDE, which --recurrent does not take):

- ``full``: plain PPO on the full state ``(cos, sin, angular velocity)``;
- ``masked``: plain PPO with the velocity dropped (``--obs-mask 2``);
- ``masked-lstm``: PPO with ``--recurrent lstm`` (64 units, sequences of 16) on the masked task;

SAC's answers to the same task: the ``sac-*`` variants (``--variants
sac-full,sac-masked,sac-masked-stack3,sac-masked-gru``; SAC's Pendulum preset, ``--sac-steps``
env steps): the full state, the velocity masked, the masked observation with its last 3
frames stacked (``--frame-stack 3``: the history a finite difference needs to recover the
velocity), and recurrent SAC on the masked observation (``--recurrent gru`` or ``lstm``: 64
units, runs of 8 burn-in and 16 trained steps);

and optionally ``sb3-lstm``: sb3-contrib's ``RecurrentPPO`` (``MlpLstmPolicy``, an LSTM of 64
units for the policy and one for the value, 64x64 tanh layers after them, VecNormalize) on the
same masked env with the same settings. Each run's final policy is evaluated on 20 deterministic
episodes seeded 1,000,000 + i; each result goes to ``--out`` as it finishes, and a run already
there is skipped (the script resumes).

    python -m benchmarks.recurrent_pendulum --seeds 0 --steps 100000 \
        --out benchmarks/out/recurrent_pendulum.json
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tyro

import helmsman
from helmsman.training.checkpoints import atomic_write

SETTINGS: dict[str, Any] = dict(
    num_envs=4, n_steps=1024, batch_size=256, n_epochs=10, gamma=0.9, gae_lambda=0.95, lr=1e-3,
    clip_coef=0.2, norm_obs=True, norm_reward=True,
)
VARIANTS: dict[str, dict[str, Any]] = {
    "full": {},
    "masked": dict(obs_mask=(2,)),
    "masked-lstm": dict(obs_mask=(2,), recurrent="lstm", recurrent_hidden=64, seq_len=16),
}
SAC_VARIANTS: dict[str, dict[str, Any]] = {
    "sac-full": {},
    "sac-masked": dict(obs_mask=(2,)),
    "sac-masked-stack3": dict(obs_mask=(2,), frame_stack=3),
    "sac-masked-gru": dict(obs_mask=(2,), recurrent="gru"),
    "sac-masked-lstm": dict(obs_mask=(2,), recurrent="lstm"),
}
EVAL_EPISODES, EVAL_SEED = 20, 1_000_000


@dataclass
class Args:
    seeds: str = "0"
    """Seeds, as 0 or 0-2 or 0,2."""
    steps: int = 100_000
    """Env steps per PPO run."""
    sac_steps: int = 20_000
    """Env steps per SAC run (the sac-* variants)."""
    variants: str = "full,masked,masked-lstm"
    """Comma-separated runs per seed: full, masked, masked-lstm, sb3-lstm, sac-full, sac-masked,
    sac-masked-stack3, sac-masked-gru, sac-masked-lstm."""
    threads: int = 1
    """Torch threads per run."""
    out: str = "benchmarks/out/recurrent_pendulum.json"
    """The results JSON (read first: runs already in it are skipped)."""


def seeds_of(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def run_helmsman(variant: str, seed: int, steps: int, threads: int) -> dict[str, Any]:
    if variant in SAC_VARIANTS:  # SAC's Pendulum preset, the variant's observation
        algo, settings, every = "sac", dict(preset="auto", **SAC_VARIANTS[variant]), 2_000
    else:
        algo, settings, every = "ppo", dict(preset="none", **SETTINGS, **VARIANTS[variant]), 10_000
    with tempfile.TemporaryDirectory() as tmp:
        run = helmsman.train(algo, "Pendulum-v1", steps, seed=seed, threads=threads,
                             run_dir=f"{tmp}/run", eval_every=every, checkpoint_every=steps,
                             **settings)
        curve = [(int(s), float(v)) for s, v in run.metrics().get("eval/return", [])]
        result = run.evaluate(EVAL_EPISODES, EVAL_SEED)
    return {"final_return": result["mean_return"], "final_std": result["std_return"],
            "curve": curve}


def masked_pendulum() -> Any:
    import gymnasium as gym

    from helmsman.training.masking import MaskObservation

    return MaskObservation(gym.make("Pendulum-v1"), (2,))


def run_sb3(seed: int, steps: int, threads: int) -> dict[str, Any]:
    """sb3-contrib's RecurrentPPO with the settings above (linear lr decay as helmsman's)."""
    import torch
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(threads)
    venv = VecNormalize(make_vec_env(masked_pendulum, n_envs=4, seed=seed), gamma=0.9)
    model = RecurrentPPO(
        "MlpLstmPolicy", venv, n_steps=1024, batch_size=256, n_epochs=10, gamma=0.9,
        gae_lambda=0.95, learning_rate=lambda remaining: 1e-3 * remaining, clip_range=0.2,
        policy_kwargs=dict(lstm_hidden_size=64, enable_critic_lstm=True,
                           net_arch=dict(pi=[64, 64], vf=[64, 64])),
        seed=seed, device="cpu", verbose=0,
    )
    model.learn(steps)
    venv.training, venv.norm_reward = False, False
    returns = []
    for i in range(EVAL_EPISODES):
        env = masked_pendulum()
        obs, _ = env.reset(seed=EVAL_SEED + i)
        state, start, done, total = None, np.ones(1, dtype=bool), False, 0.0
        while not done:
            action, state = model.predict(venv.normalize_obs(obs[None]), state=state,
                                          episode_start=start, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action[0])
            total, done = total + float(reward), terminated or truncated
            start = np.zeros(1, dtype=bool)
        returns.append(total)
    return {"final_return": float(np.mean(returns)), "final_std": float(np.std(returns)),
            "curve": []}


def main(args: Args) -> None:
    out = Path(args.out)
    results: dict[str, Any] = json.loads(out.read_text()) if out.exists() else {"runs": {}}
    results["settings"] = {**SETTINGS, "steps": args.steps, "eval_episodes": EVAL_EPISODES}
    runners: dict[str, Callable[[int], dict[str, Any]]] = {
        v: (lambda s, v=v: run_helmsman(v, s, args.steps, args.threads)) for v in VARIANTS
    }
    runners.update({v: (lambda s, v=v: run_helmsman(v, s, args.sac_steps, args.threads))
                    for v in SAC_VARIANTS})
    runners["sb3-lstm"] = lambda s: run_sb3(s, args.steps, args.threads)
    for seed in seeds_of(args.seeds):
        for variant in args.variants.split(","):
            steps = args.sac_steps if variant in SAC_VARIANTS else args.steps
            key = f"{variant}-s{seed}-{steps}"
            if key in results["runs"]:
                continue
            start = time.time()
            record = runners[variant](seed)
            record.update(variant=variant, seed=seed, steps=steps,
                          wall_s=round(time.time() - start, 1))
            results["runs"][key] = record
            out.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(out, (json.dumps(results, indent=1) + "\n").encode())
            print(f"{key}: {record['final_return']:.1f} +- {record['final_std']:.1f} "
                  f"({record['wall_s']} s)", flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
