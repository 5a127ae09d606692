"""How long compiling the update takes at a run's start, with inductor's persistent caches cold
and then warm: fresh processes one after another, each compiling ``--compile``'s update of one
algorithm (HalfCheetah's shapes, :mod:`benchmarks.compile_update`'s worker) with one new
helmsman cache folder for all of them, so the first compiles from nothing and the later ones
from the FX graph and AOT autograd caches the first filled.

    python -m benchmarks.compile_cache --algo sac --width 256 --runs 3
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass

import tyro

from benchmarks.common import run_main
from helmsman.errors import HelmsmanError


@dataclass(frozen=True)
class Args:
    algo: str = "sac"
    """Algorithm whose update is compiled (sac, td3, crossq, tqc)."""
    width: int = 256
    """Hidden width of the critics (and of SAC's and TD3's actor)."""
    runs: int = 3
    """Fresh processes, one after another, sharing one cache folder."""
    threads: int = 2


def main(args: Args) -> None:
    with tempfile.TemporaryDirectory() as folder:
        env = {k: v for k, v in os.environ.items() if not k.startswith("TORCHINDUCTOR_")}
        env["HELMSMAN_CACHE_DIR"] = folder
        cmd = [sys.executable, "-m", "benchmarks.compile_update", "--worker", "compile",
               "--algo", args.algo, "--width", str(args.width), "--threads", str(args.threads),
               "--updates", "20"]
        for run in range(args.runs):
            done = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
            if done.returncode != 0:
                raise HelmsmanError(f"the compile worker failed: {done.stderr.strip()[-300:]}")
            first = json.loads(done.stdout.strip().splitlines()[-1])["first"]
            state = "cold cache" if run == 0 else "warm cache"
            print(f"{args.algo} width {args.width}, process {run + 1} ({state}): first 5 "
                  f"updates {first:.1f} s (compiling included)")


if __name__ == "__main__":
    run_main(lambda: main(tyro.cli(Args)))
