"""Does ``torch.compile`` of the whole update pay on this CPU? Updates per second of one
algorithm's update, eager against compiled (inductor, with and without its C++ wrapper, and with
compiled autograd so that the backward joins the graph), interleaved repetitions, one process.

The compiled function is the algorithm's whole update as the training loop calls it: losses,
gradients, the optimizers' steps and the Polyak update together; ``compile`` is what
``--compile`` runs (SAC's traceable update: torch.func gradients and Adam on the optimizers' own
state, one graph), the other compiled modes take the eager update, whose graphs break at every
``zero_grad`` and ``backward``. Each mode has its own agent
built from the same seed, in a process of its own (dynamo keys its cache on the code, so two
modes in one process would share, and overflow, one cache), and every mode is fed the same
batches. Repetitions alternate the modes' processes. Random transitions of
HalfCheetah's shapes (17-d observations, 6-d actions); batch 256. Compile time is printed apart.

    python -m benchmarks.compile_update --algo sac --width 256 --reps 3
    python -m benchmarks.compile_update --algo crossq --width 512 --modes eager compile \
        --precision bf16 --reps 3
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
import tyro

from benchmarks.common import interleave, median, run_main
from benchmarks.update_rate import fresh_update
from helmsman.core.buffers import ReplayBuffer
from helmsman.errors import HelmsmanError
from helmsman.training.offpolicy import compiled_update
from helmsman.training.precision import autocast

MODES = ("eager", "compile", "compile-breaks", "compile-cpp", "compile-ca")


@dataclass(frozen=True)
class Args:
    algo: str = "sac"
    """Algorithm whose update is timed (sac, td3, crossq, tqc)."""
    width: int = 256
    """Hidden width of the critics (and of SAC's and TD3's actor)."""
    modes: tuple[str, ...] = MODES
    """eager; compile (what --compile runs: the algorithm's traceable update where it offers one,
    else its update); of the eager update with its graph breaks: compile-breaks (inductor),
    compile-cpp (inductor's C++ wrapper), compile-ca (compiled autograd)."""
    threads: int = 1
    updates: int = 200
    """Updates timed per repetition and mode."""
    reps: int = 3
    precision: str = "float32"
    """float32, or bf16 (autocast, as ``--precision bf16`` trains)."""
    worker: str = ""
    """Internal: run one mode in this process and print its rate as JSON."""


def compile_settings(mode: str) -> contextlib.AbstractContextManager:
    """The inductor and dynamo settings a mode compiles under (they are read when it compiles)."""
    import torch._dynamo.config as dynamo_config
    import torch._inductor.config as inductor_config

    if mode == "compile-cpp":
        return inductor_config.patch(cpp_wrapper=True)
    if mode == "compile-ca":
        return dynamo_config.patch(compiled_autograd=True)
    return contextlib.nullcontext()


def make_update(algo: str, width: int, mode: str) -> tuple[Callable, ReplayBuffer, float]:
    """The update of a fresh agent (seed 0) in ``mode``, its buffer, and the seconds its first
    five calls took (compilation included)."""
    torch.manual_seed(0)
    built, buffer, cfg = fresh_update(algo, width)
    if mode == "eager":
        update = built.update
    elif mode == "compile":
        update = compiled_update(built, cfg, torch.device("cpu"))
    else:
        update = torch.compile(built.update)
    t0 = time.perf_counter()
    for i in range(5):
        update(buffer.sample(256), i)
    return update, buffer, time.perf_counter() - t0


def worker(algo: str, width: int, mode: str, threads: int, updates: int, precision: str) -> None:
    """One mode in this process: compile (unless eager), time ``updates`` updates, print JSON."""
    torch.set_num_threads(threads)
    # read when it compiles, and (compiled autograd) at every backward
    with compile_settings(mode), autocast(precision, torch.device("cpu")):
        update, buffer, seconds = make_update(algo, width, mode)
        torch.manual_seed(1)
        batches = [buffer.sample(256) for _ in range(updates)]
        t0 = time.perf_counter()
        for i, batch in enumerate(batches):
            update(batch, i)
        elapsed = time.perf_counter() - t0
    print(json.dumps({"rate": updates / elapsed, "first": seconds}))


def main(args: Args) -> None:
    unknown = sorted(set(args.modes) - set(MODES))
    if unknown:
        raise HelmsmanError(f"unknown mode(s) {unknown}; pick from {list(MODES)}.")
    first: dict[str, float] = {}

    def rate(mode: str) -> float:
        cmd = [
            sys.executable,
            "-m",
            "benchmarks.compile_update",
            "--worker",
            mode,
            "--algo",
            args.algo,
            "--width",
            str(args.width),
            "--threads",
            str(args.threads),
            "--updates",
            str(args.updates),
            "--precision",
            args.precision,
        ]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise HelmsmanError(
                f"the {mode} worker failed: {done.stderr.strip().splitlines()[-1:]}"
            )
        result = json.loads(done.stdout.strip().splitlines()[-1])
        first.setdefault(mode, result["first"])
        return result["rate"]

    values = interleave(
        {m: (lambda m=m: rate(m)) for m in args.modes},
        args.reps,
        f"{args.algo} width {args.width} {args.precision}",
    )
    base = median(values["eager"]) if "eager" in values else None
    for mode, v in values.items():
        ratio = f" ({median(v) / base:.2f}x eager)" if base else ""
        print(
            f"{args.algo} width {args.width}, {args.precision}, {args.threads} thread(s), {mode}: "
            f"{median(v):.1f} updates/s{ratio}; "
            f"first 5 updates {first[mode]:.1f} s (compilation, first run)"
        )


if __name__ == "__main__":
    cli = tyro.cli(Args)
    run_main(
        lambda: (
            worker(cli.algo, cli.width, cli.worker, cli.threads, cli.updates, cli.precision)
            if cli.worker
            else main(cli)
        )
    )
