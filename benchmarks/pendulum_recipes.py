"""Pendulum-v1 sample-efficiency check of one recipe: does the evaluation return stay >= -200 at
every evaluation from 2,000 env steps on, for every seed? (issue 8)

A recipe is an algorithm and a preset (``sac --preset pendulum-droq``, ``crossq``, ``tqc``...).
Evaluation every 1,000 steps, 10 deterministic episodes seeded 1,000,000 + i. Seeds run one
process each (``--jobs`` at a time, one torch thread each).

    python benchmarks/pendulum_recipes.py --algo sac --preset pendulum-droq --seeds 0-4 --steps 5000 --jobs 2
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from common import parse_overrides, parse_seeds, write_json

import helmsman

THRESHOLD, FROM_STEP = -200.0, 2_000


def run(algo: str, preset: str, seed: int, steps: int, overrides: dict) -> dict:
    run_dir = tempfile.mkdtemp(prefix=f"helmsman-{algo}-")
    t0 = time.perf_counter()
    result = helmsman.train(algo, "Pendulum-v1", steps=steps, seed=seed, run_dir=run_dir, preset=preset,
                            eval_every=1_000, eval_episodes=10, tensorboard=False, threads=1, **overrides)
    wall = time.perf_counter() - t0
    curve = result.metrics()["eval/return"]
    shutil.rmtree(run_dir)
    return {"curve": curve, "wall_s": wall}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="sac")
    parser.add_argument("--preset", default="auto")
    parser.add_argument("--seeds", default="0-4")
    parser.add_argument("--steps", type=int, default=5_000)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="config overrides on top of the preset, e.g. --set utd_ratio=2 learning_starts=500")
    parser.add_argument("--out", default="")
    args = parser.parse_args()
    seeds = parse_seeds(args.seeds)
    overrides = parse_overrides(args.set)
    with ProcessPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(run, args.algo, args.preset, s, args.steps, overrides) for s in seeds]
        results = {s: f.result() for s, f in zip(seeds, futures, strict=True)}
    extra = "".join(f" {k}={v}" for k, v in overrides.items())
    print(f"\n{args.algo} --preset {args.preset}{extra}, Pendulum-v1, {args.steps:,} steps\n")
    print("| seed | eval return at 1k, 2k, ... | min from 2k on | holds >= -200 from 2k | wall s |")
    print("| --- | --- | --- | --- | --- |")
    holds = []
    for seed, r in results.items():
        later = [v for s, v in r["curve"] if s >= FROM_STEP]
        r["min_from_2k"] = min(later)
        holds.append(r["min_from_2k"] >= THRESHOLD)
        print(f"| {seed} | {', '.join(f'{v:.0f}' for _, v in r['curve'])} | {r['min_from_2k']:.1f} | "
              f"{'yes' if holds[-1] else 'no'} | {r['wall_s']:.0f} |")
    finals = np.array([r["curve"][-1][1] for r in results.values()])
    print(f"\nseeds holding: {sum(holds)}/{len(holds)}; final {finals.mean():.1f} +- {finals.std():.1f}")
    tag = "".join(f"-{k}{v}" for k, v in overrides.items())
    out = args.out or f"benchmarks/out/pendulum-{args.algo}-{args.preset}{tag}.json"
    write_json(out, {"benchmark": "pendulum_recipes", "args": vars(args), "results": results})


if __name__ == "__main__":
    main()
