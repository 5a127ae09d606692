"""PPO + gSDE against plain PPO by how often the noise matrix is drawn again (``--gsde-sample-freq``).

The smoothness study's PPO + gSDE rows drew one noise matrix per rollout (-1, SB3's PPO default and
helmsman's until ea94eb3), and on Reacher-v5 they were 64% below plain PPO even after the init fix
(benchmarks/RESULTS.md, "PPO's gSDE noise at initialization"). With one matrix per rollout the
exploration of a whole rollout is one linear function of the features; the RL Zoo's gSDE recipes
draw it every few steps instead (4, now the default). This trains PPO + gSDE at each frequency with
the study's budget and settings (``smoothness.perform``, one torch thread per training, ``--jobs``
at a time) and sets it beside the study's stored plain PPO results and its per-rollout PPO + gSDE
results (kept in ``results-ppo-gsde-per-rollout/``) of the same seeds. Rerunning the command trains
only what is missing.

    python -m benchmarks.gsde_sample_freq --env Reacher-v5 --seeds 0 1 --freqs 4 16 --jobs 2
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from helmsman.studies import smoothness as sm

STUDY_RESULTS = Path("benchmarks/studies/smoothness/results")
PER_ROLLOUT = Path("benchmarks/studies/smoothness/results-ppo-gsde-per-rollout")


def task(env: str, seed: int, freq: int) -> sm.Task:
    return sm.Task(env, seed, f"PPO + gSDE freq{freq}", "ppo", {"gsde": True, "gsde_sample_freq": freq})


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="Reacher-v5")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--freqs", type=int, nargs="+", default=[4, 16])
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("benchmarks/out/gsde-sample-freq"))
    args = p.parse_args(argv)

    tasks = [task(args.env, s, f) for f in args.freqs for s in args.seeds]
    pending = [t for t in tasks if not sm.result_path(args.out, t).exists()]
    with ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        for t, future in [(t, pool.submit(sm.perform, args.out, t, False)) for t in pending]:
            future.result()
            print(f"{t.name} done", flush=True)

    def stored(path: Path) -> dict | None:
        return json.loads(path.read_text()) if path.exists() else None

    rows = {"plain PPO": [stored(STUDY_RESULTS / f"PPO-{args.env}-s{s}.json") for s in args.seeds],
            "gSDE, freq -1 (study)": [stored(PER_ROLLOUT / f"PPO-gSDE-{args.env}-s{s}.json") for s in args.seeds]}
    rows.update({f"gSDE, freq {f}": [stored(sm.result_path(args.out, task(args.env, s, f))) for s in args.seeds]
                 for f in args.freqs})
    plain = [r["eval/return"] for r in rows["plain PPO"] if r]
    print(f"\n{args.env}, seeds {args.seeds}: final eval return per seed, mean, vs plain; jerk (final, 2nd half)\n")
    print("| variant | returns | mean | vs plain | jerk | jerk, 2nd half |\n| --- | --- | --- | --- | --- | --- |")
    for label, rs in rows.items():
        if not all(rs):
            print(f"| {label} | missing | | | | |")
            continue
        rets = [r["eval/return"] for r in rs]
        vs = f"{100 * (np.mean(rets) - np.mean(plain)) / abs(np.mean(plain)):+.1f}%" if len(plain) == len(rs) else ""
        late = [r.get("late/action_jerk") for r in rs]
        late_jerk = f"{np.mean(late):.4f}" if None not in late else "—"
        print(f"| {label} | {' / '.join(f'{v:.2f}' for v in rets)} | {np.mean(rets):.2f} | {vs} | "
              f"{np.mean([r['eval/action_jerk'] for r in rs]):.4f} | {late_jerk} |")


if __name__ == "__main__":
    main()
