"""The run folder: its paths, its ``config.json``, and the rule that no fresh run overwrites it.

A run folder holds::

    config.json          algorithm, env id and the full config, as written at the start
    metrics.csv          long format: step, wall_time, metric, value (helmsman.training.metrics)
    tb/                  TensorBoard event files with the same metric names
    checkpoints/last.pt  everything needed to continue exactly (networks, optimizers, buffer, RNGs)
    checkpoints/best.pt  the policy at its best evaluation
    checkpoints/step-000200000.pt  the policy at that step: the history of --keep-checkpoints N
                         (see :mod:`helmsman.training.history`)
    trackers.json        the W&B and MLflow run ids of a run logged with --track
                         (see :mod:`helmsman.training.trackers`)
    videos/              step-NNNNNNNNN.mp4 of --video-every (see :mod:`helmsman.training.video`)
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import atomic_write

EVAL_SEED_OFFSET = 1_000_000  # evaluation episodes never share seeds with training ones


class RunDir:
    """Paths inside one run folder."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.config = self.path / "config.json"
        self.metrics = self.path / "metrics.csv"
        self.tb = self.path / "tb"
        self.checkpoints = self.path / "checkpoints"
        self.last = self.checkpoints / "last.pt"
        self.best = self.checkpoints / "best.pt"
        self.lock = self.path / ".lock"
        self.trackers = self.path / "trackers.json"

    def create(self) -> RunDir:
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        return self

    def run_files(self) -> list[Path]:
        """The files of a run that this folder already holds."""
        return [p for p in (self.config, self.metrics, self.tb, self.last, self.best) if p.exists()]


def write_config(run: RunDir, algo: str, config: Any, origin: dict[str, Any] | None = None) -> None:
    """``config.json``: the algorithm, every setting and, when given, where they came from
    (``origin``: the preset and the config file's path and content)."""
    values = asdict(config) if is_dataclass(config) and not isinstance(config, type) else None
    payload = {"algo": algo, "config": dict(config) if values is None else values}
    if origin:
        payload["origin"] = origin
    atomic_write(run.config, json.dumps(payload, indent=2))


def record_stop(run: RunDir, stopped: dict[str, Any]) -> None:
    """Add to ``config.json`` why a callback stopped the run (``"stopped"``: its step, the hook,
    the reason); the next session of the run rewrites the file without it."""
    payload = json.loads(run.config.read_text())
    payload["stopped"] = stopped
    atomic_write(run.config, json.dumps(payload, indent=2))


def read_stop(run: RunDir) -> dict[str, Any] | None:
    """The ``"stopped"`` record of a run's ``config.json``, if a callback stopped its last
    session."""
    try:
        stopped = json.loads(run.config.read_text()).get("stopped")
    except (OSError, ValueError, AttributeError):
        return None
    return stopped if isinstance(stopped, dict) else None


def read_origin(run: RunDir) -> dict[str, Any] | None:
    """The ``origin`` a run's ``config.json`` recorded, if any."""
    try:
        return json.loads(run.config.read_text()).get("origin")
    except (OSError, ValueError, AttributeError):
        return None


def read_config(path: str | os.PathLike) -> tuple[str, dict]:
    """``(algo, config dict)`` from a run folder's ``config.json``."""
    run = RunDir(path)
    if not run.path.is_dir():
        raise HelmsmanError(
            f"run folder {str(run.path)!r} does not exist; pass the --run-dir of a training run."
        )
    if not run.config.is_file():
        raise HelmsmanError(
            f"{str(run.path)!r} has no config.json, so it is not a helmsman run folder."
        )
    try:
        payload = json.loads(run.config.read_text())
        algo, config = payload["algo"], payload["config"]
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise HelmsmanError(
            f"{run.config} is unreadable ({exc}); it may have been edited or truncated."
        ) from None
    if not isinstance(algo, str) or not isinstance(config, dict):
        raise HelmsmanError(
            f"{run.config} does not hold an algorithm name and a config object; "
            "it may have been edited."
        )
    return algo, config


def default_run_dir(run_dir: str, env: str, algo: str, seed: int) -> str:
    return run_dir or f"runs/{env}-{algo}-s{seed}"


def refuse_overwrite(run: RunDir) -> None:
    """A fresh run never writes over a folder that holds a run's files: say how to resume instead
    (a ``--run-dir`` that is a file was refused by :meth:`RunLock.acquire`, which comes first)."""
    found = run.run_files()
    if run.last in found:
        raise HelmsmanError(
            f"{str(run.path)!r} already holds a run; resume it with "
            f"'helmsman train --resume {run.path}' or choose another --run-dir."
        )
    if found:
        names = ", ".join(p.relative_to(run.path).as_posix() for p in found)
        raise HelmsmanError(
            f"{str(run.path)!r} already holds run files ({names}) but no checkpoint to resume "
            "from; choose another --run-dir, or delete that folder to start it afresh."
        )


class RunLock:
    """An OS-level lock on a run folder for the whole of a session: a second process that opens the
    same folder (to train, or to resume) is refused in one sentence naming the holder's pid.

    The lock is ``fcntl.flock`` on ``RUN/.lock``, so the OS releases it when the holder dies
    (kill -9 included); a stale ``.lock`` file holds no lock. Where ``fcntl`` does not exist
    (Windows), no lock is taken.
    """

    def __init__(self, run: RunDir) -> None:
        self.run = run
        self._fd: int | None = None
        self.created = False

    def acquire(self) -> RunLock:
        path = self.run.path
        if path.exists() and not path.is_dir():
            raise HelmsmanError(
                f"--run-dir {str(path)!r} is a file, not a folder; choose another --run-dir."
            )
        self.created = not path.exists()
        path.mkdir(parents=True, exist_ok=True)
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows
            return self
        fd = os.open(self.run.lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise HelmsmanError(
                f"run folder {str(path)!r} is in use by another helmsman process (pid {holder}); "
                "wait for it to finish (or stop it), or choose another --run-dir."
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd
        return self

    def release(self, remove_if_empty: bool = False) -> None:
        """Release the lock; ``remove_if_empty`` also removes a folder this lock created and
        nothing else wrote to (a run that failed before it started leaves no half-made folder)."""
        # The .lock file stays: unlinking it would let two processes lock two different files.
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if remove_if_empty and self.created and self.run.path.is_dir():
            leftovers = [p for p in self.run.path.rglob("*") if p.is_file() and p != self.run.lock]
            if not leftovers:
                shutil.rmtree(self.run.path, ignore_errors=True)


def remove_orphans(run: RunDir) -> None:
    """Remove the temporary files of atomic writes that a killed process left behind."""
    for folder in (run.path, run.checkpoints):
        if folder.is_dir():
            for tmp in folder.glob(".*.tmp"):
                tmp.unlink(missing_ok=True)
