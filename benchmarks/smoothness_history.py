"""How stable is a run's smoothness from one evaluation to the next? For study run folders (say
``benchmarks/out/smoothness/runs/TD3-Pendulum-v1-s*``): each run's deterministic evaluations in the
second half of training, their jerk (mean |a_t - a_{t-1}| on [-1, 1]) at the final one, its mean,
min and max over those, and how many of them were bang-bang (sign-flip rate above 0.5). Grouped by
variant (the folder name without its seed): the share of those evaluations that were bang-bang.
A final-evaluation statistic of a run whose policy flips between bang-bang and smooth from one
evaluation to the next measures the coin, not the method (benchmarks/RESULTS.md, "Smoothness from
one evaluation to the next").

    python -m benchmarks.smoothness_history benchmarks/out/smoothness/runs/*-Pendulum-v1-s?
"""

from __future__ import annotations

import json
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from helmsman.metrics import read_metrics

BANG_BANG = 0.5
"""Sign-flip rate above which an evaluation counts as bang-bang (TD3's chatter flips at ~0.8, a
smooth Pendulum policy at ~0.05)."""


def history(run_dir: Path) -> dict[str, float] | None:
    """The run's second-half evaluations, or None for a run that has not finished."""
    m = read_metrics(run_dir)
    if not m.get("eval/action_jerk"):
        return None
    steps = np.array([s for s, _ in m["eval/action_jerk"]])
    if steps[-1] < json.loads((run_dir / "config.json").read_text())["config"]["steps"]:
        return None
    jerk = np.array([v for _, v in m["eval/action_jerk"]])
    flips = np.array([v for _, v in m["eval/sign_flip_rate"]])
    late = steps > steps[-1] / 2
    return {"evals": int(late.sum()), "final": float(jerk[-1]), "mean": float(jerk[late].mean()),
            "min": float(jerk[late].min()), "max": float(jerk[late].max()),
            "bang_bang": int((flips[late] > BANG_BANG).sum()), "final_bang_bang": bool(flips[-1] > BANG_BANG)}


def main(argv: list[str]) -> None:
    groups: dict[str, list[dict[str, float]]] = defaultdict(list)
    print("| run | evals (2nd half) | final jerk | mean | min | max | bang-bang evals |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for run_dir in sorted(Path(p) for p in argv):
        h = history(run_dir)
        if h is None:
            continue
        groups[re.sub(r"-s\d+$", "", run_dir.name)].append(h)
        print(f"| {run_dir.name} | {h['evals']} | {h['final']:.3g} | {h['mean']:.3g} | {h['min']:.3g} | {h['max']:.3g} | "
              f"{h['bang_bang']} |")
    print()
    print("| variant | runs | bang-bang share of 2nd-half evals | runs bang-bang at the final eval | mean jerk, 2nd half |")
    print("| --- | --- | --- | --- | --- |")
    for name, hs in groups.items():
        share = sum(h["bang_bang"] for h in hs) / sum(h["evals"] for h in hs)
        print(f"| {name} | {len(hs)} | {100 * share:.0f}% | {sum(h['final_bang_bang'] for h in hs)} | "
              f"{np.mean([h['mean'] for h in hs]):.3g} |")


if __name__ == "__main__":
    main(sys.argv[1:])
