"""Gradient updates per second of one algorithm's update at a critic width, by torch thread count
and precision (float32, or bf16 autocast as ``--precision bf16`` runs it; interleaved repetitions).

Random transitions of HalfCheetah's shapes (17-d observations, 6-d actions) in a replay buffer;
batch 256 unless ``--batch`` says otherwise (several batch sizes print updates/s and transitions
learned from per second, batch x updates/s, the regime question of FastTD3-style recipes: many
envs, large batches, fewer updates per transition). Beside a busy core, run it while another
process keeps one core busy.

    python -m benchmarks.update_rate --algo crossq --width 512 --threads 1 2
    python -m benchmarks.update_rate --algo crossq --width 512 1024 --threads 1 --precision \
        float32 bf16 --reps 3
    python -m benchmarks.update_rate --algo td3 --width 256 --threads 1 --batch 256 1024 4096 \
        --reps 3
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import tyro

from benchmarks.common import interleave, median, run_main
from helmsman.algos import get
from helmsman.core.buffers import ReplayBuffer
from helmsman.training.offpolicy import OffPolicyAlgorithm
from helmsman.training.precision import autocast


@dataclass(frozen=True)
class Args:
    algo: str = "sac"
    """Algorithm whose update is timed (sac, td3, crossq, tqc)."""
    width: tuple[int, ...] = (256,)
    """Hidden widths of the critics (and of SAC's and TD3's actor) to time."""
    threads: tuple[int, ...] = (1, 2)
    """Torch thread counts to time."""
    updates: int = 60
    """Updates timed per thread count (after 5 untimed ones)."""
    precision: tuple[str, ...] = ("float32",)
    """Precisions to time: float32, bf16."""
    reps: int = 1
    """Repetitions, interleaved over the precisions; the median is printed."""
    batch: tuple[int, ...] = (256,)
    """Batch sizes to time."""


def fresh_update(algo: str, width: int) -> tuple[OffPolicyAlgorithm, ReplayBuffer, Any]:
    """``algo`` built for HalfCheetah's shapes at ``width`` (the env's preset otherwise), on CPU,
    a buffer of 2,000 random transitions, and the config."""
    spec = get(algo)
    extra = (
        {"critic_hidden": (width, width)}
        if algo in ("crossq", "tqc")
        else {"hidden": (width, width)}
    )
    cfg = spec.make_config("HalfCheetah-v5", None, **extra)
    built = spec.build(cfg, 17, 6, -np.ones(6), np.ones(6), torch.device("cpu"))
    buffer = ReplayBuffer(10_000, 17, 6, torch.device("cpu"))
    rng = np.random.default_rng(0)
    for _ in range(2_000):
        buffer.add(rng.normal(size=17), torch.as_tensor(rng.uniform(-1, 1, 6), dtype=torch.float32),
                   1.0, rng.normal(size=17), False, False)
    return built, buffer, cfg


def rate(
    algo: str, width: int, threads: int, updates: int, precision: str = "float32", batch: int = 256
) -> float:
    torch.set_num_threads(threads)
    built, buffer, _ = fresh_update(algo, width)
    device = torch.device("cpu")
    with autocast(precision, device):
        for i in range(5):
            built.update(buffer.sample(batch), i)
        t0 = time.perf_counter()
        for i in range(updates):
            built.update(buffer.sample(batch), i)
        return updates / (time.perf_counter() - t0)


def main(args: Args) -> None:
    for width in args.width:
        for threads in args.threads:
            if len(args.batch) > 1:
                runners = {
                    f"batch {b}": (
                        lambda b=b, w=width, t=threads: rate(
                            args.algo, w, t, args.updates, args.precision[0], b
                        )
                    )
                    for b in args.batch
                }
                values = interleave(
                    runners, args.reps, f"{args.algo} width {width}, {threads} thread(s)"
                )
                for (name, v), b in zip(values.items(), args.batch, strict=True):
                    print(
                        f"{args.algo} width {width}, {threads} thread(s), {args.precision[0]}, "
                        f"{name}: "
                        f"{median(v):.1f} updates/s, {b * median(v):,.0f} sampled transitions/s",
                        flush=True,
                    )
                continue
            runners = {
                p: (lambda p=p, w=width, t=threads: rate(args.algo, w, t, args.updates, p))
                for p in args.precision
            }
            values = interleave(
                runners, args.reps, f"{args.algo} width {width}, {threads} thread(s)"
            )
            rates = {p: median(v) for p, v in values.items()}
            ratio = (
                f"  (bf16 / float32: {rates['bf16'] / rates['float32']:.2f}x)"
                if {"bf16", "float32"} <= set(rates)
                else ""
            )
            print(
                f"{args.algo} width {width}, {threads} thread(s): "
                + ", ".join(f"{p} {r:.1f} updates/s" for p, r in rates.items())
                + ratio,
                flush=True,
            )


if __name__ == "__main__":
    run_main(lambda: main(tyro.cli(Args)))
