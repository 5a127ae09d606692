"""Issue 44's cheap wins, measured before they go in: Adam's fused kernel against foreach and the
plain loop in the eager update (per-update time, and whether the weights come out bit for bit
the same), and acting under ``inference_mode`` from a preallocated input against ``no_grad``
from a new tensor each step (per-call time). HalfCheetah's shapes (17-d observations, 6-d
actions), batch 256, one process, repetitions interleaved.

    python -m benchmarks.cheap_wins --algo sac --width 256 --reps 3
    python -m benchmarks.cheap_wins --algo crossq --width 512 --reps 3
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from unittest import mock

import numpy as np
import torch
import tyro

from benchmarks.common import interleave, median, run_main
from benchmarks.update_rate import fresh_update
from helmsman.core import optim
from helmsman.training.noise import noise_bank


@dataclass(frozen=True)
class Args:
    algo: str = "sac"
    """Algorithm whose update is timed (sac, td3, crossq, tqc)."""
    width: int = 256
    """Hidden width of the critics (and of SAC's and TD3's actor)."""
    threads: int = 2
    updates: int = 100
    """Updates timed per repetition and Adam kernel."""
    reps: int = 3


ADAMS = {"fused": {"fused": True}, "foreach": {"foreach": True}, "loop": {"foreach": False}}


def adam_run(algo: str, width: int, kind: str, updates: int) -> tuple[float, dict]:
    """Seconds per eager update with Adam's ``kind`` kernel, and the weights after them (seed 0,
    the same batches for every kind)."""
    def make_adam(params, lr, eps=1e-8, betas=(0.9, 0.999)):  # noqa: ANN001, ANN202
        return torch.optim.Adam(list(params), lr=lr, eps=eps, betas=betas, **ADAMS[kind])

    with mock.patch.object(optim, "make_adam", make_adam):
        torch.manual_seed(0)
        built, buffer, _ = fresh_update(algo, width)
    torch.manual_seed(1)
    batches = [buffer.sample(256) for _ in range(updates + 5)]
    for i in range(5):
        built.update(batches[i], i)
    start = time.perf_counter()
    for i in range(updates):
        built.update(batches[5 + i], 5 + i)
    took = (time.perf_counter() - start) / updates
    return took, {k: v.clone() for k, v in built.agent.state_dict().items()}


def act_run(algo: str, width: int, how: str, calls: int = 2_000) -> float:
    """Seconds per action of the algorithm's ``explore`` at one observation: ``no_grad`` and a new
    tensor (today's loop) or ``inference_mode`` and a preallocated input."""
    torch.manual_seed(0)
    built, _, cfg = fresh_update(algo, width)
    noise = noise_bank(cfg, 6, 1_000)
    obs = np.random.default_rng(0).normal(size=(1, 17))
    held = torch.empty(1, 17)
    start = time.perf_counter()
    for step in range(calls):
        if how == "no_grad":
            with torch.no_grad():
                built.explore(torch.tensor(obs, dtype=torch.float32), step, noise).numpy()
        else:
            with torch.inference_mode():
                held.copy_(torch.from_numpy(obs))
                built.explore(held, step, noise).numpy()
    return (time.perf_counter() - start) / calls


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    weights: dict[str, dict] = {}

    def adam(kind: str) -> float:
        took, weights[kind] = adam_run(args.algo, args.width, kind, args.updates)
        return took

    label = f"{args.algo} width {args.width}, {args.threads} thread(s)"
    values = interleave({k: (lambda k=k: adam(k)) for k in ADAMS}, args.reps, label)
    for kind, v in values.items():
        same = all(torch.equal(weights[kind][n], w) for n, w in weights["fused"].items())
        print(f"{label}, eager update, Adam {kind}: {median(v) * 1e3:.2f} ms per update "
              f"(weights {'bit-identical to' if same else 'differ from'} fused)")
    acting = interleave({h: (lambda h=h: act_run(args.algo, args.width, h))
                         for h in ("no_grad", "inference_mode")}, args.reps, label)
    for how, v in acting.items():
        print(f"{label}, acting, {how}: {median(v) * 1e6:.0f} us per action")


if __name__ == "__main__":
    run_main(lambda: main(tyro.cli(Args)))
