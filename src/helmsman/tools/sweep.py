"""Seed-and-hyperparameter sweeps on Ray: every (setting, seed) pair is one Ray task.

::

    helmsman sweep sac --env Hopper-v5 --seeds 0-9 --grid lr=3e-4,1e-3 --steps 100000

A sweep folder holds ``sweep.json`` (the sweep and each trial's status, attempts, last error,
final return) and one ordinary run folder per trial, ``DIR/<setting>/seed-<n>/``. Keys of
``--grid`` and ``--set`` are config fields, values read as the field's type (``hidden=64x64``,
``alpha=none``); ``lr`` sets ``lr`` where a config has it, else every ``*_lr`` field. Every config
is built (and so checked) before Ray starts. Re-running the same command skips complete trials,
resumes those with a ``last.pt`` (a larger ``--steps`` extends them) and retries failed ones up
to ``max_retries`` times. Trials run without a progress bar, with torch threads set to their CPUs.
One driver at a time holds a sweep folder (its ``.lock``, as a run folder's); SIGTERM stops a
sweep as Ctrl-C does.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import os
import signal
import threading
import time
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from helmsman.errors import HelmsmanError
from helmsman.tools.parsing import coerce, parse_seeds, split_values
from helmsman.tools.report import format_value

SWEEP_FILE = "sweep.json"
RESERVED = {
    "env": "use --env", "seed": "use --seeds", "steps": "use --steps", "run_dir": "use --out",
    "progress": "trials never show a progress bar",
}
"""Config fields a sweep sets itself -> what to do instead (the end of the error sentence)."""
# Fields that may change between invocations of one sweep without making it another sweep.
BOOKKEEPING = {"run_dir", "progress", "threads", "device", "steps"}


# -- the trials ------------------------------------------------------------------------------
@dataclass
class Space:
    """An algorithm's config fields, their types and what ``lr`` stands for; ``reserved`` are the
    fields the command sets itself, ``flags`` the flags that name settings (for messages)."""

    algo: str
    spec: Any
    types: dict[str, Any]
    lr_targets: tuple[str, ...]
    reserved: Mapping[str, str] = field(default_factory=lambda: RESERVED)
    flags: str = "swept with --grid or --set"

    @classmethod
    def of(cls, algo: str, reserved: Mapping[str, str] = RESERVED,
           flags: str = "swept with --grid or --set") -> Space:
        from helmsman.algos import get

        spec = get(algo)
        hints = typing.get_type_hints(spec.config)
        names = [f.name for f in dataclasses.fields(spec.config)]
        targets = ("lr",) if "lr" in names else tuple(n for n in names if n.endswith("_lr"))
        return cls(algo, spec, {n: hints[n] for n in names}, targets, reserved, flags)

    def resolve(self, key: str) -> tuple[str, ...]:
        """The config fields ``key`` sets, or a clear error for a reserved or unknown one."""
        if key in self.reserved:
            raise HelmsmanError(f"{key!r} cannot be {self.flags}; {self.reserved[key]}.")
        key = self.spec.config.renamed.get(key, key)
        if key in self.types:
            return (key,)
        if key == "lr" and self.lr_targets:
            return self.lr_targets
        valid = sorted(set(self.types) - set(self.reserved))
        alias = f" and lr (sets {', '.join(self.lr_targets)})" if self.lr_targets else ""
        raise HelmsmanError(
            f"unknown {self.algo.upper()} setting {key!r}; valid ones are "
            f"{', '.join(valid)}{alias}."
        )

    def expand(self, values: Mapping[str, Any]) -> dict[str, Any]:
        """User keys (``lr`` included) to config fields, each value of the field's type."""
        out: dict[str, Any] = {}
        for key, value in values.items():
            for name in self.resolve(key):
                if name in out:
                    raise HelmsmanError(
                        f"{name!r} is set twice (through {key!r} and another key); give it once."
                    )
                out[name] = coerce(value, self.types[name], key)
        return out


@dataclass
class Trial:
    key: str
    """``<setting>/seed-<n>``, also the run folder's path inside the sweep folder."""
    tag: str
    values: dict[str, Any]
    seed: int
    overrides: dict[str, Any]


def setting_tag(values: Mapping[str, Any]) -> str:
    """A folder name for one grid point: ``lr=0.001__batch_size=256`` (``base`` without a grid)."""
    if not values:
        return "base"
    tag = "__".join(f"{k}={format_value(v)}" for k, v in values.items())
    return "".join(ch if ch.isalnum() or ch in "=._+-" else "-" for ch in tag)


def plan(space: Space, seeds: Sequence[int], grid: Mapping[str, Sequence[Any]],
         fixed: Mapping[str, Any], steps: int | None, cpus_per_trial: float,
         gpus_per_trial: float) -> list[Trial]:
    """Every (setting, seed) trial with the config overrides it trains with."""
    # unknown keys fail before any value is read
    targets = {key: space.resolve(key) for key in grid}
    fixed_fields = space.expand(fixed)
    for key, names in targets.items():
        clash = set(names) & set(fixed_fields)
        if clash:
            raise HelmsmanError(f"{', '.join(sorted(clash))} is both swept (--grid {key}) and "
                                "fixed (--set); give it once.")
        if not grid[key]:
            raise HelmsmanError(f"--grid {key} has no values.")
    base = dict(fixed_fields)
    if "threads" in space.types and "threads" not in base:
        base["threads"] = max(1, int(cpus_per_trial))
    if "device" in space.types and "device" not in base and not gpus_per_trial:
        base["device"] = "cpu"
    if steps is not None:
        base["steps"] = steps
    trials, tags = [], set()
    for combo in itertools.product(*grid.values()):
        values = {k: coerce(v, space.types[targets[k][0]], k)
                  for k, v in zip(grid, combo, strict=True)}
        tag = setting_tag(values)
        if tag in tags:
            raise HelmsmanError(
                f"two grid points share the folder name {tag!r}; give distinct values."
            )
        tags.add(tag)
        swept = space.expand(values)
        for seed in seeds:
            overrides = {**base, **swept, "seed": seed, "progress": False}
            trials.append(Trial(f"{tag}/seed-{seed}", tag, values, seed, overrides))
    return trials


def run_trial(algo: str, env: str, preset: str | None, overrides: dict[str, Any], run_dir: str,
              threads: int, trust_snapshots: bool = False,
              callbacks: Sequence[Any] = ()) -> dict[str, Any]:
    """Train (or resume) one trial in this process; never raises, returns its status.

    This is the body of a sweep's Ray task and of a tune's trial (``callbacks`` report to Ray
    Tune). A run folder with ``checkpoints/last.pt`` is resumed; otherwise the leftovers of an
    attempt that died before its first checkpoint are cleared first.
    """
    from helmsman.algos import get
    from helmsman.training.envs import EnvRef, require_trusted
    from helmsman.training.metrics import read_metrics
    from helmsman.training.runs import RunDir
    from helmsman.training.threads import torch_threads

    start = time.perf_counter()
    run = RunDir(run_dir)
    resumed = run.last.exists()
    try:
        spec = get(algo)
        if resumed:
            keep = {k: overrides[k] for k in ("steps", "progress", "threads", "device")
                    if k in overrides}
            cfg = spec.config_from_run(run_dir, **keep)
            # the trial folder's env code runs only when it is the env this command names
            require_trusted(EnvRef.of(cfg), str(run.config), env)
        else:
            _clear_partial(run)
            cfg = spec.make_config(env, preset, **overrides, run_dir=run_dir)
        with torch_threads(threads):
            result = spec.train(cfg, resume=resumed, env_snapshot=trust_snapshots,
                                callbacks=callbacks)
        if result.last_eval is not None:
            final = float(result.last_eval["mean_return"])
        else:  # a resumed run that had already finished evaluates nothing new
            final = read_metrics(run_dir).get("eval/return", [(0, float("nan"))])[-1][1]
        status = "interrupted" if result.interrupted else "complete"
        return {"status": status, "step": int(result.step), "final_return": final, "error": None,
                "resumed": resumed, "wall_s": round(time.perf_counter() - start, 2)}
    except Exception as exc:  # the sweep reports it and goes on
        message = str(exc) if isinstance(exc, HelmsmanError) else f"{type(exc).__name__}: {exc}"
        return {"status": "failed", "step": None, "final_return": None, "error": message,
                "resumed": resumed, "wall_s": round(time.perf_counter() - start, 2)}


def check_env(cfg: Any, algo: str) -> None:
    """Make ``cfg``'s env once and check that ``algo`` can train on it (a clear error if not)."""
    from helmsman.training.envs import EnvRef, check_box_env

    probe = EnvRef.of(cfg).make()
    try:
        check_box_env(probe, algo)
    finally:
        probe.close()


def _clear_partial(run: Any) -> None:
    """Remove the files of an attempt that died before its first checkpoint (a fresh run refuses a
    folder that holds any): config, metrics, TensorBoard events and a stale best.pt."""
    import shutil

    if run.tb.is_dir():
        shutil.rmtree(run.tb)
    for path in (run.config, run.metrics, run.best):
        path.unlink(missing_ok=True)


# -- the sweep -------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepSettings:
    """What a sweep trains and where, beside the algorithm and the env: ``helmsman sweep``'s
    flags."""

    seeds: Sequence[int] | str = "0-4"
    """Seeds of every setting: a range (``"0-9"``), a list (``"0,3,5"``) or both, or ints."""
    grid: Mapping[str, Sequence[Any] | str] | None = None
    """Setting -> its values (a string is split on commas: ``"3e-4,1e-3"``); their product."""
    overrides: Mapping[str, Any] | None = None
    """Fixed settings of every trial (text is read as the field's type)."""
    steps: int | None = None
    """Env steps of every trial (default: the preset's, then the config's)."""
    preset: str | None = "auto"
    """Hyperparameter preset of every trial, as in ``helmsman train`` (None: plain defaults)."""
    out: str | os.PathLike | None = None
    """Sweep folder (default: ``sweeps/ENV-ALGO``)."""
    address: str | None = None
    """A Ray cluster to join instead of starting a local Ray."""
    cpus_per_trial: float = 1.0
    """CPUs Ray reserves per trial (also its torch threads)."""
    gpus_per_trial: float = 0.0
    """GPUs Ray reserves per trial (0: trials run on the CPU)."""
    max_retries: int = 1
    """Retries of a failed trial before it is left failed."""
    num_cpus: int | None = None
    """CPUs of a local Ray (default: every core)."""
    trust_snapshots: bool = False
    """Resume unfinished trials mid-episode from the env snapshots (pickles) in their last.pt."""


@dataclass
class SweepResult:
    """What :func:`sweep` did: the folder, every trial's status, and which ran now."""

    out: Path
    trials: dict[str, dict[str, Any]]
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    @property
    def failed(self) -> list[str]:
        return [k for k, t in self.trials.items() if t["status"] != "complete"]


@dataclass
class _Sweep:
    """A sweep checked and ready to run: its trials, their configs and its ``sweep.json`` state."""

    algo: str
    env: str
    settings: SweepSettings
    out: Path
    trials: list[Trial]
    configs: dict[str, Any]
    threads: int
    record: dict[str, Any]
    """What makes it this sweep (``sweep.json`` keeps it)."""
    state: dict[str, Any] = field(default_factory=dict)

    @property
    def statuses(self) -> dict[str, dict[str, Any]]:
        return self.state["trials"]

    def save(self) -> None:
        _save_state(self.out, self.state)


def sweep(algo: str, env: str, settings: SweepSettings | None = None, *,
          echo: Callable[[str], None] = print, **fields: Any) -> SweepResult:
    """Run every (grid point, seed) trial of ``algo`` on ``env`` as a Ray task.

    ``settings`` (or its fields given by name, ``seeds="0-4"``) say which trials and where. A
    resumed trial starts fresh episodes unless ``trust_snapshots``: the env snapshot in its
    ``last.pt`` is a pickle, unpickled only when asked for. Example::

        helmsman.tools.sweep.sweep("sac", "Pendulum-v1", seeds="0-4", grid={"lr": [3e-4, 1e-3]},
                             steps=20_000, out="sweeps/pendulum")
    """
    settings = dataclasses.replace(settings or SweepSettings(), **fields)
    job = _prepare(algo, env, settings)
    lock = lock_folder(job.out, "sweep")
    try:
        return _sweep(job, echo)
    finally:
        lock.release()


def _sweep(job: _Sweep, echo: Callable[[str], None]) -> SweepResult:
    """The sweep of a checked job, its folder locked: mark, skip and run its trials."""
    job.state = _load_state(job.out, job.record)
    todo, skipped = _mark_trials(job)
    result = SweepResult(job.out, {t.key: job.statuses[t.key] for t in job.trials},
                         [t.key for t in todo], skipped)
    if skipped:
        echo(f"{len(skipped)} of {len(job.trials)} trials already complete in {job.out}; "
             "skipping them.")
    if todo:
        _run_on_ray(job, todo, echo)
    return result


def _prepare(algo: str, env: str, s: SweepSettings) -> _Sweep:
    """Everything a user can get wrong fails here, before Ray starts: names, types, the env, the
    preset, a folder that holds another sweep."""
    seeds = parse_seeds(s.seeds) if isinstance(s.seeds, str) else tuple(int(x) for x in s.seeds)
    grid = {k: split_values(v) if isinstance(v, str) else list(v)
            for k, v in (s.grid or {}).items()}
    overrides = dict(s.overrides or {})
    if s.cpus_per_trial <= 0 or s.gpus_per_trial < 0 or s.max_retries < 0:
        raise HelmsmanError(
            "cpus_per_trial must be positive, gpus_per_trial and max_retries at least 0."
        )
    space = Space.of(algo)
    grid = {k: [coerce(v, space.types[space.resolve(k)[0]], k) for v in vals]
            for k, vals in grid.items()}
    trials = plan(space, seeds, grid, overrides, s.steps, s.cpus_per_trial, s.gpus_per_trial)
    out = Path(s.out or f"sweeps/{env}-{algo}").resolve()
    threads = int(trials[0].overrides.get("threads") or max(1, int(s.cpus_per_trial)))
    configs = {t.key: space.spec.make_config(env, s.preset, **t.overrides, run_dir=str(out / t.key))
               for t in trials}
    first = next(iter(configs.values()))
    check_env(first, algo)
    record = {
        "algo": algo, "env": env, "preset": s.preset, "steps": first.steps, "seeds": list(seeds),
        "grid": _jsonable(grid), "set": _jsonable(space.expand(overrides)),
        "cpus_per_trial": s.cpus_per_trial, "gpus_per_trial": s.gpus_per_trial,
        "max_retries": s.max_retries,
    }
    return _Sweep(algo, env, s, out, trials, configs, threads, record)


def _mark_trials(job: _Sweep) -> tuple[list[Trial], list[str]]:
    """``(trials to run, keys of complete ones)``; every trial's entry in ``sweep.json`` is made
    (or kept) and the file written."""
    todo, skipped = [], []
    for t in job.trials:
        previous = job.statuses.get(t.key, {})
        marked = previous.get("status") == "complete"
        complete = _check_folder(job.out / t.key, job.configs[t.key], marked)
        entry = {"setting": t.tag, "values": _jsonable(t.values), "seed": t.seed, "run_dir": t.key,
                 "status": "pending", "attempts": 0, "error": None, "final_return": None,
                 "step": None, "wall_s": None, "resumed": False, **previous}
        if complete:
            skipped.append(t.key)
        else:
            entry["status"] = "pending"
            todo.append(t)
        job.statuses[t.key] = entry
    job.state.update(job.record)
    job.save()
    return todo, skipped


def _run_on_ray(job: _Sweep, todo: list[Trial], echo: Callable[[str], None]) -> None:
    """Run ``todo`` as Ray tasks, retrying failed ones; ``sweep.json`` follows every change."""
    s = job.settings
    ray, started = start_ray(s.address, s.num_cpus, s.cpus_per_trial, s.gpus_per_trial)
    try:
        task = ray.remote(run_trial).options(num_cpus=s.cpus_per_trial,
                                             num_gpus=s.gpus_per_trial, max_retries=0)

        def submit(t: Trial) -> Any:
            entry = job.statuses[t.key]
            entry.update(status="running", attempts=entry["attempts"] + 1)
            return task.remote(job.algo, job.env, s.preset, t.overrides, str(job.out / t.key),
                               job.threads, s.trust_snapshots)

        echo(f"Sweep {job.algo} on {job.env}: {len(todo)} trials, {s.cpus_per_trial:g} CPU(s) "
             f"each, into {job.out}")
        with sigterm_as_ctrl_c():
            pending = {submit(t): (t, 0) for t in todo}
            job.save()
            _collect(ray, job, pending, submit, echo)
    except KeyboardInterrupt:
        for entry in job.statuses.values():
            if entry["status"] == "running":
                entry["status"] = "interrupted"
        job.save()
        echo("Interrupted; run the same command again to resume the unfinished trials in "
             f"{job.out}.")
        raise
    finally:
        if started:
            ray.shutdown()


def _collect(ray: Any, job: _Sweep, pending: dict[Any, tuple[Trial, int]],
             submit: Callable[[Trial], Any], echo: Callable[[str], None]) -> None:
    """Wait for each task in turn, record its outcome and resubmit a failed one while it has
    retries left."""
    retries, total, done = job.settings.max_retries, len(pending), 0
    while pending:
        [ref], _ = ray.wait(list(pending), num_returns=1)
        t, tries = pending.pop(ref)
        try:
            outcome = ray.get(ref)
        except Exception as exc:  # the worker died (out of memory, a crash): not the trial's error
            first_line = (str(exc).splitlines() or [""])[0]
            outcome = {"status": "failed", "error": f"{type(exc).__name__}: {first_line}"}
        job.statuses[t.key].update(outcome)
        if outcome["status"] == "failed" and tries < retries:
            echo(f"  {t.key}: failed ({outcome['error']}); retrying ({tries + 1} of {retries})")
            pending[submit(t)] = (t, tries + 1)
        else:
            done += 1
            echo(f"  [{done}/{total}] {t.key}: {_describe(job.statuses[t.key])}")
        job.save()


def _describe(entry: dict[str, Any]) -> str:
    if entry["status"] == "complete":
        return f"complete, final return {entry['final_return']:.1f} ({entry['wall_s']:.0f} s)"
    return f"{entry['status']}: {entry['error']}"


def lock_folder(out: Path, what: str) -> Any:
    """Hold ``out/.lock`` for the whole of a tune or sweep (``what``): a second driver on the same
    folder is refused in one sentence naming the holder's pid. It is the run folder's lock
    (:class:`~helmsman.training.runs.RunLock`: ``flock``, released by the OS when its holder
    dies, kill -9 included); only the sentence names the folder's kind and ``--out``."""
    from helmsman.training.runs import RunDir, RunLock

    if out.exists() and not out.is_dir():
        raise HelmsmanError(f"{str(out)!r} is a file, not a {what} folder; choose another --out.")
    try:
        return RunLock(RunDir(out)).acquire()
    except HelmsmanError:
        try:
            holder = (out / ".lock").read_text().strip() or "unknown"
        except OSError:
            holder = "unknown"
        raise HelmsmanError(
            f"{what} folder {str(out)!r} is in use by another helmsman process (pid {holder}); "
            "wait for it to finish (or stop it), or choose another --out."
        ) from None


@contextmanager
def sigterm_as_ctrl_c() -> Iterator[None]:
    """Within the block, SIGTERM does what Ctrl-C does: it calls the SIGINT handler of the moment
    (Ray Tune's, which ends the experiment and saves its state, or Python's, which raises
    KeyboardInterrupt). Installed after Ray starts, it replaces the handler Ray's core installs,
    whose abort leaves the sweep's or tune's record saying "running"."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return

    def forward(signum: int, frame: Any) -> None:
        handler = signal.getsignal(signal.SIGINT)
        if callable(handler):
            handler(signal.SIGINT, frame)
        else:
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, forward)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def start_ray(address: str | None, num_cpus: int | None, cpus: float,
              gpus: float) -> tuple[Any, bool]:
    """``(ray, started)``: a local Ray sized ``num_cpus`` (default all cores), or the cluster at
    ``address``; one already initialized in this process is used as it is."""
    try:
        import ray
    except ImportError:
        raise HelmsmanError(
            "helmsman sweep needs Ray; install it with pip install 'helmsman[distributed]'."
        ) from None
    if ray.is_initialized():
        return ray, False
    quiet: dict[str, Any] = dict(include_dashboard=False, logging_level=logging.ERROR,
                                 log_to_driver=False)
    if address:
        ray.init(address=address, logging_level=logging.ERROR, log_to_driver=False)
        return ray, True
    ray.init(num_cpus=num_cpus or os.cpu_count(), **quiet)
    have = ray.cluster_resources()
    if have.get("CPU", 0) < cpus or have.get("GPU", 0) < gpus:
        ray.shutdown()
        raise HelmsmanError(
            f"a trial asks for {cpus:g} CPU(s) and {gpus:g} GPU(s) but this machine's Ray has "
            f"{have.get('CPU', 0):g} and {have.get('GPU', 0):g}; "
            "lower --cpus-per-trial/--gpus-per-trial."
        )
    return ray, True


def _check_folder(path: Path, cfg: Any, marked_complete: bool) -> bool:
    """Whether the trial at ``path`` is complete; a clear error when it holds another config."""
    from helmsman.training.runs import RunDir, read_config

    run = RunDir(path)
    if not run.config.is_file():
        return False
    _, stored = read_config(path)
    wanted = json.loads(json.dumps(asdict(cfg)))
    differ = sorted(k for k in set(stored) | set(wanted)
                    if k not in BOOKKEEPING and stored.get(k) != wanted.get(k))
    if differ:
        shown = ", ".join(f"{k} {stored.get(k)!r} (now {wanted.get(k)!r})" for k in differ[:4])
        raise HelmsmanError(
            f"{str(path)!r} holds a run of another config ({shown}); choose another --out."
        )
    if stored.get("steps", 0) > cfg.steps:
        raise HelmsmanError(f"{str(path)!r} was trained for {stored['steps']:,} steps, more than "
                            f"--steps {cfg.steps:,}; choose another --out.")
    return marked_complete and stored.get("steps") == cfg.steps and run.last.exists()


def _load_state(out: Path, spec: dict[str, Any]) -> dict[str, Any]:
    """The sweep.json of ``out`` (a new one if absent); an error when it is another sweep's."""
    file = out / SWEEP_FILE
    if not file.is_file():
        return {**spec, "trials": {}}
    try:
        state = json.loads(file.read_text())
    except json.JSONDecodeError as exc:
        raise HelmsmanError(
            f"{file} is unreadable ({exc}); delete it to start the sweep afresh."
        ) from None
    for key in ("algo", "env"):  # the rest is checked against each run folder's own config
        if state.get(key) != spec[key]:
            raise HelmsmanError(
                f"{str(out)!r} holds another sweep ({key} {state.get(key)!r}, not "
                f"{spec[key]!r}); choose another --out."
            )
    state.setdefault("trials", {})
    return state


def _save_state(out: Path, state: dict[str, Any]) -> None:
    """Write sweep.json atomically."""
    from helmsman.training.checkpoints import atomic_write

    state["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    atomic_write(out / SWEEP_FILE, json.dumps(state, indent=2))


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))


__all__ = ["Space", "SweepResult", "SweepSettings", "check_env", "lock_folder", "plan",
           "run_trial", "sigterm_as_ctrl_c", "start_ray", "sweep"]
