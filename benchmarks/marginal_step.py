"""Marginal wall time per env step of the command a user types, beside the peer (issue 44).

One run of ``helmsman train ALGO --env HalfCheetah-v5`` with nothing but the env named (the
``mujoco`` preset, ``--compile auto``, helmsman's thread choice), and Stable-Baselines3's SAC or
sb3-contrib's CrossQ with the same settings (``benchmarks.sample_efficiency.sb3_model``) at
torch's default threads. Both start learning at env step ``--learning-starts`` (1,000, so that
every step of the window has one update) and are timed from env step ``--start`` to ``--stop``
(2,000 to 4,000): start-up, the compile decision, compiling and the first updates fall before the
window. Each run is a fresh process, as a user's would be; repetitions alternate helmsman and the
peer so that both see the same load. Extra helmsman settings (``--helmsman-extra compile=false``)
time a flag beside the default.

    python -m benchmarks.marginal_step --algo sac --reps 3
    python -m benchmarks.marginal_step --algo crossq --reps 3
    python -m benchmarks.marginal_step --algo sac --reps 3 --variants default no-compile
    python -m benchmarks.marginal_step --algo crossq --reps 3 --variants default float32
    python -m benchmarks.marginal_step --algo sac --reps 3 --isa avx2   # an AVX2-only CPU, emulated

``--isa avx2`` runs both libraries as on a CPU without AVX-512 and bfloat16 units: MKL, oneDNN
and ATen's kernels limited to AVX2 (``MKL_ENABLE_INSTRUCTIONS``, ``ONEDNN_MAX_CPU_ISA``,
``ATEN_CPU_CAPABILITY``), inductor's C++ kernels built for 256-bit vectors, and helmsman's
``--precision auto`` seeing no bfloat16 units. MKL does not take its limit on an AMD CPU (a
512x512 product ran at the same rate with ``MKL_ENABLE_INSTRUCTIONS=SSE4_2``), so the float32
products run as they do natively, for both libraries alike; on a Zen 4 EPYC, whose AVX-512 runs
on 256-bit units, their rate is close to a Zen 3 EPYC's AVX2 at the same clock. It is an
emulation, named as one beside every figure it gives.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tyro

from benchmarks.common import args_record, machine, median, run_main, write_json
from benchmarks.sample_efficiency import Job, sb3_model
from helmsman.algos import get
from helmsman.tools.report import markdown_table
from helmsman.training.envs import make_env

ENV = "HalfCheetah-v5"
LONG = 1_000_000  # the default run length: what auto's decision sees
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "no-compile": {"compile": False},
    "compile": {"compile": True},
    "float32": {"precision": "float32"},
    "bf16": {"precision": "bf16"},
}


@dataclass
class Args:
    algo: str = "sac"
    """sac or crossq (any off-policy algorithm with a peer in sample_efficiency.sb3_model)."""
    reps: int = 3
    start: int = 2_000
    stop: int = 4_000
    learning_starts: int = 1_000
    variants: list[str] = field(default_factory=lambda: ["default"])
    """helmsman variants to time (keys of VARIANTS); the peer runs once per repetition."""
    peer: bool = True
    env: str = ENV
    out: str = ""
    """JSON record (default benchmarks/out/marginal-ALGO.json)."""
    one: str = ""
    """internal: run one measurement (``helmsman:VARIANT`` or ``peer``) and print its JSON."""
    isa: str = ""
    """avx2: emulate a CPU with AVX2 only (no AVX-512, no bfloat16 units) for both libraries;
    empty: this CPU as it is."""


ISA_ENV = {"avx2": {"MKL_ENABLE_INSTRUCTIONS": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2",
                    "ATEN_CPU_CAPABILITY": "avx2"}}
"""What ``--isa`` sets in each measurement's environment (the libraries read it at start)."""


def emulate_isa(isa: str) -> None:
    """In a helmsman measurement: inductor's vectors at ``isa``'s width, and no bfloat16 units
    for ``--precision auto`` (its environment has limited the libraries already)."""
    if isa != "avx2":
        return
    import torch._inductor.config as inductor_config

    import helmsman.training.precision as precision

    inductor_config.cpp.simdlen = 256
    precision.has_bf16_units = lambda device: False


class Clock:
    """Wall time at env steps ``start`` and ``stop`` (the step counts each library reports)."""

    def __init__(self, start: int, stop: int) -> None:
        self.start, self.stop, self.marks = start, stop, {}

    def mark(self, step: int) -> None:
        for at in (self.start, self.stop):
            if step >= at and at not in self.marks:
                self.marks[at] = time.perf_counter()

    def ms_per_step(self) -> float:
        return 1000 * (self.marks[self.stop] - self.marks[self.start]) / (self.stop - self.start)


def helmsman_one(args: Args, variant: str) -> dict[str, Any]:
    emulate_isa(args.isa)
    spec = get(args.algo)
    clock = Clock(args.start, args.stop)

    class Hook:
        def on_step(self, step: int, transitions: Any) -> None:
            clock.mark(step)

    with tempfile.TemporaryDirectory() as tmp:
        cfg = spec.make_config(args.env, "auto", steps=LONG, run_dir=tmp, progress=False,
                               tensorboard=False, learning_starts=args.learning_starts,
                               eval_every=LONG, checkpoint_every=LONG, **VARIANTS[variant])
        spec.train(cfg, stop_at=args.stop + 1, callbacks=[Hook()])
        decision = json.loads((Path(tmp) / "config.json").read_text()).get("compile")
    import torch

    return {"ms": clock.ms_per_step(), "threads": torch.get_num_threads(), "compile": decision}


def peer_one(args: Args) -> dict[str, Any]:
    from stable_baselines3.common.callbacks import BaseCallback

    clock = Clock(args.start, args.stop)

    class Hook(BaseCallback):
        def _on_step(self) -> bool:
            clock.mark(int(self.num_timesteps))
            return True

    env = make_env(args.env)
    model = sb3_model(Job("sb3", args.algo, args.env, 0), env, LONG)
    model.learning_starts = args.learning_starts
    model.learn(total_timesteps=args.stop + 1, callback=Hook())
    import torch

    return {"ms": clock.ms_per_step(), "threads": torch.get_num_threads()}


def measure(args: Args, which: str) -> dict[str, Any]:
    """One measurement in a fresh process (``--one``), its JSON read back."""
    cmd = [sys.executable, "-m", "benchmarks.marginal_step", "--algo", args.algo, "--env",
           args.env, "--start", str(args.start), "--stop", str(args.stop), "--learning-starts",
           str(args.learning_starts), "--one", which] + (["--isa", args.isa] if args.isa else [])
    env = {**os.environ, **ISA_ENV.get(args.isa, {})}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if done.returncode:
        raise SystemExit(f"{which} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    args = tyro.cli(Args)
    if args.one:
        kind, _, variant = args.one.partition(":")
        result = peer_one(args) if kind == "peer" else helmsman_one(args, variant)
        print(json.dumps(result))
        return
    names = [f"helmsman:{v}" for v in args.variants] + (["peer"] if args.peer else [])
    runs: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    for rep in range(args.reps):
        for name in names:
            runs[name].append(measure(args, name))
            print(f"  [{rep + 1}/{args.reps}] {name}: {runs[name][-1]}", flush=True)
    rows = []
    for name, values in runs.items():
        ms = [r["ms"] for r in values]
        # the ratio within each repetition (the peer ran beside it), then their median
        ratios = ([p["ms"] / r["ms"] for r, p in zip(values, runs["peer"], strict=True)]
                  if args.peer and name != "peer" else [])
        ratio = f"{median(ratios):.2f}x ({min(ratios):.2f}-{max(ratios):.2f})" if ratios else ""
        decision = values[0].get("compile")
        compiled = "" if decision is None else str(bool(decision.get("compile")))
        rows.append([name, f"{median(ms):.2f}", f"{min(ms):.2f}-{max(ms):.2f}", ratio, compiled,
                     str(values[0]["threads"])])
    emulated = f", emulating an {args.isa.upper()}-only CPU" if args.isa else ""
    print(f"\n{args.algo} on {args.env}, ms per env step from {args.start} to {args.stop}; "
          f"{machine()}{emulated}")
    print(markdown_table(["run", "median ms", "range", "peer / run (per repetition)",
                          "auto compiled", "threads"], rows))
    out = args.out or f"benchmarks/out/marginal-{args.algo}.json"
    write_json(out, {"args": args_record(args), "machine": machine(), "isa": args.isa or "native",
                     "runs": runs,
                     "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())})


if __name__ == "__main__":
    run_main(main)
