"""Hyperparameter tuning on Ray Tune: Optuna's TPE proposes settings, ASHA stops weak trials early.

::

    helmsman tune sac --env Pendulum-v1 --trials 20 --steps 10000 --space lr=loguniform:1e-4:3e-3

TPE: Bergstra et al. 2011 (Optuna's ``TPESampler``, seeded); ASHA: Li et al. 2020, arXiv:1810.05934.
Each trial is an ordinary run folder, ``DIR/trial-0001`` ..., trained with the same ``--seed``
for ``--steps``. Trials checkpoint at every evaluation (``checkpoint_every = eval_every``) and
report ``--metric`` to Ray Tune just after each checkpoint, so ASHA only ever stops a trial at a
step its ``last.pt`` holds: ``helmsman train --resume DIR/trial-0003`` continues it.
``DIR/tune.json`` holds every trial's settings, reports and status, ``DIR/best.toml`` the best
complete trial's algorithm settings and env (``helmsman train ALGO --config DIR/best.toml``),
``DIR/ray`` Ray Tune's own state. The same command again redoes nothing: a finished tune prints
its table again, an interrupted one resumes with ``--trust-snapshots`` (Ray Tune's restore, which
unpickles ``DIR/ray``: finished trials are kept, unfinished ones continue from their ``last.pt``,
and a trial that ``tune.json`` records as ended trains no further); other settings in the same
folder are refused unless ``--force``, which deletes what the earlier tune wrote there. One
driver at a time holds a tune folder (its ``.lock``, as a run folder's); SIGTERM stops a tune as
Ctrl-C does.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import re
import shutil
import time
import types
import typing
import warnings
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from helmsman.errors import HelmsmanError
from helmsman.tools.parsing import coerce, parse_assignment, parse_value, split_values
from helmsman.tools.report import format_value, markdown_table
from helmsman.tools.sweep import (
    RESERVED,
    Space,
    check_env,
    lock_folder,
    run_trial,
    sigterm_as_ctrl_c,
    start_ray,
)
from helmsman.training.config import _describe as describe_type
from helmsman.training.threads import free_cores

# The recorder is a Ray Tune callback; without Ray, tune() says what to install before using it.
try:
    from ray.tune import Callback as _TuneCallback
except ImportError:  # pragma: no cover - exercised only without the extra
    _TuneCallback = object  # type: ignore[misc,assignment]  # the stand-in without Ray

TUNE_FILE, BEST_FILE, RAY_DIR = "tune.json", "best.toml", "ray"
INSTALL = 'helmsman tune needs Ray Tune and Optuna; install them with pip install -e ".[tune]".'
TUNE_RESERVED = {
    **RESERVED,
    "seed": "use --seed",
    "threads": "each trial runs one torch thread (--concurrent sets how many trials run at once)",
    "checkpoint_every": "trials checkpoint at every evaluation; set eval_every instead",
}
"""Config fields a tune sets itself -> what to do instead."""
ENDED = ("complete", "stopped", "failed")
"""The statuses of a trial that has ended."""
SETTINGS = ("algo", "env", "preset", "steps", "seed", "num_trials", "metric", "mode", "space",
            "set", "grace_period", "reduction_factor")
"""What makes two invocations the same tune (concurrency, the cluster and GPUs may change)."""


# -- the search space ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Uniform:
    """A float drawn uniformly from ``[low, high]``; ``log``: uniformly in log space."""

    low: float
    high: float
    log: bool = False

    def text(self) -> str:
        return f"{'loguniform' if self.log else 'uniform'}:{self.low:g}:{self.high:g}"

    def corners(self) -> tuple[Any, ...]:
        return (self.low, self.high)

    def to_tune(self, tune: Any) -> Any:
        return (tune.loguniform if self.log else tune.uniform)(self.low, self.high)


@dataclass(frozen=True)
class IntRange:
    """An integer drawn uniformly from ``low..high``, both included; ``log``: in log space."""

    low: int
    high: int
    log: bool = False

    def text(self) -> str:
        return f"{'logint' if self.log else 'int'}:{self.low}:{self.high}"

    def corners(self) -> tuple[Any, ...]:
        return (self.low, self.high)

    def to_tune(self, tune: Any) -> Any:
        draw = tune.lograndint if self.log else tune.randint
        return draw(self.low, self.high + 1)  # Tune's upper bound is exclusive


@dataclass(frozen=True)
class Choice:
    """One of ``values``, each of the setting's type."""

    values: tuple[Any, ...]

    def text(self) -> str:
        return "choice:" + ",".join(format_value(v) for v in self.values)

    def corners(self) -> tuple[Any, ...]:
        return self.values

    def to_tune(self, tune: Any) -> Any:
        # Optuna's categories are plain scalars: (64, 64) travels as "64x64" and is parsed back.
        return tune.choice([format_value(v) if isinstance(v, tuple) else v for v in self.values])


Dimension = Uniform | IntRange | Choice
KINDS = "uniform:LOW:HIGH, loguniform:LOW:HIGH, int:LOW:HIGH, logint:LOW:HIGH or choice:A,B,..."

_LR = Uniform(1e-4, 3e-3, log=True)
_OFF_POLICY: dict[str, Dimension] = {
    "lr": _LR,
    "batch_size": Choice((64, 128, 256, 512)),
    "gamma": Choice((0.95, 0.98, 0.99, 0.995)),
    "tau": Uniform(1e-3, 5e-2, log=True),
    "hidden": Choice(((64, 64), (256, 256), (400, 300))),
}
_ON_POLICY: dict[str, Dimension] = {
    "n_steps": Choice((256, 512, 1024, 2048)),
    "gamma": Choice((0.95, 0.98, 0.99, 0.995, 0.999)),
    "gae_lambda": Choice((0.9, 0.95, 0.98, 0.99)),
}
DEFAULT_SPACES: dict[str, dict[str, Dimension]] = {
    "sac": dict(_OFF_POLICY),
    "td3": {**_OFF_POLICY, "exploration_noise": Uniform(0.05, 0.3)},
    "ddpg": {**_OFF_POLICY, "exploration_noise": Uniform(0.05, 0.3)},
    # CrossQ has no target networks (no tau); its critics are wider than its actor.
    "crossq": {k: v for k, v in _OFF_POLICY.items() if k != "tau"}
    | {
        "critic_hidden": Choice(((256, 256), (512, 512), (1024, 1024))),
        "policy_delay": Choice((1, 3)),
    },
    "tqc": {
        **_OFF_POLICY,
        "critic_hidden": Choice(((256, 256), (512, 512), (512, 512, 512))),
        "top_quantiles_to_drop_per_net": IntRange(0, 5),
    },
    "dqn-grid": {**_OFF_POLICY, "exploration_fraction": Uniform(0.05, 0.5)},
    "ppo": {
        "lr": Uniform(1e-5, 3e-3, log=True),
        **_ON_POLICY,
        "batch_size": Choice((32, 64, 128, 256)),
        "n_epochs": Choice((5, 10, 20)),
        "clip_coef": Choice((0.1, 0.2, 0.3)),
        "ent_coef": Uniform(1e-8, 1e-2, log=True),
    },
    "trpo": {"critic_lr": _LR, **_ON_POLICY, "max_kl": Uniform(1e-3, 5e-2, log=True)},
    # REINFORCE bootstraps nothing: gae_lambda does not act on it.
    "reinforce": {"lr": _LR, **{k: v for k, v in _ON_POLICY.items() if k != "gae_lambda"}},
    # A2C's rollouts are short (RL Zoo searches 8 to 2048 steps per env).
    "a2c": {
        "lr": _LR,
        **_ON_POLICY,
        "n_steps": Choice((5, 8, 32, 128)),
        "gae_lambda": Choice((0.9, 0.95, 1.0)),
        "ent_coef": Uniform(1e-8, 1e-2, log=True),
    },
}
"""Each algorithm's default search space (``lr`` sets every learning rate of a config, as in a
sweep)."""


def tune_space(algo: str) -> Space:
    """The settings of ``algo`` that a tune can search or fix."""
    return Space.of(algo, TUNE_RESERVED, "set with --space or --set")


def parse_dimension(text: str, space: Space) -> tuple[str, Dimension]:
    """``KEY=KIND:ARGS`` (``lr=loguniform:1e-5:1e-2``, ``batch_size=choice:64,256``) as
    ``(KEY, Dimension)``, checked against the setting's type; one clear sentence if it is wrong."""
    key, spec = parse_assignment(text, "--space")
    if key == "eval_every":
        raise HelmsmanError(
            "eval_every cannot be tuned (trials report at every evaluation); "
            "fix it with --set eval_every=N."
        )
    names = space.resolve(key)
    tp = _scalar(space.types[names[0]])
    kind, _, rest = spec.partition(":")
    usage = f"cannot read --space {text!r}; write {key}={KINDS}."
    if kind == "choice":
        values = split_values(rest)
        if not rest.strip() or not all(values):
            raise HelmsmanError(usage)
        typed = tuple(parse_value(v, space.types[names[0]], key) for v in values)
        if len(set(typed)) != len(typed):
            raise HelmsmanError(
                f"--space {key} lists a value twice ({spec}); give each choice once."
            )
        return key, Choice(typed)
    if kind not in ("uniform", "loguniform", "int", "logint"):
        raise HelmsmanError(usage)
    bounds = rest.split(":")
    if len(bounds) != 2 or not all(b.strip() for b in bounds):
        raise HelmsmanError(usage)
    integer = kind in ("int", "logint")
    if tp is not (int if integer else float):
        fits = {
            int: "int:LOW:HIGH, logint:LOW:HIGH or choice:A,B,...",
            float: "uniform:LOW:HIGH or loguniform:LOW:HIGH",
        }
        raise HelmsmanError(
            f"--space {key} takes {describe_type(tp)}, which {kind} cannot draw; "
            f"use {fits.get(tp, 'choice:A,B,...')}."
        )
    low, high = (parse_value(b, int if integer else float, key) for b in bounds)
    if not low < high:
        raise HelmsmanError(f"--space {key}={spec}: LOW must be below HIGH.")
    log = kind.startswith("log")
    if log and low <= 0:
        raise HelmsmanError(f"--space {key}={spec}: a log scale needs LOW above 0.")
    return key, (IntRange(low, high, log) if integer else Uniform(low, high, log))


def _scalar(tp: Any) -> Any:
    """``float`` for ``float | None``; other annotations as they are."""
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    optional = typing.get_origin(tp) in (typing.Union, types.UnionType) and len(args) == 1
    return args[0] if optional else tp


def search_space(
    space: Space, given: Mapping[str, Dimension], fixed: Mapping[str, Any], use_default: bool = True
) -> dict[str, Dimension]:
    """The default space of ``space.algo`` (unless ``use_default``) with ``given`` on top; a default
    entry that sets a field that ``given`` or ``fixed`` sets is dropped (theirs win)."""
    fixed_fields = {name for key in fixed for name in space.resolve(key)}
    given_fields: dict[str, str] = {}
    for key in given:
        for name in space.resolve(key):
            if name in fixed_fields:
                raise HelmsmanError(
                    f"{name!r} is both searched (--space {key}) and fixed (--set); give it once."
                )
            if name in given_fields:
                raise HelmsmanError(
                    f"{name!r} is searched twice (--space {given_fields[name]} "
                    f"and --space {key}); give it once."
                )
            given_fields[name] = key
    taken = fixed_fields | set(given_fields)
    out = {
        k: d
        for k, d in (DEFAULT_SPACES.get(space.algo, {}) if use_default else {}).items()
        if not set(space.resolve(k)) & taken
    }
    out.update(given)
    if not out:
        raise HelmsmanError(
            f"nothing to tune: {space.algo} has no default space left; give --space KEY={KINDS}."
        )
    return out


# -- reporting from a trial ------------------------------------------------------------------------
class TuneReport:
    """The helmsman callback of a trial: after each checkpoint it reports the latest value of
    ``metric`` (when one was logged since the last report) with the env step, through ``report``
    (``ray.tune.report``). Ray Tune stops a function trial by raising ``SystemExit`` inside
    ``report``; the hook then returns True, which ends the run as a Ctrl-C does, checkpoint kept."""

    def __init__(self, metric: str, report: Callable[[dict[str, Any]], None]) -> None:
        self.metric, self.report = metric, report
        self.latest: float | None = None
        self.fresh = False
        self.reports = 0
        self.stopped = False

    def on_log(self, step: int, metrics: dict[str, float]) -> None:
        if self.metric in metrics:
            self.latest, self.fresh = metrics[self.metric], True

    def on_checkpoint(self, step: int, path: Path) -> bool | None:
        if not self.fresh or self.stopped:
            return None
        self.fresh = False
        self.reports += 1
        try:
            self.report({self.metric: self.latest, "env_step": step})
        except SystemExit:  # the scheduler's STOP, raised by Ray Tune in this thread
            self.stopped = True
            return True
        return None


def _ray_report() -> Callable[[dict[str, Any]], None]:
    """``ray.tune.report`` (Ray 2.40 on), else ``ray.train.report`` (2.9 to 2.39)."""
    import ray
    from ray import tune

    major, minor = (int(x) for x in ray.__version__.split(".")[:2])
    if (major, minor) >= (2, 40):
        return tune.report
    import ray.train

    return ray.train.report


def _trial(params: dict[str, Any], job: dict[str, Any]) -> None:
    """One trial, in a Ray Tune worker: train (or resume) the run folder named after the trial."""
    from ray import tune

    from helmsman.training.metrics import read_metrics

    report = _ray_report()
    run_dir = Path(job["out"]) / tune.get_context().get_trial_name()
    metric = job["metric"]
    overrides = {**job["base"], **tune_space(job["algo"]).expand(params)}
    if _replay(load_state(Path(job["out"]))["trials"].get(run_dir.name, {}), metric, report):
        return
    reporter = TuneReport(metric, report)
    outcome = run_trial(job["algo"], job["env"], job["preset"], overrides, str(run_dir), threads=1,
                        trust_snapshots=job["trust_snapshots"], callbacks=[reporter])
    if outcome["status"] == "failed":  # the recorder keeps this sentence in tune.json
        raise HelmsmanError(outcome["error"])
    if not reporter.reports:
        # a trial resumed after its run had finished logs nothing new: its last value stands
        logged = read_metrics(run_dir) if (run_dir / "metrics.csv").is_file() else {}
        if not logged.get(metric):
            names = ", ".join(sorted(logged)[:12]) or "none"
            raise HelmsmanError(
                f"the metric {metric!r} was never logged; choose --metric among "
                f"the run's ({names})."
            )
        step, value = logged[metric][-1]
        report({metric: value, "env_step": step})


def _replay(
    recorded: dict[str, Any], metric: str, report: Callable[[dict[str, Any]], None]
) -> bool:
    """Report again what ``tune.json`` recorded of this trial; True when the trial has ended.

    Ray Tune saves its state every ten seconds or more, ``tune.json`` at every event: after a
    kill -9 the state a resumed tune starts from may hold as unfinished (or not know) a trial
    that had reported, stopped or completed since. Such a trial reports its recorded values
    again, in their order, so that ASHA's rungs and TPE hold what they held when it ran; one that
    ended trains no further (a failed one raises its sentence again), so a resumed tune never
    revives a trial that ASHA had stopped (issue 42). The recorder ignores the repeated reports."""
    if recorded.get("status") == "failed":
        raise HelmsmanError(recorded.get("error") or f"no {metric} was reported")
    for step, value, _ in recorded.get("reports", []):
        try:
            report({metric: value, "env_step": step})
        except SystemExit:  # the scheduler's STOP, as when the trial first reported this value
            return True
    return recorded.get("status") in ENDED


def _trial_name(trial: Any) -> str:
    """``trial-0001``: Ray Tune's trial counter, which starts each trial's experiment tag."""
    head = str(getattr(trial, "experiment_tag", "")).split("_")[0]
    return f"trial-{int(head):04d}" if head.isdigit() else f"trial-{trial.trial_id}"


# -- the record of a tune --------------------------------------------------------------------------
class Recorder(_TuneCallback):
    """Ray Tune driver callback: keeps ``tune.json`` current, one entry per trial (its parameters,
    each report as ``[env_step, value, n]`` with ``n`` its place among all the tune's reports in
    the order the scheduler saw them, its status) and prints a line as each trial ends."""

    def __init__(self, out: str, metric: str, mode: str, steps: int, trials: int,
                 space: dict[str, str], algo: str) -> None:
        self.out, self.metric, self.mode, self.steps, self.trials = out, metric, mode, steps, trials
        self.space, self.algo = space, algo

    def _update(
        self, trial: Any, change: Callable[[dict[str, Any], dict[str, Any]], None]
    ) -> dict[str, Any] | None:
        """Apply ``change`` to the trial's entry and save; an entry already ended stays as it is
        (a resumed tune replays such a trial, see :func:`_replay`) and gives None."""
        state = load_state(Path(self.out))
        name = _trial_name(trial)
        params = _decode(self.algo, trial.config, self.space)
        entry = state["trials"].setdefault(name, new_entry(name, params))
        if entry["status"] in ENDED:
            return None
        change(state, entry)
        save_state(Path(self.out), state)
        return entry

    def on_trial_start(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._update(trial, lambda state, e: e.update(status="running", error=None))

    def on_trial_result(
        self, iteration: int, trials: list, trial: Any, result: dict, **info: Any
    ) -> None:
        def change(state: dict[str, Any], e: dict[str, Any]) -> None:
            if self.metric not in result or "env_step" not in result:
                return
            step, value = int(result["env_step"]), float(result[self.metric])
            if e["step"] is not None and step <= e["step"]:
                return  # a report replayed by a resumed trial (see _replay), recorded already
            state["reports"] = state.get("reports", 0) + 1
            e["reports"].append([step, value, state["reports"]])
            higher = self.mode == "max"
            better = e["best"] is None or (value > e["best"] if higher else value < e["best"])
            e.update(
                step=step, last=value, **({"best": value, "best_step": step} if better else {})
            )

        self._update(trial, change)

    def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        def change(state: dict[str, Any], e: dict[str, Any]) -> None:
            if e["step"] is None:
                e.update(status="failed", error=f"no {self.metric} was reported")
            else:
                e["status"] = "complete" if e["step"] >= self.steps else "stopped"

        entry = self._update(trial, change)
        if entry is not None:
            self._announce(entry)

    def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        """A trial raised (a helmsman error: its one sentence) or its worker died."""
        lines = []
        if getattr(trial, "error_file", None) and Path(trial.error_file).is_file():
            lines = [ln for ln in Path(trial.error_file).read_text().splitlines() if ln.strip()]
        message = lines[-1].strip() if lines else "the trial's worker died"
        message = re.sub(r"^helmsman\.errors\.HelmsmanError: ", "", message)
        entry = self._update(trial, lambda state, e: e.update(status="failed", error=message))
        if entry is not None:
            self._announce(entry)

    def _announce(self, e: dict[str, Any]) -> None:
        entries = load_state(Path(self.out))["trials"].values()
        done = sum(t["status"] in ENDED for t in entries)
        print(f"  [{done}/{self.trials}] {e['run_dir']}: {describe(e, self.metric)}", flush=True)


def new_entry(name: str, params: dict[str, Any]) -> dict[str, Any]:
    return {
        "run_dir": name,
        "params": params,
        "status": "pending",
        "step": None,
        "last": None,
        "best": None,
        "best_step": None,
        "error": None,
        "reports": [],
    }


def _decode(algo: str, config: Mapping[str, Any], space: Mapping[str, str]) -> dict[str, Any]:
    """The sampled parameters with their setting's types (``"64x64"`` back to ``[64, 64]``)."""
    settings = tune_space(algo)
    out = {}
    for key in space:
        if key in config:
            value = coerce(config[key], settings.types[settings.resolve(key)[0]], key)
            out[key] = list(value) if isinstance(value, tuple) else value
    return out


def describe(e: dict[str, Any], metric: str) -> str:
    if e["status"] == "failed":
        return f"failed: {e['error']}"
    if e["status"] in ("complete", "stopped") and e["last"] is not None:
        how = "complete" if e["status"] == "complete" else "stopped by ASHA"
        return f"{how} at step {e['step']:,}, {metric} {e['last']:.4g}"
    return e["status"]


def load_state(out: Path) -> dict[str, Any]:
    file = out / TUNE_FILE
    try:
        return json.loads(file.read_text())
    except json.JSONDecodeError as exc:
        raise HelmsmanError(
            f"{file} is unreadable ({exc}); pass --force to start the tune afresh."
        ) from None


def save_state(out: Path, state: dict[str, Any]) -> None:
    """Write tune.json atomically."""
    from helmsman.training.checkpoints import atomic_write

    state["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    atomic_write(out / TUNE_FILE, json.dumps(state, indent=2))


# -- the tune --------------------------------------------------------------------------------------
@dataclass
class TuneResult:
    """What :func:`tune` did: the folder, every trial's entry, the best one and whether all
    ended."""

    out: Path
    trials: dict[str, dict[str, Any]]
    best: str | None
    finished: bool
    table: str
    ran: bool = True
    """False when the folder held this tune, finished, and nothing was run again."""
    notes: list[str] = field(default_factory=list)


@dataclass
class TunePlan:
    """A tune checked and ready to run: the search space, every trial's fixed overrides (``base``)
    and the settings that make it this tune (``tune.json`` keeps them)."""

    algo: str
    env: str
    preset: str | None
    spec: Any
    dims: dict[str, Dimension]
    base: dict[str, Any]
    settings: dict[str, Any]
    notes: list[str]

    @property
    def steps(self) -> int:
        return self.settings["steps"]


@dataclass(frozen=True)
class TuneSettings:
    """What a tune searches, for how long, where and on what, beside the algorithm and the env
    (``helmsman tune``'s flags)."""

    trials: int = 20
    """Trials to run, each proposed by TPE from the results so far."""
    space: Mapping[str, Dimension | str] | None = None
    """Setting -> a :class:`Dimension` or its text (``"loguniform:1e-5:1e-2"``), on top of the
    default space (replacing the entries it overlaps)."""
    overrides: Mapping[str, Any] | None = None
    """Fixed settings of every trial; a fixed key leaves the default space."""
    default_space: bool = True
    """Start from the algorithm's default space (False: search only ``space``)."""
    metric: str = "eval/return"
    """Metric that trials report after each checkpoint, that TPE optimizes and ASHA compares."""
    mode: Literal["max", "min"] = "max"
    """Whether a higher or a lower ``metric`` is better."""
    steps: int | None = None
    """Env steps of every trial (default: the preset's, then the config's)."""
    seed: int = 0
    """Seed of every trial's training and of the TPE sampler."""
    concurrent: int | None = None
    """Trials at once (default: the cores other processes leave free; with ``address``, what the
    cluster holds)."""
    grace_period: int | None = None
    """Env steps before ASHA may stop a trial (default: steps / reduction_factor^2, at least
    eval_every)."""
    reduction_factor: float = 3.0
    """ASHA keeps the top 1/reduction_factor of the trials at each rung."""
    preset: str | None = "auto"
    """Hyperparameter preset of every trial, as in ``helmsman train`` (None: plain defaults)."""
    out: str | os.PathLike | None = None
    """Tune folder (default: ``tunes/ENV-ALGO``)."""
    address: str | None = None
    """A Ray cluster to join instead of starting a local Ray."""
    gpus_per_trial: float = 0.0
    """GPUs Ray reserves per trial (0: trials run on the CPU)."""
    force: bool = False
    """Replace a tune with other settings in ``out`` (deletes what that tune wrote there)."""
    trust_snapshots: bool = False
    """Trust the pickles in ``out``: resume an interrupted tune from Ray Tune's own state
    (``out/ray``) and its trials mid-episode from the env snapshots in their ``last.pt``."""


def plan_tune(algo: str, env: str, settings: TuneSettings | None = None, **fields: Any) -> TunePlan:
    """Everything a user can get wrong fails here, before Ray starts: names, types, the values at
    the ends of each range and every choice, the env, the schedule. ``settings`` (or its fields
    given by name) as for :func:`tune`."""
    s = dataclasses.replace(settings or TuneSettings(), **fields)
    if s.trials < 1 or s.reduction_factor <= 1 or s.gpus_per_trial < 0:
        raise HelmsmanError(
            "trials must be at least 1, reduction_factor above 1 and gpus_per_trial at least 0."
        )
    if s.mode not in ("max", "min"):
        raise HelmsmanError(f"mode must be 'max' or 'min', not {s.mode!r}.")
    known = tune_space(algo)
    given = {
        k: parse_dimension(f"{k}={d}", known)[1] if isinstance(d, str) else d
        for k, d in (s.space or {}).items()
    }
    overrides = dict(s.overrides or {})
    fixed = known.expand(overrides)
    dims = search_space(known, given, overrides, s.default_space)
    base: dict[str, Any] = {**fixed, "threads": 1, "seed": s.seed, "progress": False}
    if "device" not in base and not s.gpus_per_trial:
        base["device"] = "cpu"
    if s.steps is not None:
        base["steps"] = s.steps
    first = known.spec.make_config(env, s.preset, **base)
    # A trial reports just after a checkpoint, so ASHA stops it at a step its last.pt holds.
    base.update(steps=first.steps, checkpoint_every=first.eval_every)
    _check_corners(known, dims, env, s.preset, base)
    check_env(first, algo)
    grace = s.grace_period
    if grace is None:
        grace = max(first.eval_every, math.ceil(first.steps / s.reduction_factor**2))
    if not 1 <= grace <= first.steps:
        raise HelmsmanError(
            f"--grace-period must lie between 1 and --steps ({first.steps:,}), got {grace:,}."
        )
    notes = []
    if first.eval_every >= first.steps and s.metric.startswith("eval/"):
        notes.append(
            f"trials evaluate only at their end (eval_every {first.eval_every:,} >= steps "
            f"{first.steps:,}), so ASHA cannot stop any early; lower it with "
            "--set eval_every=N."
        )
    record = {
        "algo": algo,
        "env": env,
        "preset": s.preset,
        "steps": first.steps,
        "seed": s.seed,
        "num_trials": s.trials,
        "metric": s.metric,
        "mode": s.mode,
        "space": {k: d.text() for k, d in dims.items()},
        "set": json.loads(json.dumps(fixed, default=str)),
        "grace_period": grace,
        "reduction_factor": s.reduction_factor,
    }
    return TunePlan(algo, env, s.preset, known.spec, dims, base, record, notes)


def _check_corners(known: Space, dims: Mapping[str, Dimension], env: str, preset: str | None,
                   base: Mapping[str, Any]) -> None:
    """Build the config at both ends of every range and at every choice: a clear error for a
    space that reaches an invalid config."""
    for key, dim in dims.items():
        for value in dim.corners():
            try:
                known.spec.make_config(env, preset, **{**base, **known.expand({key: value})})
            except HelmsmanError as exc:
                raise HelmsmanError(
                    f"--space {key}={dim.text()} reaches a config that is not "
                    f"valid at {format_value(value)}: {exc}"
                ) from None


def tune(algo: str, env: str, settings: TuneSettings | None = None, *,
         echo: Callable[[str], None] = print, **fields: Any) -> TuneResult:
    """Tune ``algo`` on ``env``: ``trials`` trials proposed by TPE (seeded by ``seed``) over the
    default space with ``space`` on top (``{"lr": "loguniform:1e-5:1e-2"}`` or a
    :class:`Dimension`), ``overrides`` fixed, weak trials stopped by ASHA on ``metric``; at most
    ``concurrent`` at once (default: the cores other processes leave free). ``settings`` is a
    :class:`TuneSettings`, or give its fields by name. Example::

        helmsman.tools.tune.tune("sac", "Pendulum-v1", trials=20, steps=10_000,
        out="tunes/pendulum")
    """
    s = dataclasses.replace(settings or TuneSettings(), **fields)
    _require()
    if s.concurrent is not None and s.concurrent < 1:
        raise HelmsmanError(f"concurrent must be at least 1, got {s.concurrent}.")
    plan = plan_tune(algo, env, s)
    out = Path(s.out or f"tunes/{env.replace('/', '-').replace(':', '-')}-{algo}").resolve()
    if out.exists() and not out.is_dir():
        raise HelmsmanError(f"{str(out)!r} exists and holds no tune; choose another --out.")
    lock = lock_folder(out, "tune")
    try:
        return _tune(plan, out, s, echo)
    finally:
        lock.release()


def _tune(plan: TunePlan, out: Path, s: TuneSettings, echo: Callable[[str], None]) -> TuneResult:
    """The tune of a checked plan, its folder locked: start, resume or show it."""
    state, how = prepare(out, plan.settings, s.force)
    for note in plan.notes:
        echo(f"note: {note}")
    if how == "finished":
        echo(f"{out} holds this tune, finished; nothing to run again.")
        return _finish(out, plan.spec, state, ran=False, echo=echo)
    if how == "restore":
        if not s.trust_snapshots:
            raise HelmsmanError(
                f"the interrupted tune in {str(out)!r} resumes from Ray Tune's state in "
                f"{out / RAY_DIR}, pickles that can run code when loaded; pass --trust-snapshots "
                "if you trust that folder, or --force to start the tune afresh."
            )
        ended = sum(t["status"] in ENDED for t in state["trials"].values())
        echo(f"Resuming the tune in {out}: {ended} of {s.trials} trials ended.")
    concurrent = s.concurrent or (None if s.address else free_cores())
    _fit(plan, out, how == "restore", concurrent, s, echo)
    state = load_state(out)
    for entry in state["trials"].values():
        if entry["status"] in ("running", "pending"):
            entry["status"] = "interrupted"
    ended_trials = [t for t in state["trials"].values() if t["status"] in ENDED]
    state["finished"] = len(ended_trials) >= s.trials
    save_state(out, state)
    return _finish(out, plan.spec, state, ran=True, echo=echo, notes=plan.notes)


def _fit(plan: TunePlan, out: Path, restore: bool, concurrent: int | None, s: TuneSettings,
         echo: Callable[[str], None]) -> None:
    """Run (or restore and go on with) the Ray Tune experiment in ``out/ray``, on a local Ray of
    ``concurrent`` CPUs unless ``s.address`` names a cluster. SIGTERM stops it as Ctrl-C does."""
    gpus_per_trial = s.gpus_per_trial
    job = {
        "algo": plan.algo,
        "env": plan.env,
        "preset": plan.preset,
        "base": plan.base,
        "metric": plan.settings["metric"],
        "out": str(out),
        "trust_snapshots": s.trust_snapshots,
    }
    # no progress tables: the recorder prints a line per trial
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    # tune.json and the run folders are the record
    os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")
    # trials keep the driver's working directory
    os.environ.setdefault("RAY_CHDIR_TO_TRIAL_DIR", "0")
    ray, started = start_ray(s.address, concurrent, 1.0, gpus_per_trial)
    try:
        import optuna
        from ray import tune as ray_tune

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        trainable = ray_tune.with_resources(
            ray_tune.with_parameters(_trial, job=job), {"cpu": 1, "gpu": gpus_per_trial}
        )
        if restore:
            tuner = ray_tune.Tuner.restore(str(out / RAY_DIR), trainable, resume_unfinished=True)
        else:
            tuner = _new_tuner(plan, out, trainable, concurrent, echo)
        with sigterm_as_ctrl_c():
            _quiet_fit(tuner)
    finally:
        if started:
            ray.shutdown()


def _new_tuner(
    plan: TunePlan, out: Path, trainable: Any, concurrent: int | None, echo: Callable[[str], None]
) -> Any:
    """A fresh Ray Tune experiment: TPE over ``plan.dims``, ASHA on the metric, the recorder."""
    import optuna
    from ray import tune as ray_tune
    from ray.tune.schedulers import ASHAScheduler
    from ray.tune.search.optuna import OptunaSearch

    s = plan.settings
    where = f"{concurrent} at once" if concurrent else "as many at once as the cluster holds"
    space = ", ".join(f"{k}={d.text()}" for k, d in plan.dims.items())
    echo(
        f"Tune {plan.algo} on {plan.env}: {s['num_trials']} trials of {plan.steps:,} steps, "
        f"{where}, TPE over {space}; ASHA on {s['metric']} ({s['mode']}) from step "
        f"{s['grace_period']:,}, reduction factor {s['reduction_factor']:g}; into {out}"
    )
    recorder = Recorder(
        str(out), s["metric"], s["mode"], plan.steps, s["num_trials"], s["space"], plan.algo
    )
    return ray_tune.Tuner(
        trainable,
        param_space={k: d.to_tune(ray_tune) for k, d in plan.dims.items()},
        tune_config=ray_tune.TuneConfig(
            metric=s["metric"],
            mode=s["mode"],
            num_samples=s["num_trials"],
            max_concurrent_trials=concurrent,
            search_alg=OptunaSearch(sampler=optuna.samplers.TPESampler(seed=s["seed"])),
            # stop_last_trials=False: a trial past the last rung runs to its end, never cut there
            scheduler=ASHAScheduler(time_attr="env_step", max_t=plan.steps,
                                    grace_period=s["grace_period"],
                                    reduction_factor=s["reduction_factor"], stop_last_trials=False),
            trial_name_creator=_trial_name,
            trial_dirname_creator=_trial_name,
        ),
        run_config=_run_config()(
            name=RAY_DIR, storage_path=str(out), verbose=0, callbacks=[recorder]
        ),
    )


def _quiet_fit(tuner: Any) -> None:
    """``tuner.fit()`` without Ray Tune's tracebacks of failed trials (the recorder prints their
    sentence) and without Optuna's warning about a restored trial's iteration count."""
    quiet = logging.getLogger("ray.tune")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)
    try:
        with warnings.catch_warnings():
            # a restored trial counts Ray's iterations from 1 again; Optuna's pruner data is all
            # it costs
            warnings.filterwarnings(
                "ignore", message="The reported value is ignored", category=UserWarning
            )
            tuner.fit()
    finally:
        quiet.setLevel(level)


def _require() -> None:
    try:
        import optuna  # noqa: F401
        import ray.tune  # noqa: F401
        from ray.tune.search.optuna import OptunaSearch  # noqa: F401
    except ImportError:
        raise HelmsmanError(INSTALL) from None


def _run_config() -> Any:
    """``ray.tune.RunConfig`` (Ray 2.40 on), else ``ray.train.RunConfig``."""
    from ray import tune as ray_tune

    if hasattr(ray_tune, "RunConfig"):
        return ray_tune.RunConfig
    import ray.train

    return ray.train.RunConfig


How = Literal["new", "restore", "finished"]


def _written_by_tune(path: Path) -> bool:
    """Whether ``path`` (in a tune folder) is something a tune wrote there."""
    if path.name in (TUNE_FILE, BEST_FILE):
        return True
    trial = re.fullmatch(r"trial-\w+", path.name) is not None
    return path.is_dir() and (path.name == RAY_DIR or trial)


def prepare(out: Path, settings: dict[str, Any], force: bool) -> tuple[dict[str, Any], How]:
    """The state to start from and how: a new tune, a restore of an interrupted one, or a finished
    one. ``force`` first deletes what an earlier tune wrote in ``out`` (and nothing else)."""
    file = out / TUNE_FILE
    if force and out.is_dir():
        for path in out.iterdir():
            if _written_by_tune(path):
                shutil.rmtree(path) if path.is_dir() else path.unlink()
    if file.is_file():
        state = load_state(out)
        differ = [k for k in SETTINGS if state.get(k) != settings[k]]
        if differ:
            shown = ", ".join(f"{k} {state.get(k)!r} (now {settings[k]!r})" for k in differ[:3])
            raise HelmsmanError(
                f"{str(out)!r} holds a tune with other settings ({shown}); "
                "choose another --out, or pass --force to replace it."
            )
        if state.get("finished"):
            return state, "finished"
        from ray import tune as ray_tune

        if not ray_tune.Tuner.can_restore(str(out / RAY_DIR)):
            raise HelmsmanError(
                f"the interrupted tune in {str(out)!r} cannot be resumed (its Ray "
                f"Tune state in {out / RAY_DIR} is missing); pass --force to start "
                "it afresh."
            )
        return state, "restore"
    held = [p for p in out.iterdir() if p.name != ".lock"] if out.is_dir() else []
    if out.exists() and (not out.is_dir() or (held and not force)):
        raise HelmsmanError(f"{str(out)!r} exists and holds no tune; choose another --out.")
    out.mkdir(parents=True, exist_ok=True)
    state = {**settings, "finished": False, "best": None, "trials": {}}
    save_state(out, state)
    return state, "new"


def ranked(state: dict[str, Any]) -> list[dict[str, Any]]:
    """The trials best first: complete ones by their final value (what TPE was told), then those
    ASHA stopped (the furthest first), then the rest."""
    sign = 1.0 if state["mode"] == "max" else -1.0

    def key(e: dict[str, Any]) -> tuple:
        if e["status"] == "complete":
            return (0, -sign * e["last"], e["run_dir"])
        if e["status"] == "stopped":
            return (1, -e["step"], -sign * e["last"], e["run_dir"])
        return (2, 0, e["run_dir"])

    return sorted(state["trials"].values(), key=key)


def _finish(out: Path, spec: Any, state: dict[str, Any], ran: bool, echo: Callable[[str], None],
            notes: list[str] | None = None) -> TuneResult:
    """Pick the best complete trial, write best.toml, print the table of the top trials."""
    order = ranked(state)
    best = order[0] if order and order[0]["status"] == "complete" else None
    state["best"] = best["run_dir"] if best else None
    save_state(out, state)
    metric = state["metric"]
    rows = [
        [
            e["run_dir"],
            e["status"],
            e["step"],
            e["last"],
            e["best"],
            " ".join(f"{k}={_short(v)}" for k, v in e["params"].items()),
        ]
        for e in order[:5]
    ]
    header = ["trial", "status", "step", f"final {metric}", f"best {metric}", "settings"]
    table = markdown_table(header, rows) if rows else ""
    if table:
        echo(table)
    counts = {s: sum(e["status"] == s for e in order) for s in (*ENDED, "interrupted")}
    echo(
        ", ".join(f"{n} {s}" for s, n in counts.items() if n)
        + f" of {state['num_trials']} trials in {out}."
    )
    if best is not None:
        cfg = spec.config_from_run(out / best["run_dir"])
        file = write_best(out / BEST_FILE, spec, cfg, state, best)
        so_far = "" if state.get("finished") else " so far"
        echo(
            f"Best{so_far}: {best['run_dir']} ({metric} {best['last']:.4g}); its settings are in "
            f"{file}: helmsman train {spec.name} --config {file}"
        )
    return TuneResult(
        out, state["trials"], state["best"], bool(state.get("finished")), table, ran, notes or []
    )


def _short(value: Any) -> str:
    """A parameter for the table: floats to 4 significant digits (tune.json keeps them whole)."""
    if isinstance(value, float):
        return f"{value:.4g}"
    return format_value(tuple(value) if isinstance(value, list) else value)


# -- best.toml -------------------------------------------------------------------------------------
ENV_FIELDS = ("env", "env_kwargs", "env_factory", "env_spec", "action_filter")


def write_best(
    path: Path, spec: Any, cfg: Any, state: dict[str, Any], best: dict[str, Any]
) -> Path:
    """Write ``cfg``'s env and algorithm fields as a preset file that ``helmsman train --config``
    reads, then read it back through that loader and check it gives the same values."""
    from helmsman.training.checkpoints import atomic_write
    from helmsman.training.config import RunSettings

    run_fields = {f.name for f in fields(RunSettings)}
    plain = spec.make_config(cfg.env, "auto")
    values = asdict(cfg)
    chosen = {k: values[k] for k in ENV_FIELDS if k == "env" or values[k] != getattr(plain, k)}
    chosen.update({k: v for k, v in values.items() if k not in run_fields})
    lines = [
        f"# helmsman tune {spec.name} on {cfg.env}: the best of {len(state['trials'])} "
        f"trials, {best['run_dir']} "
        f"({state['metric']} {best['last']:.6g} at step {best['step']:,}).",
        f"# helmsman train {spec.name} --config {path}",
        f'algo = "{spec.name}"',
    ]
    if state["preset"] != "auto":
        lines.append(f"preset = {_toml(state['preset'] or 'none')}")
    for key, value in chosen.items():
        if value is None:
            if getattr(plain, key) is not None:
                raise HelmsmanError(
                    f"{key} = None cannot be written to TOML over its preset value; set it by hand."
                )
            lines.append(f"# {key} = none (its default)")
        else:
            lines.append(f"{key} = {_toml(value)}")
    atomic_write(path, "\n".join(lines) + "\n")
    again = read_preset(path, spec)
    wrong = [k for k in chosen if getattr(again, k) != getattr(cfg, k)]
    if wrong:  # pragma: no cover - a bug in _toml, not a user error
        raise HelmsmanError(
            f"{path} does not read back as the best trial's config ({', '.join(wrong)})."
        )
    return path


def read_preset(path: Path, spec: Any) -> Any:
    """The config that ``helmsman train ALGO --config PATH`` starts from (no flags given)."""
    from helmsman.training.config import read_config_file

    values = read_config_file(str(path))
    values.pop("algo", None)
    values = {
        k.replace("-", "_"): tuple(v) if isinstance(v, list) else v for k, v in values.items()
    }
    return spec.make_config(values.pop("env", None), values.pop("preset", "auto"), **values)


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isfinite(value):
            return repr(value)
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, str):
        return json.dumps(value)  # JSON's escapes are TOML basic-string escapes
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    raise HelmsmanError(f"cannot write {value!r} to TOML.")


__all__ = [
    "DEFAULT_SPACES",
    "Choice",
    "Dimension",
    "IntRange",
    "TunePlan",
    "TuneReport",
    "TuneResult",
    "TuneSettings",
    "Uniform",
    "parse_dimension",
    "plan_tune",
    "search_space",
    "tune",
    "tune_space",
    "write_best",
]
