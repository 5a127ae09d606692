"""Pendulum-v1 check of one recipe (issue 8): does the evaluation return stay >= -200 at every
evaluation from 2,000 env steps on, for every seed?

A recipe is an algorithm, a preset and ``--set`` overrides. The seeds run as a helmsman sweep
(Ray trials, ``--jobs`` at a time, one torch thread each) whose run folders stay in
``--sweep-dir``: the same command again resumes it or, when complete, only reports.

    python -m benchmarks.pendulum_recipes --algo sac --preset pendulum-droq --seeds 0-4 --steps \
        5000 --jobs 2
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import tyro

from benchmarks.common import args_record, run_main, sweep_curves, write_json
from helmsman.tools.parsing import parse_assignment
from helmsman.tools.report import format_value, markdown_table
from helmsman.tools.sweep import Space, sweep

ENV = "Pendulum-v1"
THRESHOLD, FROM_STEP = -200.0, 2_000
# Every seed's evaluation: every 1,000 env steps, 10 deterministic episodes seeded 1,000,000 + i.
EVALUATION = {"eval_every": 1_000, "eval_episodes": 10, "tensorboard": False}


@dataclass(frozen=True)
class Args:
    algo: str = "sac"
    """Algorithm of the recipe (sac, crossq, tqc, ...)."""
    preset: str = "auto"
    """Preset of the recipe ('auto': Pendulum's, 'none': the plain defaults)."""
    seeds: str = "0-4"
    """Seeds: a range (0-4), a list (0,3) or both (0-2,7)."""
    steps: int = 5_000
    """Env steps per seed."""
    jobs: int = 2
    """Seeds trained at a time, one process and one torch thread each."""
    set: tuple[str, ...] = ()
    """FIELD=VALUE config overrides on top of the preset, read as the field's type: --set
    utd_ratio=2 learning_starts=500."""
    out: str = ""
    """JSON path (default: benchmarks/out/pendulum-ALGO-PRESET[-FIELDVALUE...].json)."""
    sweep_dir: str = ""
    """Sweep folder holding the run folders (default: the JSON path without .json)."""


def main() -> None:
    args = tyro.cli(Args, description=__doc__, prog="python -m benchmarks.pendulum_recipes")
    space = Space.of(args.algo)
    texts = dict(parse_assignment(text, "--set") for text in args.set)
    # Each key's value as its config field's type (an unknown key or a bad value fails here).
    typed = {key: next(iter(space.expand({key: text}).values())) for key, text in texts.items()}
    tag = "".join(f"-{k}{format_value(v)}" for k, v in typed.items())
    out = args.out or f"benchmarks/out/pendulum-{args.algo}-{args.preset}{tag}.json"
    sweep_dir = args.sweep_dir or out.removesuffix(".json")

    result = sweep(args.algo, ENV, seeds=args.seeds, overrides={**EVALUATION, **texts},
                   steps=args.steps, preset=args.preset, out=sweep_dir, num_cpus=args.jobs)
    results = dict(sorted(sweep_curves(result).items()))

    extra = "".join(f" {k}={format_value(v)}" for k, v in typed.items())
    print(f"\n{args.algo} --preset {args.preset}{extra}, {ENV}, {args.steps:,} steps\n")
    rows, holds = [], []
    for seed, r in results.items():
        later = [v for s, v in r["curve"] if s >= FROM_STEP]
        r["min_from_2k"] = min(later) if later else None  # None: the run ended before 2k
        holds.append(r["min_from_2k"] is not None and r["min_from_2k"] >= THRESHOLD)
        rows.append(
            [
                seed,
                ", ".join(f"{v:.0f}" for _, v in r["curve"]),
                "-" if r["min_from_2k"] is None else f"{r['min_from_2k']:.1f}",
                "yes" if holds[-1] else "no",
                f"{r['wall_s']:.0f}",
            ]
        )
    print(
        markdown_table(
            [
                "seed",
                "eval return at 1k, 2k, ...",
                "min from 2k on",
                "holds >= -200 from 2k",
                "wall s",
            ],
            rows,
        )
    )
    finals = np.array([r["curve"][-1][1] for r in results.values()])
    print(
        f"\nseeds holding: {sum(holds)}/{len(holds)}; final {finals.mean():.1f} +- "
        f"{finals.std():.1f}"
    )
    write_json(
        out,
        {
            "benchmark": "pendulum_recipes",
            "args": args_record(args),
            "sweep_dir": str(result.out),
            "results": results,
        },
    )
    print(f"wrote {out}; run folders in {result.out}")


if __name__ == "__main__":
    run_main(main)
