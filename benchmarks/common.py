"""Shared pieces of the benchmark scripts: machine description, SB3 policy adapter, timing
(device sync, interleaved repetitions, medians), JSON records and threshold summaries.

Seeds, tables, atomic writes, ``key=value`` settings and process pools come from helmsman itself
(``helmsman.tools.sweep``, ``helmsman.tools.report``, ``helmsman.training.checkpoints``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
import torch

from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import atomic_write


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = f", GPU {torch.cuda.get_device_name()}" if torch.cuda.is_available() else ""
    threads = torch.get_num_threads()
    return f"{os.cpu_count()} cores ({cpu}), torch {torch.__version__}, {threads} threads{gpu}"


def git_rev() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
    except OSError:
        return "?"


class SB3Policy:
    """Stable-Baselines3 model seen through helmsman's ``act(obs, deterministic)`` protocol;
    with ``vec_normalize`` (a ``VecNormalize``), raw observations get its frozen statistics."""

    def __init__(self, model, vec_normalize=None) -> None:  # noqa: ANN001
        self.model, self.norm = model, vec_normalize

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        if self.norm is not None:
            obs = self.norm.normalize_obs(obs)
        action, _ = self.model.predict(obs, deterministic=deterministic)
        return action


def write_json(path: str | os.PathLike, payload: dict) -> None:
    """``payload`` with the date, machine and commit, written atomically as indented JSON."""
    payload = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "commit": git_rev(),
        **payload,
    }
    atomic_write(path, json.dumps(payload, indent=2, default=str))


def args_record(args: Any) -> dict[str, Any]:
    """A script's arguments (a tyro dataclass) for its JSON record."""
    return dataclasses.asdict(args)


def run_main(main: Callable[[], None]) -> None:
    """Run a script's ``main``; a helmsman error (bad seeds, an unknown setting...) ends it with
    its one-sentence message instead of a traceback."""
    try:
        main()
    except HelmsmanError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(1) from None


def end_workers_with_the_driver(pool: Any) -> None:
    """Have SIGTERM or SIGINT to a benchmark's driver end its process pool's workers too. Killed
    alone, the driver leaves its spawned workers training; a rerun then starts second copies of
    the same jobs, writing the same folders (seen once: two SB3 runs of one job for an hour). The
    workers' jobs are resumable, so a rerun goes on from their last chunks."""
    import signal

    def stop(signum: int, frame: Any) -> None:
        workers = list(getattr(pool, "_processes", {}).values())
        for proc in workers:
            proc.terminate()  # a helmsman training checkpoints on SIGTERM and returns
        deadline = time.monotonic() + 180  # time to write a checkpoint with its replay buffer
        for proc in workers:
            proc.join(max(0.0, deadline - time.monotonic()))
        for proc in workers:
            if proc.is_alive():  # done, or idle: waiting for a job that will not come
                proc.kill()
        os._exit(128 + signum)  # the pool's own shutdown would wait on the ended workers

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)


# -- timing ----------------------------------------------------------------------------------------
def sync(device: torch.device | str = "cpu") -> None:
    """Wait for the device's queued work (CUDA kernels run asynchronously); no-op on CPU."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def per_second(fn: Callable[[], object], count: int, device: torch.device | str = "cpu") -> float:
    """``count / seconds`` of one call of ``fn`` (which does ``count`` of something), the device
    synchronized before the clock starts and before it stops."""
    sync(device)
    t0 = time.perf_counter()
    fn()
    sync(device)
    return count / (time.perf_counter() - t0)


def interleave(
    runners: dict[str, Callable[[], float]], reps: int, label: str = ""
) -> dict[str, list[float]]:
    """Call every runner once per repetition, in turn (A, B, A, B, ...), so that a change in the
    machine's load hits both alike; returns ``{name: [value per repetition]}``."""
    values: dict[str, list[float]] = {name: [] for name in runners}
    for rep in range(reps):
        for name, run in runners.items():
            values[name].append(run())
        now = ", ".join(f"{name} {v[-1]:.4g}" for name, v in values.items())
        print(f"  {label} [{rep + 1}/{reps}] {now}", flush=True)
    return values


def median(values: Sequence[float]) -> float:
    return statistics.median(values)


# -- learning curves -------------------------------------------------------------------------------
def sweep_curves(result: Any, metric: str = "eval/return") -> dict[int, dict[str, Any]]:
    """Per seed of a one-setting :func:`helmsman.tools.sweep.sweep`: the metric's curve read from
    the trial's run folder, the trial's wall time (its last session's, when it was resumed) and
    folder."""
    from helmsman.training.metrics import read_metrics

    if result.failed:
        first = result.trials[result.failed[0]]
        raise HelmsmanError(
            f"{len(result.failed)} trial(s) did not complete ({result.failed[0]}: "
            f"{first['status']}, {first['error']}); see {result.out}/sweep.json."
        )
    out = {}
    for entry in result.trials.values():
        run_dir = result.out / entry["run_dir"]
        out[entry["seed"]] = {
            "curve": read_metrics(run_dir)[metric],
            "wall_s": entry["wall_s"],
            "run_dir": str(run_dir),
        }
    return out


def first_reaching(curve: list[tuple[int, float]], threshold: float) -> int | None:
    """The first evaluation step whose return is ``>= threshold``, or None."""
    return next((s for s, v in curve if v >= threshold), None)


def first_reach_summary(runs: list[dict]) -> str:
    """``"median, max"`` of the runs' ``first_step_at_threshold``, or how many seeds never got
    there."""
    reached = [
        r["first_step_at_threshold"] for r in runs if r["first_step_at_threshold"] is not None
    ]
    if len(reached) < len(runs):
        return f"{len(runs) - len(reached)} seed(s) never"
    return f"{int(np.median(reached))}, {max(reached)}"
