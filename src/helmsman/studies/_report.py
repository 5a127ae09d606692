"""Shared helpers of the studies: Markdown tables, headless figures, the report file, and the
training runs (through :func:`helmsman.train`) that the training studies share.

Figures are :class:`matplotlib.figure.Figure` objects made without pyplot: ``savefig`` renders
them on the Agg canvas, so studies run headless without switching the backend of a session
that imported helmsman (a notebook keeps its own), and no figure lingers in pyplot's registry.
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from helmsman.tools.report import fmt, markdown_table  # noqa: F401 - the studies' tables

Section = tuple[str, str]
"""``(heading, Markdown body)`` of one report section."""


def image(path: str | os.PathLike, alt: str) -> str:
    """A Markdown image link to a figure beside the report (by file name, so the folder moves)."""
    return f"![{alt}]({Path(path).name})"


def command_line(study: str, out: str | os.PathLike, quick: bool, seed: int) -> str:
    """The ``helmsman study`` command that reproduces a report."""
    return f"helmsman study {study} --out {out}" + (" --quick" if quick else "") + f" --seed {seed}"


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``'s on Linux, where ``platform.processor()`` is empty),
    else what :mod:`platform` says: float results differ in their last bits between CPUs (MKL and
    oneDNN pick other kernels), so a training's trajectory depends on where it ran."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def machine_info() -> str:
    """One line on where a report was produced: CPU, cores, OS, Python and torch versions."""
    import torch

    return (
        f"{cpu_model()}, {os.cpu_count()} logical cores, {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}, torch {torch.__version__} "
        f"({torch.get_num_threads()} intra-op threads)"
    )


def code_version() -> str:
    """The helmsman code a result comes from: its git commit (short, ``+changes`` when its source
    differs from the commit) where the package lies in a git checkout, else the package version."""
    import subprocess

    import helmsman

    src = Path(helmsman.__file__).resolve().parent
    try:
        def git(*args: str) -> str:
            return subprocess.run(["git", "-C", str(src), *args], capture_output=True, text=True,
                                  timeout=10, check=True).stdout.strip()

        rev, changed = git("rev-parse", "--short", "HEAD"), git("status", "--porcelain", "--", ".")
    except (OSError, subprocess.SubprocessError):
        return helmsman.__version__
    return rev + ("+changes" if changed else "")


def write_report(out: str | os.PathLike, title: str, sections: Sequence[Section], *, measured: str,
                 command: str, seconds: float | None = None) -> Path:
    """Write ``out/report.md``: the title, what was measured, how it was produced, the sections.

    ``measured`` is a paragraph (a study passes its module docstring); each section is a
    ``(heading, Markdown body)`` pair whose body holds tables and :func:`image` links.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    date = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    took = f" in {seconds:.0f} s" if seconds is not None else ""
    parts = [
        f"# {title}",
        "## What was measured\n\n" + measured.strip(),
        f"## How it was produced\n\n`{command}`, {date}{took}.\n\nMachine: {machine_info()}.",
        *(f"## {heading}\n\n{body.strip()}" for heading, body in sections),
    ]
    path = out / "report.md"
    path.write_text("\n\n".join(parts) + "\n")
    return path


@dataclass(frozen=True)
class StudyRun:
    """One call of a study: its name, folder, flags and start, which its report states."""

    name: str
    out: Path
    quick: bool
    seed: int
    started: float = field(default_factory=time.perf_counter)

    def write(self, title: str, sections: Sequence[Section], measured: str,
              command: str | None = None) -> Path:
        """:func:`write_report` with the command that reproduces this call (``command``, where
        the study takes more flags) and the time since it started."""
        command = command or command_line(self.name, self.out, self.quick, self.seed)
        return write_report(self.out, title, sections, measured=measured, command=command,
                            seconds=time.perf_counter() - self.started)


def settings_section(settings: dict[str, Any], preset: str) -> Section:
    """The report section listing a training study's overrides of ``preset`` (say "each env's
    own preset")."""
    rows = [[k, str(v)] for k, v in settings.items()]
    return ("Settings", f"Overrides of {preset} (learning rates and the rest come from it; every "
            "run's full config is in runs/*/config.json):\n\n"
            + markdown_table(["setting", "value"], rows))


def log(message: str) -> None:
    """A progress line on stderr (stdout carries the study's table)."""
    print(message, file=sys.stderr, flush=True)


# -- figures --------------------------------------------------------------------------------------
def figure(
    nrows: int = 1, ncols: int = 1, panel: tuple[float, float] = (4.0, 3.2)
) -> tuple[Figure, np.ndarray]:
    """A headless figure and its axes as a ``[nrows, ncols]`` array, ``panel`` inches per panel."""
    fig = Figure(figsize=(panel[0] * ncols, panel[1] * nrows), layout="constrained")
    axes = np.asarray(fig.subplots(nrows, ncols, squeeze=False))
    return fig, axes


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Render ``fig`` to a PNG at ``path`` (Agg, no display needed); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, format="png")
    return path


# -- training runs shared by the training studies ------------------------------------------------
def sac_settings(quick: bool) -> dict[str, Any]:
    """SAC overrides common to the training studies, sized for a shared 2-core CPU.

    Quick mode is a smoke test (a few seconds per run), not a measurement. Full mode uses
    64x64 networks and one torch thread (on shared cores one thread runs small networks
    fastest, see benchmarks/RESULTS.md), so that a run of 10k Pendulum steps stays short.
    """
    common = dict(progress=False, tensorboard=False, threads=1)
    sizes = {  # quick, full
        "steps": (600, 10_000), "learning_starts": (200, 1_000), "hidden": ((32, 32), (64, 64)),
        "batch_size": (64, 256), "eval_every": (300, 1_000), "eval_episodes": (1, 5),
        "log_every": (100, 500), "buffer_size": (600, 10_000), "checkpoint_every": (600, 10_000),
    }
    return dict(common, **{k: v[0 if quick else 1] for k, v in sizes.items()})


@dataclass
class RunOutcome:
    """One SAC training run of a study: its metrics, final policy, and how it ended."""

    label: str
    env: str
    seed: int
    run_dir: Path
    metrics: dict[str, list[tuple[int, float]]]
    policy: Any | None
    error: str | None
    """Why the run stopped before its last step (the exception's message), else ``None``."""
    seconds: float
    cut: bool = False
    """Stopped by :func:`train_run`'s :class:`Deadline`, with a checkpoint to resume from."""

    def curve(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """``(steps, values)`` of one logged metric, empty arrays when it was never logged."""
        pairs = self.metrics.get(key, [])
        return np.array([s for s, _ in pairs], dtype=np.int64), np.array(
            [v for _, v in pairs], dtype=np.float64
        )

    def last(self, key: str) -> float | None:
        """The metric's last logged value, or ``None``."""
        pairs = self.metrics.get(key)
        return pairs[-1][1] if pairs else None

    def best(self, key: str = "eval/return") -> float | None:
        """The metric's highest logged value, or ``None``."""
        pairs = self.metrics.get(key)
        return max(v for _, v in pairs) if pairs else None

    def first_non_finite(self, keys: Sequence[str]) -> int | None:
        """The first step at which any of ``keys`` was logged as NaN or inf, or ``None``."""
        steps = [s for k in keys for s, v in self.metrics.get(k, []) if not math.isfinite(v)]
        return min(steps) if steps else None


def train_run(out: Path, algo: Any, label: str, env: str, seed: int, settings: dict[str, Any],
              resume_cut: bool = False, callbacks: Sequence[Any] = (),
              **overrides: Any) -> RunOutcome:
    """Train ``algo`` through :func:`helmsman.train` into ``out/runs/LABEL-ENV-sSEED``; never
    raises for a run that breaks.

    ``settings`` and then ``overrides`` override the env's preset (say :func:`sac_settings`).

    A study runs variants that may fail on purpose (an unclamped log-std can reach NaN), so an
    exception raised once training has started is recorded in :attr:`RunOutcome.error` with the
    metrics logged until then. One raised before the run wrote its config (an invalid setting)
    is the study's own bug and propagates. A previous run in the same folder is replaced: the
    folder belongs to the study, and a rerun should measure afresh rather than refuse. With
    ``resume_cut``, a run of exactly this training that a killed study left short of its steps
    (see :func:`cut_run`) is resumed from its ``last.pt`` instead, which continues it exactly;
    :attr:`RunOutcome.seconds` then adds the time its earlier sessions trained. A folder that
    another process is training in is refused, not replaced. ``callbacks`` are passed to the
    training; at the time of a :class:`Deadline` among them the run stops as a Ctrl-C would,
    with a checkpoint, and the outcome says :attr:`RunOutcome.cut` (train it again with
    ``resume_cut`` to go on). Ctrl-C stops the whole study.
    """
    from helmsman.training.metrics import read_metrics
    from helmsman.training.runs import RunDir, RunLock

    run_dir = out / "runs" / f"{label}-{env}-s{seed}"
    values = {**settings, **overrides}
    # refused while another process trains there
    RunLock(RunDir(run_dir)).acquire().release(remove_if_empty=True)
    resumed = resume_cut and cut_run(run_dir, algo, env, seed, values)
    if not resumed and run_dir.exists():
        shutil.rmtree(run_dir)
    t0, cut_at = time.perf_counter(), time.time()
    if resumed:
        log(f"  {label} {env} seed {seed}: resuming the run a cut left in {run_dir}")
    policy, error, cut_step = None, None, None
    try:
        run, cut = _train(algo, env, seed, run_dir, values, resumed, callbacks)
        cut_step = run.step if cut else None
        policy = None if cut else run.policy
    except Exception as exc:  # a broken variant is a finding, not a crash of the study
        if not RunDir(run_dir).config.exists():
            raise
        error = f"{type(exc).__name__}: {exc}"
    try:
        metrics = read_metrics(run_dir)
    except OSError:  # the run died before it wrote any metric
        metrics = {}
    seconds = time.perf_counter() - t0
    if resumed:  # the earlier sessions' rows are those logged before this one began
        walls = [w for w in row_walls(run_dir) if w < cut_at]
        seconds += max(walls) - min(walls) if walls else 0.0
    log(f"  {label} {env} seed {seed}: {seconds:.0f} s" + (f", stopped: {error}" if error else "")
        + (f", cut at the deadline at step {cut_step} (the same command resumes it)"
           if cut_step is not None else ""))
    return RunOutcome(label, env, seed, run_dir, metrics, policy, error, seconds,
                      cut_step is not None)


def _train(algo: Any, env: str, seed: int, run_dir: Path, values: dict[str, Any], resumed: bool,
           callbacks: Sequence[Any] = ()) -> tuple[Any, bool]:
    """One :func:`helmsman.train` call of :func:`train_run`: a fresh run, or the resumption of a
    cut one. Returns the run and whether it stopped short of its steps because a
    :class:`Deadline` of ``callbacks`` stopped it; a Ctrl-C
    raises :class:`KeyboardInterrupt` (it stops the whole study)."""
    import helmsman

    if not resumed:
        run = helmsman.train(algo, env, seed=seed, run_dir=str(run_dir), callbacks=callbacks,
                             **values)
    else:
        bookkeeping = {k: values[k] for k in RESUME_SETTINGS if k in values}
        run = helmsman.train(algo, resume=True, run_dir=str(run_dir), callbacks=callbacks,
                             **bookkeeping)
    by_deadline = run.interrupted and (run.stopped_by or "").startswith(f"{Deadline.__name__}.")
    if run.interrupted and not by_deadline:
        raise KeyboardInterrupt
    # a run that reached its end as the deadline passed stopped at its end anyway
    return run, by_deadline and run.step < values.get("steps", math.inf)


class Deadline:
    """A :class:`helmsman.Callback` that stops a run, with a checkpoint, once ``time.time()``
    passes ``deadline``."""

    def __init__(self, deadline: float) -> None:
        self.deadline = deadline

    def on_log(self, step: int, metrics: dict[str, float]) -> bool:
        return time.time() >= self.deadline


def deadlines(deadline: float | None) -> list[Deadline]:
    """``[Deadline(deadline)]``, or no callback for no deadline."""
    return [] if deadline is None else [Deadline(deadline)]


# What a resumed study run may set besides its stored config: bookkeeping, not the training.
RESUME_SETTINGS = ("threads", "progress", "tensorboard", "device")
# Config fields added after study runs were trained and stored, with the value that turns them
# off: a config holding that value trains what it trained before the field existed. SAC's
# recurrent fields (2026-12-25) are off at recurrent="none", and the other three are inert then;
# their defaults are the values its stored runs hold.
LATER_FIELDS: dict[str, Any] = {"obs_layout": [], "obs_mask": [], "image_encoder": "drq",
                                "recurrent": "none", "recurrent_hidden": 64, "seq_len": 16,
                                "burn_in": 8, "actor_head": "shared",
                                "augment_k": 1, "augment_m": 1, "target_every": 1}


def trained_fields(fields: dict[str, Any]) -> dict[str, Any]:
    """A config's fields as what they train: :data:`LATER_FIELDS` at their off value left out,
    and a ``precision`` of ``auto`` as what it resolves to on this CPU (float32 below 512-wide
    layers), so a run stored before a field or a default changed is still the same training."""
    out = {k: v for k, v in fields.items()
           if not (k in LATER_FIELDS and json.dumps(v, default=str)
                   == json.dumps(LATER_FIELDS[k]))}
    if out.get("precision") == "auto":
        import torch

        from helmsman.training.precision import resolve_precision

        widths = [w for name in ("hidden", "critic_hidden") for w in out.get(name) or ()]
        out["precision"] = resolve_precision("auto", torch.device("cpu"), widths)
    return out


def cut_run(run_dir: Path, algo: Any, env: str, seed: int, values: dict[str, Any]) -> bool:
    """Whether ``run_dir`` holds a run that a killed study left
    short of its steps and that trains exactly what ``values`` say (its ``config.json`` equal, but
    for :data:`RESUME_SETTINGS`, to the config this call would make), with a ``last.pt`` to resume
    from. A finished run is not 'cut': the study stores its result or trains afresh."""
    from dataclasses import asdict

    from helmsman.algos import get
    from helmsman.errors import HelmsmanError
    from helmsman.training.checkpoints import load_checkpoint
    from helmsman.training.runs import RunDir, read_config

    run = RunDir(run_dir)
    if not (run.config.is_file() and run.last.is_file()):
        return False
    spec = get(algo) if isinstance(algo, str) else algo
    try:
        name, stored = read_config(run_dir)
        cfg = spec.make_config(env, "auto", seed=seed, run_dir=str(run_dir), **values)
        wanted = json.loads(json.dumps(asdict(cfg)))
        step = int(load_checkpoint(run.last, spec.name)["loop"]["step"])
    except (HelmsmanError, OSError, ValueError, TypeError, KeyError):
        return False
    # where it runs, not what: --out may be given another way
    ignored = {*RESUME_SETTINGS, "run_dir"}
    same = name == spec.name and trained_fields(
        {k: v for k, v in stored.items() if k not in ignored}) == trained_fields(
        {k: v for k, v in wanted.items() if k not in ignored})
    return same and 0 < step < wanted["steps"]


def row_walls(run_dir: Path) -> list[float]:
    """The wall times of the rows of ``run_dir``'s ``metrics.csv``."""
    walls = []
    try:
        with open(run_dir / "metrics.csv", newline="") as f:
            for row in list(csv.reader(f))[1:]:
                try:
                    walls.append(float(row[1]))
                except (IndexError, ValueError):
                    continue
    except OSError:
        pass
    return walls


def mean_std(values: Sequence[float | None]) -> str:
    """``mean +- std`` over seeds of the values that exist (and are finite), with their count
    when some are missing; an em dash when none are."""
    good = [v for v in values if v is not None and math.isfinite(v)]
    if not good:
        return "\u2014"
    text = fmt(float(np.mean(good))) + (
        f" \u00b1 {fmt(float(np.std(good)))}" if len(good) > 1 else ""
    )
    return text + (f" ({len(good)} of {len(values)})" if len(good) < len(values) else "")
