"""Run the four claim studies on the locomotion envs, seed round by seed round, then small envs.

    python benchmarks/claim_studies.py --hours 8 [--jobs 2] [--out benchmarks/out]

Each study is its own command (``helmsman study NAME --out OUT/NAME ...``, which stores every
training in ``OUT/NAME/results.json`` and resumes a cut run exactly); this script only orders them
so that a budget cut leaves an answer on every claim: seed 0 of every study on HalfCheetah-v5 and
Hopper-v5 first (the shared SAC baseline is trained by the first study and copied by the others),
then seed 1, then seed 2, then the small envs at 3 seeds. After each command the study's
``results.json``, ``report.md`` and plots are copied to ``benchmarks/studies/NAME/``, where they
are committed (a ``discussion.md`` written there, the reason the locomotion answers differ,
goes the other way, into the study's folder, for its report to quote); while a study trains
they are copied every minute, so a cut machine loses only the trainings in flight. Rerun the
same command after a cut: what is stored is not trained again.
"""

from __future__ import annotations

import argparse
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

STUDIES = ("missing-jacobian", "entropy-collapse", "discretization", "gradient-variance")
LOCOMOTION = ("HalfCheetah-v5", "Hopper-v5")
HERE = Path(__file__).resolve().parent


def publish(out: Path, name: str) -> None:
    """Copy a study's results file, report and plots to ``benchmarks/studies/NAME``."""
    src, dst = out / name, HERE / "studies" / name
    dst.mkdir(parents=True, exist_ok=True)
    for path in [src / "results.json", src / "report.md", *src.glob("*.png")]:
        if path.is_file():
            shutil.copyfile(path, dst / path.name)


def run_publishing(command: list[str], out: Path, name: str, every: float = 60.0) -> bool:
    """Run one study command, copying its results to ``benchmarks/studies`` every ``every``
    seconds while it trains (each finished training is in its ``results.json`` at once), so that a
    session cut in the middle of a study still leaves every stored training to commit. A SIGTERM
    to this script is passed on to the study, which checkpoints its trainings and stops; then
    this returns False (the rounds stop there), and True when the study ran to its end."""
    process = subprocess.Popen(command)
    stopped: list[int] = []

    def stop(signum: int, frame: object) -> None:  # the study checkpoints what is in flight
        stopped.append(signum)
        process.terminate()

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        while True:
            try:
                rc = process.wait(timeout=every)
                break
            except subprocess.TimeoutExpired:
                publish(out, name)
    finally:
        signal.signal(signal.SIGTERM, previous)
    publish(out, name)
    if stopped:
        print(f"claim studies: stopped by a signal in {name}; its trainings are checkpointed, "
              "rerun the same command to go on", flush=True)
        return False
    if rc != 0:
        raise subprocess.CalledProcessError(rc, command)
    return True


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hours", type=float, required=True, help="stop by then (resumable)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=HERE / "out")
    parser.add_argument("--studies", nargs="+", default=list(STUDIES), choices=STUDIES)
    args = parser.parse_args()
    deadline = time.time() + args.hours * 3600
    rounds = [(n, LOCOMOTION) for n in (1, 2, 3)] + [(3, ())]
    for seeds, envs in rounds:
        for name in args.studies:
            left = (deadline - time.time()) / 3600
            if left < 0.05:
                print("claim studies: the --hours budget is spent; rerun to go on", flush=True)
                return 0
            command = [sys.executable, "-m", "helmsman", "study", name, "--out",
                       str(args.out / name), "--seeds", str(seeds), "--jobs", str(args.jobs),
                       "--hours", f"{left:.3f}"]
            if envs:
                command += ["--envs", *envs]
            print("claim studies:", " ".join(command[2:]), flush=True)
            discussion = HERE / "studies" / name / "discussion.md"  # the report quotes it
            if discussion.is_file():
                (args.out / name).mkdir(parents=True, exist_ok=True)
                shutil.copyfile(discussion, args.out / name / "discussion.md")
            if not run_publishing(command, args.out, name):
                return 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
