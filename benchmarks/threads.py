"""Wall time of short training runs by torch thread count, on idle cores and beside a neighbour.

Each run is ``helmsman train`` in its own process with ``--threads N`` (0: helmsman's choice);
"loaded" runs it while another helmsman training (SAC on HalfCheetah, one thread) keeps one core
busy, as a sweep, a second experiment or a browser would.

    python -m benchmarks.threads --out benchmarks/out/threads.json
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from benchmarks.common import args_record, run_main, write_json
from helmsman.tools.report import markdown_table


@dataclass(frozen=True)
class Args:
    out: str = "benchmarks/out/threads.json"
    """JSON file for the measurements (a Markdown table is printed too)."""
    threads: tuple[int, ...] = (0, 1, 2)
    """Thread counts to time (0: helmsman's choice)."""
    reps: int = 1
    """Repetitions of every (job, threads, load) cell; the median is reported."""
    loads: tuple[str, ...] = ("idle", "loaded")
    """Machine states to time in."""
    runs: tuple[str, ...] = ()
    """Names of the runs to time (default: all of JOBS), e.g. 'sac Pendulum 3k'."""


ALL_JOBS = {  # name -> helmsman train arguments
    "td3 Pendulum 3k": ["td3", "--env", "Pendulum-v1", "--steps", "3000"],
    "sac Pendulum 3k": ["sac", "--env", "Pendulum-v1", "--steps", "3000"],
    "crossq Pendulum 2k": ["crossq", "--env", "Pendulum-v1", "--steps", "2000"],
    "ppo HalfCheetah 8k": [
        "ppo",
        "--env",
        "HalfCheetah-v5",
        "--steps",
        "8192",
        "--eval-every",
        "8192",
        "--eval-episodes",
        "2",
    ],
}


def neighbour(folder: Path) -> subprocess.Popen:
    """A one-thread SAC training on HalfCheetah that keeps one core busy until it is stopped."""
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "helmsman.tools.cli",
            "train",
            "sac",
            "--env",
            "HalfCheetah-v5",
            "--steps",
            "10000000",
            "--learning-starts",
            "100",
            "--threads",
            "1",
            "--no-progress",
            "--no-tensorboard",
            "--run-dir",
            str(folder / "neighbour"),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def time_run(job: list[str], threads: int, folder: Path) -> float:
    run_dir = Path(tempfile.mkdtemp(dir=folder))
    t0 = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "helmsman.tools.cli",
            "train",
            *job,
            "--threads",
            str(threads),
            "--no-progress",
            "--no-tensorboard",
            "--run-dir",
            str(run_dir / "run"),
        ],
        check=True,
        capture_output=True,
    )
    return time.perf_counter() - t0


def main(args: Args) -> None:
    jobs = {k: v for k, v in ALL_JOBS.items() if not args.runs or k in args.runs}
    results: dict[str, dict[str, list[float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for load in args.loads:
            other = neighbour(folder) if load == "loaded" else None
            try:
                if other is not None:
                    time.sleep(8.0)  # past its imports and into its updates
                for name, job in jobs.items():
                    # repetition-major: every thread count once per round, so a drift of the
                    # machine's speed over the minutes spreads over all of them alike
                    for _ in range(args.reps):
                        for threads in args.threads:
                            key = f"{load}|{name}|{threads}"
                            results.setdefault(key, {"seconds": []})["seconds"].append(
                                time_run(job, threads, folder)
                            )
                            print(key, results[key], flush=True)
            finally:
                if other is not None:
                    other.kill()
                    other.wait()
    rows = []
    for load in args.loads:
        for name in jobs:
            cells = {
                t: sorted(results[f"{load}|{name}|{t}"]["seconds"])[args.reps // 2]
                for t in args.threads
            }
            rows.append(
                [
                    load,
                    name,
                    *(f"{cells[t]:.1f}" for t in args.threads),
                    f"{cells[0] / min(cells[t] for t in args.threads if t):.2f}"
                    if 0 in cells
                    else "-",
                ]
            )
    headers = [
        "machine",
        "run",
        *(("auto" if t == 0 else f"{t} thread(s)") + " s" for t in args.threads),
        "auto / best fixed",
    ]
    table = markdown_table(headers, rows)
    print(table)
    write_json(args.out, {"args": args_record(args), "results": results, "table": table})


if __name__ == "__main__":
    run_main(lambda: main(tyro.cli(Args)))
