"""Gradient updates per second beside the peer: helmsman's update (float32 and bf16) and
Stable-Baselines3's SAC or TD3 or sb3-contrib's CrossQ with the same settings (helmsman's ``mujoco``
preset for HalfCheetah-v5, as ``benchmarks.sample_efficiency`` gives both libraries), from
replay buffers filled with the same random transitions, batch 256, interleaved repetitions.

    python -m benchmarks.peer_updates --algo crossq --threads 1
    python -m benchmarks.peer_updates --algo crossq --threads 1 --compile
    python -m benchmarks.peer_updates --algo sac --threads 2
    python -m benchmarks.peer_updates --algo td3 --threads 1 --compile
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from benchmarks.common import interleave, machine, median, run_main
from benchmarks.sample_efficiency import Job, helmsman_config, sb3_model
from helmsman.core.buffers import ReplayBuffer
from helmsman.training.envs import make_env
from helmsman.training.offpolicy import compiled_update
from helmsman.training.precision import autocast

ENV = "HalfCheetah-v5"


@dataclass(frozen=True)
class Args:
    algo: str = "crossq"
    """sac or td3 (beside SB3), or crossq (beside sb3-contrib)."""
    threads: int = 1
    """Torch threads for both libraries."""
    updates: int = 40
    """Updates per timing."""
    reps: int = 3
    """Interleaved repetitions; medians are printed."""
    compile: bool = False
    """Also time helmsman float32 and bf16 with ``--compile`` (what the flag compiles: the
    algorithm's traceable update where it has one)."""


def transitions(n: int = 5_000, seed: int = 0) -> list[tuple]:
    rng = np.random.default_rng(seed)
    return [
        (
            rng.normal(size=17).astype(np.float32),
            rng.uniform(-1, 1, 6).astype(np.float32),
            float(rng.normal()),
            rng.normal(size=17).astype(np.float32),
        )
        for _ in range(n)
    ]


def helmsman_runner(
    algo: str, precision: str, data: list[tuple], updates: int, compiled: bool = False
):
    cfg = helmsman_config(Job("helmsman", algo, ENV, 0), 100_000, 10_000, Path("unused"))
    torch.manual_seed(0)
    built = get_spec(algo).build(cfg, 17, 6, -np.ones(6), np.ones(6), torch.device("cpu"))
    update = compiled_update(built, cfg, torch.device("cpu")) if compiled else built.update
    buffer = ReplayBuffer(len(data), 17, 6)
    for obs, action, reward, next_obs in data:
        buffer.add(obs, action, reward, next_obs, False, False)
    state = {"index": 0}

    def run(n: int) -> None:
        with autocast(precision, torch.device("cpu")):
            for _ in range(n):
                update(buffer.sample(cfg.batch_size), state["index"])
                state["index"] += 1

    run(5)
    return lambda: timed(run, updates)


def sb3_runner(algo: str, data: list[tuple], updates: int):
    model = sb3_model(Job("sb3", algo, ENV, 0), make_env(ENV), 100_000)
    rb = model.replay_buffer
    for obs, action, reward, next_obs in data:
        rb.add(obs[None], next_obs[None], action[None], np.array([reward]), np.zeros(1), [{}])
    model._setup_learn(total_timesteps=1)

    def run(n: int) -> None:
        model.train(gradient_steps=n, batch_size=model.batch_size)

    run(5)
    return lambda: timed(run, updates)


def timed(run, n: int) -> float:  # noqa: ANN001
    run(2)  # re-warm after the other runners' turns
    t0 = time.perf_counter()
    run(n)
    return n / (time.perf_counter() - t0)


def get_spec(algo: str):  # noqa: ANN201
    from helmsman.algos import get

    return get(algo)


def main() -> None:
    args = tyro.cli(Args, description=__doc__, prog="python -m benchmarks.peer_updates")
    torch.set_num_threads(args.threads)
    data = transitions()
    peer = "sb3-contrib" if args.algo == "crossq" else "SB3"
    runners = {
        "helmsman float32": helmsman_runner(args.algo, "float32", data, args.updates),
        "helmsman bf16": helmsman_runner(args.algo, "bf16", data, args.updates),
        peer: sb3_runner(args.algo, data, args.updates),
    }
    if args.compile:
        runners["helmsman f32 compile"] = helmsman_runner(
            args.algo, "float32", data, args.updates, compiled=True
        )
        runners["helmsman bf16 compile"] = helmsman_runner(
            args.algo, "bf16", data, args.updates, compiled=True
        )
    values = interleave(runners, args.reps, args.algo)
    rates = {k: median(v) for k, v in values.items()}
    print(f"\n{machine()}; {args.algo} on {ENV} shapes, batch 256, {args.threads} thread(s)")
    for name, rate in rates.items():
        print(
            f"{name:22s} {rate:7.1f} updates/s  {1e3 / rate:6.2f} ms/update  "
            f"{rate / rates[peer]:.2f}x {peer}"
        )


if __name__ == "__main__":
    run_main(main)
