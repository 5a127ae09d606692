"""Does bfloat16 change what is learned? The same runs at --precision float32 and bf16, side by
side.

For each seed: one run per precision (interleaved), its evaluation curve and wall time; then, on a
batch from the float32 run's replay buffer, the bf16 Q-values of its final critic against float32
and float64 (``q_rel_err``: max |Q_bf16 - Q_f64| / mean |Q_f64|).

    python -m benchmarks.precision --algo sac --env Pendulum-v1 --seeds 0-2 --steps 10000
    python -m benchmarks.precision --algo crossq --env HalfCheetah-v5 --seeds 0 --steps 100000 \
        --eval-every 10000
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from benchmarks.common import args_record, run_main, write_json
from helmsman.algos import get
from helmsman.core.buffers import ReplayBuffer
from helmsman.tools.report import markdown_table
from helmsman.tools.sweep import parse_seeds
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.precision import autocast
from helmsman.training.runs import RunDir


@dataclass(frozen=True)
class Args:
    algo: str = "sac"
    """An off-policy algorithm (sac, td3, crossq, tqc)."""
    env: str = "Pendulum-v1"
    """Gymnasium env id (the algorithm's preset for it applies)."""
    seeds: str = "0-1"
    """Seeds: a range (0-2), a list (0,3) or both."""
    steps: int = 10_000
    """Env steps per run."""
    eval_every: int = 1_000
    """Env steps between evaluations."""
    threads: int = 1
    """Torch threads per run."""
    out: str = ""
    """JSON path (default: benchmarks/out/precision-ALGO-ENV.json); run folders beside it."""


def q_error(run_dir: Path, spec, cfg) -> dict[str, float]:  # noqa: ANN001
    """bf16 and float32 Q-values of the run's final critic on 1,024 of its stored transitions."""
    ckpt = load_checkpoint(RunDir(run_dir).last)
    obs_dim, action_dim = ckpt["buffer"]["obs"].shape[1], ckpt["buffer"]["action"].shape[1]
    low, high = ckpt["action_low"].numpy(), ckpt["action_high"].numpy()
    algo = spec.build(cfg, obs_dim, action_dim, low, high, torch.device("cpu"))
    algo.agent.load_state_dict(ckpt["agent"])
    algo.agent.eval()
    buffer = ReplayBuffer(cfg.buffer_size, obs_dim, action_dim)
    buffer.load_state_dict(ckpt["buffer"])
    batch = buffer.sample(1024, torch.Generator().manual_seed(0))
    critic = algo.agent.critic
    with torch.no_grad():
        q32 = critic(batch.obs, batch.action)
        with autocast("bf16", torch.device("cpu")):
            q16 = critic(batch.obs, batch.action)
        q64 = critic.double()(batch.obs.double(), batch.action.double())
    scale = q64.abs().mean().item()
    return {
        "q_rel_err_bf16": (q16 - q64).abs().max().item() / scale,
        "q_rel_err_float32": (q32 - q64).abs().max().item() / scale,
        "q_mean": q64.mean().item(),
    }


def main() -> None:
    args = tyro.cli(Args, description=__doc__, prog="python -m benchmarks.precision")
    spec = get(args.algo)
    out = Path(args.out or f"benchmarks/out/precision-{args.algo}-{args.env}.json")
    results: dict[str, dict[str, dict]] = {}
    for seed in parse_seeds(args.seeds):
        for precision in ("float32", "bf16"):
            run_dir = out.with_suffix("") / f"{precision}-seed{seed}"
            cfg = spec.make_config(args.env, seed=seed, steps=args.steps,
                                   eval_every=args.eval_every, threads=args.threads,
                                   precision=precision, run_dir=str(run_dir), tensorboard=False,
                                   progress=False)
            t0 = time.perf_counter()
            spec.train(cfg, resume=(run_dir / "config.json").exists())
            curve = read_metrics(run_dir)["eval/return"]
            results.setdefault(precision, {})[str(seed)] = {
                "curve": curve,
                "wall_s": time.perf_counter() - t0,
            }
            print(
                f"{precision:8s} seed {seed}: final {curve[-1][1]:.1f}  wall "
                f"{time.perf_counter() - t0:.0f}s",
                flush=True,
            )
        results["float32"][str(seed)].update(
            q_error(out.with_suffix("") / f"float32-seed{seed}", spec, cfg)
        )
        write_json(out, {"benchmark": "precision", "args": args_record(args), "results": results})
    rows = []
    for precision, runs in results.items():
        finals = np.array([r["curve"][-1][1] for r in runs.values()])
        errs = [r["q_rel_err_bf16"] for r in runs.values() if "q_rel_err_bf16" in r]
        rows.append(
            [
                precision,
                len(runs),
                f"{finals.mean():.1f} +- {finals.std():.1f}",
                f"{np.median([r['wall_s'] for r in runs.values()]):.0f}",
                f"{max(errs):.2e}" if errs else "",
            ]
        )
    print(
        markdown_table(
            [
                "precision",
                "seeds",
                "final eval return",
                "wall s / run (median)",
                "bf16 Q max rel. error (float32 critic)",
            ],
            rows,
        )
    )


if __name__ == "__main__":
    run_main(main)
