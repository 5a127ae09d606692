"""The run folder: config, metrics (CSV and TensorBoard), checkpoints, interruption, progress.

A run folder holds::

    config.json          algorithm, env id and the full config, as written at the start
    metrics.csv          long format: step, wall_time, metric, value
    tb/                  TensorBoard event files with the same metric names
    checkpoints/last.pt  everything needed to continue exactly (networks, optimizers, buffer, RNGs)
    checkpoints/best.pt  the policy at its best evaluation

Checkpoints are written to a temporary file in the same folder, flushed to disk and renamed
over the old one (``os.replace`` is atomic on POSIX and Windows), so a crash mid-write leaves the
previous checkpoint intact.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, is_dataclass, replace
from pathlib import Path
from typing import Any

import torch

from helmsman.errors import HelmsmanError

CHECKPOINT_FORMAT = 1
EVAL_SEED_OFFSET = 1_000_000  # evaluation episodes never share seeds with training ones
CSV_HEADER = ["step", "wall_time", "metric", "value"]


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

    def create(self) -> RunDir:
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        return self


def write_config(run: RunDir, algo: str, config: Any) -> None:
    payload = {"algo": algo, "config": asdict(config) if is_dataclass(config) else dict(config)}
    _atomic_write_bytes(run.config, json.dumps(payload, indent=2).encode())


def read_config(path: str | os.PathLike) -> tuple[str, dict]:
    """``(algo, config dict)`` from a run folder's ``config.json``."""
    run = RunDir(path)
    if not run.path.is_dir():
        raise HelmsmanError(f"run folder {str(run.path)!r} does not exist; pass the --run-dir of a training run.")
    if not run.config.is_file():
        raise HelmsmanError(f"{str(run.path)!r} has no config.json, so it is not a helmsman run folder.")
    try:
        payload = json.loads(run.config.read_text())
        return payload["algo"], payload["config"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise HelmsmanError(f"{run.config} is unreadable ({exc}); it may have been edited or truncated.") from None


# -- checkpoints ------------------------------------------------------------------------------------
def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(path: Path, payload: dict) -> None:
    """Write ``payload`` atomically with ``torch.save``; adds the format version."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save({"format": CHECKPOINT_FORMAT, **payload}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_checkpoint(path: str | os.PathLike, algo: str | None = None, env_id: str | None = None) -> dict:
    """Load a checkpoint, with one-sentence errors for missing, corrupt or mismatched files.

    Loaded with ``weights_only=True``: a checkpoint holds tensors and plain Python values only.
    ``algo`` and ``env_id``, when given, must match what the checkpoint was trained on.
    """
    path = Path(path)
    if not path.is_file():
        raise HelmsmanError(f"checkpoint {str(path)!r} does not exist; train first or pass the right run folder.")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise HelmsmanError(
            f"checkpoint {str(path)!r} is corrupt or truncated ({type(exc).__name__}); "
            "use the other checkpoint in its folder or train again."
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise HelmsmanError(f"{str(path)!r} is not a helmsman checkpoint of format {CHECKPOINT_FORMAT}.")
    if algo is not None and payload.get("algo") != algo:
        raise HelmsmanError(f"checkpoint {str(path)!r} is from algorithm {payload.get('algo')!r}, not {algo!r}.")
    if env_id is not None and payload.get("env_id") != env_id:
        raise HelmsmanError(f"checkpoint {str(path)!r} was trained on {payload.get('env_id')!r}, not {env_id!r}.")
    return payload


# -- metrics --------------------------------------------------------------------------------------
class MetricsLogger:
    """Appends scalars to ``metrics.csv`` and TensorBoard under the same namespaced names.

    On resume, ``resume_from_step`` drops CSV rows logged after the checkpoint (the run
    repeats those steps) and TensorBoard purges its events past that step likewise.
    """

    def __init__(self, run: RunDir, resume_from_step: int | None = None, tensorboard: bool = True) -> None:
        self.run = run
        if resume_from_step is not None and run.metrics.is_file():
            with run.metrics.open(newline="") as f:
                rows = [r for r in csv.reader(f)][1:]
            kept = [r for r in rows if len(r) == 4 and int(r[0]) <= resume_from_step]
            with run.metrics.open("w", newline="") as f:
                writer = csv.writer(f)
                writer.writerow(CSV_HEADER)
                writer.writerows(kept)
        else:
            with run.metrics.open("w", newline="") as f:
                csv.writer(f).writerow(CSV_HEADER)
        self._file = run.metrics.open("a", newline="")
        self._csv = csv.writer(self._file)
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # TensorBoard hides events with step >= purge_step; those at the checkpoint's own
            # step were logged before it was written and are not logged again.
            purge = None if resume_from_step is None else resume_from_step + 1
            self._tb = SummaryWriter(str(run.tb), purge_step=purge)

    def log(self, step: int, metrics: dict[str, float]) -> None:
        now = time.time()
        for name, value in metrics.items():
            value = float(value)
            self._csv.writerow([step, f"{now:.3f}", name, repr(value)])
            if self._tb is not None:
                self._tb.add_scalar(name, value, step, walltime=now)
        self._file.flush()

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def read_metrics(run_dir: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
    """``{metric: [(step, value), ...]}`` from a run folder's ``metrics.csv``."""
    out: dict[str, list[tuple[int, float]]] = {}
    with RunDir(run_dir).metrics.open(newline="") as f:
        for row in csv.DictReader(f):
            out.setdefault(row["metric"], []).append((int(row["step"]), float(row["value"])))
    return out


class Accumulator:
    """Running sums of per-update metric tensors, kept on device (no ``.item()`` per update).

    Each metric is averaged over the updates that reported it (TD3's actor loss comes every
    ``policy_delay`` updates, the critic loss every update).
    """

    def __init__(self) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.counts: dict[str, int] = {}

    def add(self, metrics: dict[str, torch.Tensor]) -> None:
        for k, v in metrics.items():
            v = v.detach()
            self.sums[k] = self.sums[k] + v if k in self.sums else v.clone()
            self.counts[k] = self.counts.get(k, 0) + 1

    def means(self) -> dict[str, float]:
        """Means since the last call, then reset (one device sync for all metrics)."""
        if not self.sums:
            return {}
        keys = list(self.sums)
        values = torch.stack([self.sums[k].float() / self.counts[k] for k in keys]).tolist()
        self.sums, self.counts = {}, {}
        return dict(zip(keys, values, strict=True))

    def state_dict(self) -> dict:
        return {"sums": {k: v.cpu() for k, v in self.sums.items()}, "counts": dict(self.counts)}

    def load_state_dict(self, state: dict, device: torch.device) -> None:
        self.sums = {k: v.to(device) for k, v in state["sums"].items()}
        counts = state.get("counts", state.get("count", 0))  # older checkpoints kept one count
        self.counts = dict(counts) if isinstance(counts, dict) else {k: int(counts) for k in self.sums}


# -- interruption ---------------------------------------------------------------------------------
class StopOnSigint:
    """Turns the first Ctrl-C into a request to stop at the next safe point.

    The training loop polls ``requested`` between env steps, writes a checkpoint and returns. A
    second Ctrl-C interrupts at once, as usual.
    """

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = True
        signal.signal(signal.SIGINT, self._previous or signal.default_int_handler)

    def __enter__(self) -> StopOnSigint:
        try:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not in the main thread (a Ray worker, say): leave signals alone
            self._previous = None
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


# -- progress -------------------------------------------------------------------------------------
class Progress:
    """A live bar: env steps, steps/s, recent episode return, time left (rich)."""

    def __init__(self, total: int, start: int, enabled: bool, description: str) -> None:
        self.enabled = enabled
        self._bar = None
        if not enabled:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
        from rich.progress import Progress as RichProgress

        self._bar = RichProgress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[sps]:>6.0f} steps/s"),
            TextColumn("return {task.fields[ret]}"),
            TimeElapsedColumn(),
            TextColumn("left"),
            TimeRemainingColumn(),
            refresh_per_second=4,
        )
        self._task = self._bar.add_task(description, total=total, completed=start, sps=0.0, ret="-")
        self._bar.start()

    def update(self, step: int, sps: float, recent_return: float | None) -> None:
        if self._bar is not None:
            ret = "-" if recent_return is None else f"{recent_return:9.1f}"
            self._bar.update(self._task, completed=step, sps=sps, ret=ret)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def rng_state() -> dict:
    """Torch RNG states (CPU and every CUDA device), for a checkpoint."""
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def resolve_device(name: str) -> torch.device:
    """``'auto'`` (CUDA when available), ``'cpu'``, ``'cuda'`` or ``'cuda:N'``, with clear errors."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise HelmsmanError(f"unknown device {name!r}; use 'auto', 'cpu', 'cuda' or 'cuda:N'.") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise HelmsmanError(f"device {name!r} was asked for but this torch sees no CUDA GPU; use --device cpu.")
    return device


# -- shared by every algorithm module -----------------------------------------------------------------
@dataclass(frozen=True)
class RunSettings:
    """The run fields every algorithm's config shares; each config subclasses it and adds its own
    (and may re-declare a field to give it another default)."""

    env: str = "Pendulum-v1"
    """Gymnasium environment id; any env with a finite Box action space (MuJoCo ones too)."""
    steps: int = 1_000_000
    """Total environment steps."""
    seed: int = 0
    """Seed for networks, sampling and the environment."""
    run_dir: str = ""
    """Run folder for config, metrics and checkpoints (default: runs/ENV-ALGO-sSEED)."""
    device: str = "auto"
    """'auto' (CUDA when available), 'cpu', 'cuda' or 'cuda:N'."""
    threads: int = 0
    """Torch CPU threads during the run (0: torch's default); 1 is fastest for small networks on shared cores."""
    eval_every: int = 10_000
    """Env steps between deterministic evaluations (and at the end)."""
    eval_episodes: int = 10
    """Episodes per evaluation."""
    log_every: int = 1_000
    """Env steps between rows of averaged training metrics."""
    checkpoint_every: int = 50_000
    """Env steps between checkpoints (one is always written at the end and on Ctrl-C)."""
    progress: bool = True
    """Show a live progress bar."""
    tensorboard: bool = True
    """Write TensorBoard event files beside metrics.csv."""


def run_checks(cfg: RunSettings) -> list[tuple[bool, str]]:
    """The validity checks of the shared run fields (for :func:`validate_config`)."""
    return [
        (cfg.steps >= 1, "steps must be at least 1"),
        (cfg.threads >= 0, "threads must be 0 (torch's default) or more"),
        (min(cfg.eval_every, cfg.log_every, cfg.checkpoint_every, cfg.eval_episodes) >= 1,
         "eval_every, eval_episodes, log_every and checkpoint_every must be at least 1"),
    ]


def default_run_dir(cfg: RunSettings, algo: str) -> str:
    return cfg.run_dir or f"runs/{cfg.env}-{algo}-s{cfg.seed}"


def refuse_overwrite(run: RunDir) -> None:
    """A fresh run never writes over a folder that holds one: say how to resume instead."""
    if run.last.exists():
        raise HelmsmanError(
            f"{str(run.path)!r} already holds a run; resume it with 'helmsman train --resume {run.path}' "
            "or choose another --run-dir."
        )


def broken_env_error(problem: str, env_id: str, run: RunDir) -> HelmsmanError:
    """The error for a NaN/inf from the env, after the caller checkpointed the last good state."""
    return HelmsmanError(
        f"{problem} in {env_id}; stopped after writing a checkpoint of the last good "
        f"state to {run.last} (fix the environment, then resume)."
    )


def eval_metrics(result: dict[str, Any]) -> dict[str, float]:
    """The ``eval/*`` row of an :func:`~helmsman.envs.evaluate_policy` result: return, its spread,
    episode length and every smoothness metric of the evaluated actions."""
    row = {"eval/return": result["mean_return"], "eval/return_std": result["std_return"],
           "eval/ep_length": result["mean_length"]}
    for key in ("action_jerk", "sign_flip_rate", "high_freq_power"):
        if key in result:
            row[f"eval/{key}"] = result[key]
    return row


def record_evaluation(logger: Any, step: int, result: dict[str, Any], best_return: float, best_path: Path,
                      policy_payload: Any) -> float:
    """Log an evaluation at ``step`` and keep ``best.pt`` (``policy_payload()`` plus the step and
    return) when it beats ``best_return``; returns the best return so far. Both training loops
    evaluate through this, so a run's best checkpoint means the same for every algorithm."""
    logger.log(step, eval_metrics(result))
    if result["mean_return"] > best_return:
        best_return = result["mean_return"]
        save_checkpoint(best_path, {**policy_payload(), "step": step, "eval_return": best_return})
    return best_return


@dataclass
class TrainResult:
    """What an algorithm's ``train()`` returns."""

    run_dir: Path
    policy: Any
    step: int
    interrupted: bool
    last_eval: dict[str, Any] | None = field(default=None)


def validate_config(label: str, checks: list[tuple[bool, str]]) -> None:
    """Raise one clear :class:`HelmsmanError` for the first failed ``(ok, message)`` check."""
    for ok, message in checks:
        if not ok:
            raise HelmsmanError(f"invalid {label} config: {message}.")


def build_config(cls: type, algo: str, presets: dict[str, dict[str, Any]], preset: str | None,
                 env: str, overrides: dict[str, Any]) -> Any:
    """``cls(env=env, **preset values, **overrides)`` with clear errors for unknown names."""
    label = algo.upper()
    if preset is not None and preset not in presets:
        raise HelmsmanError(f"unknown preset {preset!r} for {label}; choose one of {', '.join(presets)} or 'none'.")
    values = {**(presets[preset] if preset else {}), **overrides}
    unknown = set(values) - set(cls.__dataclass_fields__)
    if unknown:
        raise HelmsmanError(f"unknown {label} setting(s) {', '.join(sorted(unknown))}; see 'helmsman train {algo} --help'.")
    return cls(env=env, **values)


def config_from_values(cls: type, algo: str, run_dir: str | os.PathLike, overrides: dict[str, Any]) -> Any:
    """The config a run folder was started with (JSON lists back to tuples), with ``overrides``."""
    found, values = read_config(run_dir)
    if found != algo:
        raise HelmsmanError(f"{str(run_dir)!r} is a {found!r} run, not a {algo.upper()} one.")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    return replace(cls(), **{**values, "run_dir": str(run_dir), **overrides})


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch CPU threads (0 leaves torch's setting), restoring it after.

    On shared cores torch's OpenMP threads spin-wait against other processes; one thread then
    runs small networks many times faster (see benchmarks/RESULTS.md).
    """
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
