"""Shared pieces of the benchmark scripts: machine description, seeds, SB3 policy adapter,
timing (device sync, interleaved repetitions, medians) and Markdown tables."""

from __future__ import annotations

import ast
import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable, Sequence
from datetime import date
from pathlib import Path

import numpy as np
import torch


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
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,3"`` -> [0, 3]."""
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def parse_overrides(pairs: list[str]) -> dict:
    """``["utd_ratio=2", "critic_hidden=(256,256)"]`` -> ``{"utd_ratio": 2, "critic_hidden": (256, 256)}``
    (values read as Python literals, else kept as strings)."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"override {pair!r} is not FIELD=VALUE; write it like utd_ratio=2.")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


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


def write_json(path: str, payload: dict) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    payload = {"date": date.today().isoformat(), "machine": machine(), "commit": git_rev(), **payload}
    Path(path).write_text(json.dumps(payload, indent=2))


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


def interleave(runners: dict[str, Callable[[], float]], reps: int,
               label: str = "") -> dict[str, list[float]]:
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


# -- output ----------------------------------------------------------------------------------------
def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub Markdown table of strings."""
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def first_reaching(curve: list[tuple[int, float]], threshold: float) -> int | None:
    """The first evaluation step whose return is ``>= threshold``, or None."""
    return next((s for s, v in curve if v >= threshold), None)


def first_reach_summary(runs: list[dict]) -> str:
    """``"median, max"`` of the runs' ``first_step_at_threshold``, or how many seeds never got there."""
    reached = [r["first_step_at_threshold"] for r in runs if r["first_step_at_threshold"] is not None]
    if len(reached) < len(runs):
        return f"{len(runs) - len(reached)} seed(s) never"
    return f"{int(np.median(reached))}, {max(reached)}"
