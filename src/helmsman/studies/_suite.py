"""The trainings of the claim studies: tasks, one results file per study, trainings shared between
studies, a resumable queue, and the per-seed statistics their reports print.

A claim study (discretization, missing Jacobian, entropy collapse, gradient variance) is a list of
:class:`Task`: one training of one variant on one env and seed. :func:`train_tasks` trains those
not yet stored in ``OUT/results.json`` (``jobs`` at a time, one torch thread each) and stores each
result as it ends: the final metrics, the training curves (thinned to :data:`CURVE_POINTS` points
per metric) and where it ran, so the report regenerates from the file alone. A study cut by
``--hours`` or a kill resumes each cut run from its last checkpoint (exactly, as
``helmsman train --resume`` does) when the same command runs again.

The same SAC recipe is the baseline of three studies (the exact Jacobian, the clamped log-std with
a learned temperature, the continuous policy beside the grids) and the source of the gradient
study's snapshots. A task's :func:`fingerprint` is the full config it trains (bookkeeping aside),
so a study whose task is already stored with the same fingerprint in a sibling study's results
file (``OUT/../*/results.json``) copies that result instead of training it again, and says so.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from helmsman.studies._report import (
    code_version,
    cpu_model,
    deadlines,
    log,
    train_run,
    trained_fields,
)
from helmsman.studies._store import FILE, ResultStore

CURVE_POINTS = 40
"""Points kept per training curve in the results file (evenly spaced over the logged rows)."""
LOCOMOTION = ("HalfCheetah-v5", "Hopper-v5")
"""The locomotion envs every claim study runs beside its small envs."""
SEEDS = 3


def locomotion_settings(quick: bool, steps: int = 100_000) -> dict[str, Any]:
    """The overrides of each algorithm's MuJoCo preset for a locomotion training of the studies:
    ``steps`` env steps (100k: where SAC learns HalfCheetah to several thousand), an evaluation
    of 5 episodes and a checkpoint every 5%, curves logged every 1%, one torch thread. Quick mode
    is a smoke test on tiny networks."""
    common = dict(progress=False, tensorboard=False, threads=1)
    if quick:
        return dict(common, steps=600, learning_starts=200, hidden=(32, 32), batch_size=64,
                    eval_every=300, eval_episodes=1, log_every=100, buffer_size=600,
                    checkpoint_every=300)
    every = steps // 20
    return dict(common, steps=steps, eval_every=every, eval_episodes=5, log_every=steps // 100,
                checkpoint_every=every)


@dataclass(frozen=True)
class Task:
    """One training of a study: ``algo`` (a registered name, or a study's own
    :class:`~helmsman.training.registry.AlgorithmSpec`) with ``settings`` and then ``overrides``
    over the env's preset. At each step of ``snapshots`` the run's checkpoint is copied to
    ``RUN/snapshots/step-K.pt`` (the gradient study measures them); snapshots change nothing in
    the training, so they are not part of its :func:`fingerprint`."""

    env: str
    seed: int
    label: str
    algo: Any
    settings: dict[str, Any]
    overrides: dict[str, Any] = field(default_factory=dict)
    snapshots: tuple[int, ...] = ()
    probe: Callable[[Any, str, int], dict[str, Any]] | None = None
    """``probe(policy, env, seed)``: measurements of the final policy stored beside the result
    (a module-level function, so that a worker process can take it)."""
    measure: Callable[[Path, Sequence[int]], dict[str, Any]] | None = None
    """``measure(run_dir, snapshots)``: measurements of the run's snapshots taken in the worker
    right after the training, stored as the result's ``measured``: the snapshots live on the
    machine that trained them, so a study that reads them later (the gradient study) may find
    them gone. A stored result without them is trained again (the earlier one set aside)."""

    @property
    def name(self) -> str:
        """The result's name and the run folder's: ``LABEL-ENV-sSEED``."""
        return f"{slug(self.label)}-{self.env}-s{self.seed}"

    def spec(self) -> Any:
        from helmsman.algos import get

        return get(self.algo) if isinstance(self.algo, str) else self.algo


def slug(label: str) -> str:
    """A label as a folder name: letters, digits, ``.``, ``-`` and ``_`` kept, the rest dropped."""
    return "".join(c for c in label.replace(" ", "-") if c.isalnum() or c in ".-_")


# What a training's fingerprint leaves out: where and how it runs, not what it trains.
BOOKKEEPING = ("run_dir", "threads", "progress", "tensorboard", "device", "compile")
def config_fields(task: Task) -> dict[str, Any]:
    """The fields of the config ``task`` trains, but :data:`BOOKKEEPING`, with a ``precision``
    of ``auto`` as what it resolves to here (:func:`_report.trained_fields`)."""
    spec = task.spec()
    cfg = spec.make_config(task.env, "auto", seed=task.seed, run_dir="-",
                           **{**task.settings, **task.overrides})
    fields = {k: v for k, v in asdict(cfg).items() if k not in BOOKKEEPING}
    if "precision" in fields:  # every field kept, only auto resolved
        fields["precision"] = trained_fields(fields)["precision"]
    return fields


def _hash(name: str, fields: Mapping[str, Any]) -> str:
    text = json.dumps([name, dict(fields)], sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def fingerprint(task: Task) -> str:
    """A short hash of the full config ``task`` trains (its algorithm's name and every field but
    :data:`BOOKKEEPING`): two tasks with the same fingerprint train the same thing."""
    return _hash(task.spec().name, config_fields(task))


def fingerprints(task: Task) -> set[str]:
    """:func:`fingerprint` and the names the same training had before the fields of
    :data:`_report.LATER_FIELDS` that hold their off value were added (each subset of them left
    out; tests/test_claim_suite.py checks the stored results)."""
    fields, name = config_fields(task), task.spec().name
    off = [k for k in fields if k not in trained_fields(fields)]
    return {_hash(name, {k: v for k, v in fields.items() if k not in dropped})
            for r in range(len(off) + 1) for dropped in itertools.combinations(off, r)}


# -- one training ---------------------------------------------------------------------------------
class Snapshots:
    """A :class:`helmsman.Callback` that copies the run's ``last.pt`` to ``snapshots/step-K.pt``
    when the checkpoint of a step in ``steps`` is written."""

    def __init__(self, run_dir: Path, steps: Sequence[int]) -> None:
        self.folder, self.steps = run_dir / "snapshots", set(steps)

    def on_checkpoint(self, step: int, path: Path) -> None:
        if step in self.steps:
            self.folder.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, self.folder / snapshot_name(step))


def snapshot_name(step: int) -> str:
    return f"step-{step:09d}.pt"


def thin(pairs: Sequence[tuple[int, float]], points: int = CURVE_POINTS) -> list[list[float]]:
    """``[steps, values]`` of a logged curve, at most ``points`` rows evenly spaced over it (the
    last kept), values to 5 significant digits (NaN and inf as JSON strings)."""
    if not pairs:
        return [[], []]
    keep = sorted(set(np.linspace(0, len(pairs) - 1, min(points, len(pairs))).round().astype(int)))
    steps = [int(pairs[i][0]) for i in keep]
    values: list[Any] = [_short(pairs[i][1]) for i in keep]
    return [steps, values]


def _short(v: float) -> float | str:
    return float(f"{v:.5g}") if math.isfinite(v) else str(v)


def number(v: Any) -> float:
    """A stored value back as a float (``"nan"``, ``"inf"`` as the floats they name)."""
    return float(v)


def perform(out: Path, task: Task, curves: Sequence[str], deadline: float | None) -> dict | None:
    """Train ``task`` into ``out/runs/NAME`` and return its result (None when ``deadline`` cut it:
    it checkpointed and the next call resumes it). A module-level function that stores nothing,
    so that :func:`train_tasks` can hand it to worker processes."""
    run_dir = out / "runs" / task.name
    callbacks = [Snapshots(run_dir, task.snapshots)] if task.snapshots else []
    o = train_run(out, task.spec(), slug(task.label), task.env, task.seed, task.settings,
                  resume_cut=True, callbacks=[*callbacks, *deadlines(deadline)], **task.overrides)
    if o.cut:
        return None
    result: dict[str, Any] = {
        "final": {k: _short(v) for k in curves if (v := o.last(k)) is not None},
        "best_return": o.best("eval/return"),
        "curves": {k: thin(o.metrics[k]) for k in curves if k in o.metrics},
        "run": f"{out.name}/runs/{task.name}",
        "fingerprint": fingerprint(task),
        "code": code_version(),
        "cpu": cpu_model(),
        "seconds": round(o.seconds, 1),
    }
    if o.error is not None:
        result["error"] = o.error
    else:
        if task.probe is not None and o.policy is not None:
            result["probe"] = task.probe(o.policy, task.env, 10_000 + task.seed)
        if task.measure is not None:
            result["measured"] = task.measure(run_dir, task.snapshots)
    return result


def complete(task: Task, result: dict) -> bool:
    """Whether a stored ``result`` holds all that ``task`` records: its snapshots' measurements
    where it takes them (a failed training counts as complete: it is a finding)."""
    return task.measure is None or "measured" in result or "error" in result


# -- the queue ------------------------------------------------------------------------------------
def borrow(store: ResultStore, task: Task) -> bool:
    """Copy ``task``'s result from a sibling study's results file where one holds it with the same
    fingerprint (stored with ``borrowed`` naming that study). Returns whether it did."""
    wanted = fingerprints(task)
    for sibling in sorted(p for p in store.out.parent.glob(f"*/{FILE}") if p.parent != store.out):
        try:
            found = json.loads(sibling.read_text()).get("trainings", {}).get(task.name)
        except (OSError, ValueError):
            continue
        if (found and found.get("fingerprint") in wanted and "error" not in found
                and complete(task, found)):
            kept = {k: v for k, v in found.items() if k != "borrowed"}
            store.put(task.name, {**kept, "borrowed": sibling.parent.name})
            log(f"  {task.name}: the same training is stored by {sibling.parent.name}; copied")
            return True
    return False


def train_tasks(store: ResultStore, tasks: Sequence[Task], curves: Sequence[str], jobs: int = 1,
                deadline: float | None = None) -> list[Task]:
    """Train every task not yet stored (nor borrowed), ``jobs`` at a time in worker processes (in
    this one for 1), storing each result as it ends; at ``deadline`` (a ``time.time()``) no new
    training starts and those in flight checkpoint and stop. Returns the tasks left unfinished."""
    for t in tasks:  # stored before its measurements were taken with it
        if (found := store.get(t.name)) is None or complete(t, found) or t.measure is None:
            continue
        run_dir = store.out.parent / found["run"]
        if all((run_dir / "snapshots" / snapshot_name(k)).is_file() for k in t.snapshots):
            store.put(t.name, {**found, "measured": t.measure(run_dir, t.snapshots)})
            log(f"  {t.name}: its snapshots measured")
        else:  # kept until the new training replaces it
            log(f"  {t.name}: stored without its snapshots' measurements, and the snapshots are "
                "not on this machine; trained again")
    pending = [t for t in tasks if not ((found := store.get(t.name)) is not None
                                        and complete(t, found)) and not borrow(store, t)]
    if pending:
        log(f"{len(pending)} training{'s' * (len(pending) != 1)} to run, {jobs} at a time")
    left: list[Task] = []

    def open_() -> bool:
        return deadline is None or time.time() < deadline - 60.0

    def record(task: Task, result: dict | None) -> None:
        if result is None:
            left.append(task)
            return
        if task.name in store:  # the incomplete one it replaces
            store.set_aside(task.name, f"{task.name}-unmeasured")
        store.put(task.name, result)

    if jobs <= 1:
        for task in pending:
            if not open_():
                left.append(task)
                continue
            record(task, perform(store.out, task, curves, deadline))
        return left
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from helmsman.studies.smoothness import follow_parent

    queue = list(pending)
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                             initializer=follow_parent, initargs=(os.getpid(),)) as pool:
        running: dict = {}
        while True:
            while len(running) < jobs and queue and open_():
                task = queue.pop(0)
                running[pool.submit(perform, store.out, task, curves, deadline)] = task
            if not running:
                break
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                record(running.pop(future), future.result())
    return left + queue


def progress(tasks: Sequence[Task], store: ResultStore) -> str:
    """``N of M trainings stored (K borrowed)``, with the command-line hint when some are left."""
    have = [t for t in tasks if t.name in store]
    borrowed = sum("borrowed" in (store.get(t.name) or {}) for t in have)
    text = f"{len(have)} of {len(tasks)} trainings stored" + (
        f" ({borrowed} copied from a sibling study)" if borrowed else "")
    return text + ("." if len(have) == len(tasks) else
                   "; the rest train when the same command runs again.")


# -- statistics over seeds ------------------------------------------------------------------------
def values(store: ResultStore, tasks: Sequence[Task], key: str | Callable[[dict], Any]) -> list:
    """The value of ``key`` (a final metric's name, or a function of the stored result) of each
    task's stored result that has it and did not fail."""
    out = []
    for t in tasks:
        r = store.get(t.name)
        if r is None or "error" in r:
            continue
        v = key(r) if callable(key) else r.get("final", {}).get(key)
        if v is not None:
            out.append(number(v))
    return out


def ci_cell(xs: Sequence[float], reps: int = 5_000) -> str:
    """``mean [low, high]`` of per-seed values: the percentile bootstrap interval of the mean
    (95%, :mod:`helmsman.tools.stats`' bootstrap); the mean alone for one seed; NaN and inf
    counted apart; an em dash for none."""
    from helmsman.tools.report import fmt
    from helmsman.tools.stats import Bootstrap, aggregate_interval

    good = [x for x in xs if math.isfinite(x)]
    bad = len(xs) - len(good)
    note = f" (+{bad} non-finite)" if bad else ""
    if not good:
        return "\u2014" + note
    if len(good) == 1:
        return f"{fmt(good[0])}{note}"
    est = aggregate_interval(np.asarray(good, dtype=float)[:, None], Bootstrap(reps=reps))
    mean, lo, hi = (float(a[1]) for a in (est.point, est.low, est.high))  # index 1: the mean
    return f"{fmt(mean)} [{fmt(lo)}, {fmt(hi)}]{note}"


# -- the answer to a claim, part by part and env by env -------------------------------------------
@dataclass(frozen=True)
class Part:
    """One testable part of a study's claim on one env: the figures it rests on and the verdict
    (``True``: holds, ``False``: does not, ``None``: nothing stored to decide it yet)."""

    env: str
    part: str
    measured: str
    holds: bool | None


VERDICTS = {True: "holds", False: "does not hold", None: "not measured yet"}
DISCUSSION = "discussion.md"
"""The file in a study's folder, written by whoever read the results, whose text the report quotes
under the answer as the reason the locomotion answers differ from the small envs'."""


def answer_section(parts: Sequence[Part], out: Path, rule: str) -> str:
    """The report's answer: a table of every (env, part) verdict with its figures, ``rule`` (how
    the verdicts are decided), then each part whose verdict on a locomotion env differs from the
    one on the small envs, and the reason from ``out/discussion.md`` where one was written."""
    from helmsman.tools.report import markdown_table

    rows = [[p.env, p.part, p.measured, VERDICTS[p.holds]] for p in parts]
    text = markdown_table(["env", "part of the claim", "measured", "answer"], rows)
    text += "\n\n" + rule
    differ = differences(parts)
    text += "\n\n**Where the locomotion answer differs from the small envs'.** " + (
        ("\n\n" + "\n".join(differ)) if differ else
        "Nowhere among the parts measured on both." if any(
            p.holds is not None and p.env in LOCOMOTION for p in parts) else
        "Not known yet: no locomotion training of this study is stored.")
    note = out / DISCUSSION
    if differ:
        why = note.read_text().strip() if note.is_file() else (
            f"Not written yet (the study's `{DISCUSSION}`, quoted here, holds it).")
        text += "\n\n**Why.** " + why
    return text


def differences(parts: Sequence[Part]) -> list[str]:
    """``- part: holds on the small envs (...), does not hold on HalfCheetah-v5`` for every part
    whose measured verdict on a locomotion env is not the one (or not every one) it has on the
    small envs."""
    lines = []
    for name in dict.fromkeys(p.part for p in parts):
        mine = [p for p in parts if p.part == name and p.holds is not None]
        small = [p for p in mine if p.env not in LOCOMOTION]
        seen = {p.holds for p in small}
        for p in mine:
            if p.env in LOCOMOTION and small and seen != {p.holds}:
                where = ", ".join(f"{VERDICTS[q.holds]} on {q.env}" for q in small)
                lines.append(f"- {name}: {VERDICTS[p.holds]} on {p.env}; {where}.")
    return lines


def mean_of(xs: Sequence[float]) -> float | None:
    """The mean of the finite values (None where there are none)."""
    good = [x for x in xs if math.isfinite(x)]
    return float(np.mean(good)) if good else None


def curve(result: dict, key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values)`` of one stored curve (empty arrays when absent)."""
    steps, vals = result.get("curves", {}).get(key, [[], []])
    return np.asarray(steps, dtype=np.int64), np.asarray([number(v) for v in vals], dtype=float)


def plot_curves(store: ResultStore, groups: Mapping[str, Sequence[Task]],
                panels: Sequence[tuple[str, str]], path: Path, title: str = "",
                logy: Sequence[str] = ()) -> Path:
    """Stored training curves: a panel per ``(metric, axis label)``, a colour per group (its
    seeds' lines thin, their mean bold where the seeds share steps)."""
    from helmsman.studies._report import figure, save_figure

    ncols = min(3, len(panels))
    nrows = math.ceil(len(panels) / ncols)
    fig, axes = figure(nrows, ncols, panel=(3.8, 2.8))
    for ax, (key, ylabel) in zip(axes.flat, panels, strict=False):
        for g, (label, tasks) in enumerate(groups.items()):
            runs = [curve(r, key) for t in tasks if (r := store.get(t.name)) is not None]
            runs = [(s, v) for s, v in runs if len(s)]
            for s, v in runs:
                ax.plot(s, v, color=f"C{g}", lw=0.6, alpha=0.45)
            if runs and all(np.array_equal(runs[0][0], s) for s, _ in runs):
                ax.plot(runs[0][0], np.mean([v for _, v in runs], axis=0), color=f"C{g}", lw=1.6,
                        label=label)
            elif runs:
                ax.plot([], [], color=f"C{g}", label=label)
        if key in logy:
            ax.set_yscale("log")
        ax.set_title(key, fontsize=9)
        ax.set_xlabel("env step")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


CLAIM_CURVES = ("eval/return", "eval/action_jerk", "eval/sign_flip_rate", "eval/high_freq_power",
                "train/u_abs_mean", "train/saturation", "train/entropy", "train/log_std_mean",
                "train/alpha", "train/actor_loss", "train/critic_loss")
"""The curves every claim study stores: the union of what their reports read, so that a training
one study stored serves the others."""
SNAPSHOT_SHARES = (0.2, 0.5, 1.0)
"""Where in a locomotion run the baseline SAC's snapshots are taken (early, middle, late)."""


TRACE_STEPS = 150
"""Steps of the deterministic action trace a probe keeps (the discretization study plots it)."""


def trace_probe(policy: Any, env_id: str, seed: int) -> dict[str, Any]:
    """``{"trace": [T][A]}``: the first :data:`TRACE_STEPS` deterministic actions (env units) of
    one evaluation episode from ``env.reset(seed=seed)``."""
    from helmsman.training.envs import make_env

    env = make_env(env_id)
    actions: list[list[Any]] = []
    try:
        obs, _ = env.reset(seed=seed)
        while len(actions) < TRACE_STEPS:
            action = np.asarray(policy.act(obs, deterministic=True), dtype=np.float64)
            actions.append([_short(float(a)) for a in action.reshape(-1)])
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    finally:
        env.close()
    return {"trace": actions}


def probe_policy(
    policy: Any, env_id: str, seed: int, n_states: int = 200, n_samples: int = 256
) -> dict[str, Any]:
    """Exact and as-scored entropy, ``|u|`` and ``da/du`` of a SAC actor on visited states, and
    its deterministic action trace (:func:`trace_probe`).

    The states are those of the stochastic policy from ``env.reset(seed=seed)`` on (resetting
    when an episode ends) until ``n_states`` are collected.
    """
    import torch

    from helmsman.core.distributions import SquashedGaussian
    from helmsman.training.envs import make_env

    env = make_env(env_id)
    obs_list: list[np.ndarray] = []
    try:
        obs, _ = env.reset(seed=seed)
        while len(obs_list) < n_states:
            obs_list.append(obs)
            obs, _, terminated, truncated, _ = env.step(policy.act(obs, deterministic=False))
            if terminated or truncated:
                obs, _ = env.reset()
    finally:
        env.close()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        obs_t = torch.as_tensor(
            np.asarray(obs_list), dtype=torch.float32, device=policy.action_loc.device
        )
        scored = policy.dist(obs_t)  # the run's own log pi, Jacobian term as it was trained
        exact = SquashedGaussian(scored.base.mean, scored.base.log_std, -1.0, 1.0, "exact",
                                 policy.log_std_min, policy.log_std_max)
        u = scored.base.rsample((n_samples,), gen)  # [n_samples, n_states, A]
        found = {
            "entropy_exact": float(-exact.log_prob_latent(u).mean()),
            "entropy_scored": float(-scored.log_prob_latent(u).mean()),
            "u_abs": float(u.abs().mean()),
            "dadu": float((1.0 - torch.tanh(u).square()).mean()),
        }
    return {**{k: _short(v) for k, v in found.items()}, **trace_probe(policy, env_id, seed)}


def measure_snapshots(run_dir: Path, snapshots: Sequence[int], quick: bool = False,
                      seed: int | None = None) -> dict[str, dict[str, Any]]:
    """:func:`~helmsman.studies.real_gradients.measure_snapshot` of each of a run's ``snapshots``
    steps (``RUN/snapshots/``), by step, at the gradient study's sizes, its draws seeded by
    ``seed`` (:data:`~helmsman.studies.real_gradients.MEASURE_SEED` by default): what the
    baseline measures of itself right after it ends, while the snapshots (full-agent
    checkpoints, replay buffer included) are still on the machine."""
    from helmsman.studies.real_gradients import MEASURE_SEED, QUICK_SIZES, SIZES, measure_snapshot

    sizes = QUICK_SIZES if quick else SIZES
    seed = MEASURE_SEED if seed is None else seed
    return {str(step): {**measure_snapshot(run_dir, Path(run_dir) / "snapshots"
                                           / snapshot_name(step), seed=seed, **sizes),
                        "sizes": "quick" if quick else "full"}
            for step in snapshots}


def base_sac(env: str, seed: int, settings: dict[str, Any], locomotion: bool,
             quick: bool = False) -> Task:
    """The claim studies' shared baseline: SAC with the exact Jacobian, the clamped log-std and the
    learned temperature, labelled ``SAC``, its final policy probed (:func:`probe_policy`); on the
    locomotion envs with the gradient study's snapshots, measured in the worker as soon as the
    training ends (:func:`measure_snapshots`, at the quick
    sizes for ``quick``), whichever study trains it."""
    steps = int(settings["steps"])
    every = int(settings["checkpoint_every"])
    shots = tuple(max(every, round(f * steps / every) * every) for f in SNAPSHOT_SHARES)
    if not locomotion:
        return Task(env, seed, "SAC", "sac", settings, probe=probe_policy)
    return Task(env, seed, "SAC", "sac", settings, snapshots=tuple(sorted(set(shots))),
                probe=probe_policy, measure=functools.partial(measure_snapshots, quick=quick))


def study_tasks(envs: Sequence[str], seeds: Sequence[int],
                make: Callable[[str, int], list[Task]]) -> list[Task]:
    """``make(env, seed)`` for every seed, then env: seed 0 of every env is trained first, so a
    study cut early has an answer on each env."""
    return [t for s in seeds for env in envs for t in make(env, s)]


def run_tasks(out: Path, tasks: Sequence[Task], jobs: int = 1, deadline: float | None = None,
              report_only: bool = False) -> ResultStore:
    """The study's results file, after training what it lacks (nothing with ``report_only``)."""
    store = ResultStore(out)
    if not report_only:
        left = train_tasks(store, tasks, CLAIM_CURVES, jobs, deadline)
        if left:
            log(f"{len(left)} training{'s' * (len(left) != 1)} left for the next call (--hours)")
    return store


def command(name: str, study: Any, envs: Sequence[str], default_envs: Sequence[str],
            seeds: int | None) -> str:
    """The ``helmsman study`` command that reproduces a claim study's report."""
    from helmsman.studies._report import command_line

    return (command_line(name, study.out, study.quick, study.seed)
            + ("" if tuple(envs) == tuple(default_envs) else " --envs " + " ".join(envs))
            + ("" if seeds is None else f" --seeds {seeds}"))


def deadline_of(hours: float | None) -> float | None:
    """``time.time()`` ``hours`` from now (None for no limit); ``--hours`` must be positive."""
    from helmsman.errors import HelmsmanError

    if hours is None:
        return None
    if not hours > 0:
        raise HelmsmanError(f"--hours must be more than 0, got {hours:g}.")
    return time.time() + hours * 3600
