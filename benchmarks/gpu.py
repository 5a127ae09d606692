"""The GPU path (issue 17): SAC and CrossQ env steps per second on HalfCheetah-v5 with CUDA, and
whether they learn. Ready to run on any machine with a CUDA GPU; on one without, it says so.

For each algorithm and precision: one run of ``--steps`` env steps (the ``mujoco`` preset, with
``learning_starts`` cut to ``--learning-starts`` so most of the run updates), evaluated every
``--eval-every`` steps. Reported: env steps per second over the updating part of the run (from
the run's own ``time/sps`` rows, the rate between log rows), the whole run's wall time, and the
evaluation returns beside the CPU curve of the same recipe recorded in RESULTS.md. Published
anchor: LeanRL's SAC with torch.compile and CUDA graphs, 725 steps/s on an H100 (5.7x CleanRL).

Also, per run: ``--compile`` (torch.compile of the whole update; on CUDA its graphs break at
``zero_grad`` and ``backward`` as on CPU) and the ``many-envs`` recipe of FastTD3 and FlashSAC
(16 parallel envs, batch 2,048, 0.125 updates per transition: 2 per step of the 16 envs), which on
this project's 2-core CPU cannot pay (an update's cost there grows linearly with its batch:
RESULTS.md, "Large batches on CPU") but may where a GPU makes large batches nearly free.

    python -m benchmarks.gpu --steps 20000 --algos sac crossq --precision float32 bf16
    python -m benchmarks.gpu --steps 20000 --algos sac --precision bf16 --compile False True \
        --recipes default many-envs
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from benchmarks.common import args_record, machine, run_main, write_json
from helmsman.algos import get
from helmsman.errors import HelmsmanError
from helmsman.tools.report import markdown_table
from helmsman.training.metrics import read_metrics

RECIPES = {"default": {}, "many-envs": {"num_envs": 16, "batch_size": 2048, "utd_ratio": 0.125}}


@dataclass(frozen=True)
class Args:
    env: str = "HalfCheetah-v5"
    """MuJoCo env id."""
    algos: tuple[str, ...] = ("sac", "crossq")
    """Off-policy algorithms to run."""
    precision: tuple[str, ...] = ("float32", "bf16")
    """Precisions of the updates."""
    steps: int = 20_000
    """Env steps per run."""
    learning_starts: int = 5_000
    """Random steps before the first update."""
    eval_every: int = 5_000
    """Env steps between evaluations (5 episodes)."""
    seed: int = 0
    """Seed of every run."""
    compile: tuple[bool, ...] = (False,)
    """Whether each run compiles its update (--compile); several values time each."""
    recipes: tuple[str, ...] = ("default",)
    """default (the mujoco preset) and/or many-envs (16 envs, batch 2048, utd 0.125)."""
    device: str = "cuda"
    """Torch device (cuda, cuda:N; cpu for a comparison on the same machine)."""
    out: str = "benchmarks/out/gpu"
    """Folder of the run folders and gpu.json."""


def main() -> None:
    args = tyro.cli(Args, description=__doc__, prog="python -m benchmarks.gpu")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise HelmsmanError(
            "this machine has no CUDA GPU that torch can see; run it where one is, or pass "
            "--device cpu."
        )
    print(machine(), flush=True)
    out, rows, results = Path(args.out), [], {}
    unknown = sorted(set(args.recipes) - set(RECIPES))
    if unknown:
        raise HelmsmanError(f"unknown recipe(s) {unknown}; pick from {list(RECIPES)}.")
    runs = [
        (a, p, c, r)
        for a in args.algos
        for p in args.precision
        for c in args.compile
        for r in args.recipes
    ]
    for algo, precision, compiled, recipe in runs:
        name = (
            f"{algo}-{precision}"
            + ("-compile" if compiled else "")
            + ("" if recipe == "default" else f"-{recipe}")
        )
        spec = get(algo)
        cfg = spec.make_config(
            args.env,
            steps=args.steps,
            seed=args.seed,
            device=args.device,
            precision=precision,
            learning_starts=args.learning_starts,
            eval_every=args.eval_every,
            eval_episodes=5,
            log_every=1_000,
            run_dir=str(out / name),
            tensorboard=False,
            progress=False,
            compile=compiled,
            **RECIPES[recipe],
        )
        t0 = time.perf_counter()
        spec.train(cfg)
        wall = time.perf_counter() - t0
        metrics = read_metrics(out / name)
        sps = [v for s, v in metrics["time/sps"] if s > args.learning_starts + cfg.log_every]
        curve = metrics["eval/return"]
        results[name] = {"sps_updating": float(np.median(sps)), "wall_s": wall, "curve": curve}
        rows.append(
            [
                algo,
                precision,
                "yes" if compiled else "no",
                recipe,
                f"{np.median(sps):.0f}",
                f"{wall:.0f}",
                ", ".join(f"{v:.0f}" for _, v in curve),
            ]
        )
        print(
            f"{name}: {np.median(sps):.0f} env steps/s while updating, {wall:.0f} s, returns "
            f"{curve}",
            flush=True,
        )
        write_json(
            out / "gpu.json", {"benchmark": "gpu", "args": args_record(args), "results": results}
        )
    print(
        markdown_table(
            [
                "algorithm",
                "precision",
                "compile",
                "recipe",
                "env steps/s (updating, median)",
                "wall s",
                f"eval return every {args.eval_every:,} steps",
            ],
            rows,
        )
    )


if __name__ == "__main__":
    run_main(main)
