"""One run lifecycle for every training loop: what a run does besides collecting and updating.

A :class:`Session` owns the run folder and its config, the device, torch threads and the seed,
the evaluation env, the metrics logger and the trackers (:mod:`helmsman.training.trackers`), the
progress bar, Ctrl-C and SIGTERM, the shared part of every checkpoint (networks, optimizers, metric
sums, RNG states, counters) and its resume, the evaluation that keeps ``best.pt``, the NaN checks,
and the log/evaluate/checkpoint schedule. A loop (:mod:`helmsman.training.offpolicy`,
:mod:`helmsman.training.onpolicy`)
adds only its own state (buffer, envs)::

    with Session(cfg, name, resume, stop_at) as session:
        obs_dim, action_dim, low, high = session.open_env()
        algo = build(...); session.attach(algo.agent, algo.optimizers, algo.policy)
        ckpt = session.restore()            # None for a fresh run
        session.begin()
        while session.running():
            ... collect, update ...
            session.periodic(snapshot)      # log, evaluate, checkpoint when due (else show)
        session.finish(snapshot)            # the last checkpoint
    return session.result()
"""

from __future__ import annotations

import math
import signal
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol, cast

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import load_checkpoint, save_checkpoint
from helmsman.training.envs import EnvRef, check_box_env
from helmsman.training.evaluation import Policy, evaluate_policy
from helmsman.training.history import history, history_path, rotate
from helmsman.training.memory import keep_freed_memory
from helmsman.training.metrics import Accumulator, MetricsLogger, eval_metrics, non_finite
from helmsman.training.multi_input import record_layout
from helmsman.training.pixels import check_image_sizes, has_images
from helmsman.training.runs import (
    EVAL_SEED_OFFSET,
    RunDir,
    RunLock,
    default_run_dir,
    read_origin,
    read_stop,
    record_stop,
    refuse_overwrite,
    remove_orphans,
    write_config,
)
from helmsman.training.stopping import RunProgress, StopRule, rules_from_config
from helmsman.training.threads import ThreadChoice, torch_threads
from helmsman.training.trackers import Outcome, make_trackers
from helmsman.training.video import TrainingVideo, video_dir

Snapshot = Callable[[], tuple[dict[str, Any], dict[str, Any]]]
"""``() -> (checkpoint entries, loop entries)``: a loop's own part of a checkpoint."""


class Callback(Protocol):
    """Hooks into a training run (``helmsman.train(..., callbacks=[...])``); every method is
    optional. A hook that returns ``True`` stops the run at the next safe point, as a Ctrl-C does:
    a checkpoint is written, the result says ``interrupted`` and the run can be resumed.

    - ``on_log(step, metrics)``: every row of metrics as it is logged (``train/*`` every
      ``log_every`` steps, ``rollout/*`` per episode, ``eval/*`` per evaluation), the same names
      and values as ``metrics.csv``: the place for custom metrics, trackers and early stopping;
    - ``on_evaluation(step, result)``: each evaluation's full result (returns, smoothness);
      the stop rules (:mod:`helmsman.training.stopping`) are callbacks of this hook;
    - ``on_checkpoint(step, path)``: after ``last.pt`` was written;
    - ``on_video(step, recording)``: after ``--video-every`` recorded an evaluation episode
      (:class:`~helmsman.training.video.Recording`: its path, return and frames);
    - ``on_step(step, transitions)``: after every env step of the ``N`` envs (``step`` counts env
      steps, ``N`` per call), with its :class:`~helmsman.training.collector.Transitions`:
      ``reward``, ``terminated``, ``truncated`` (numpy ``[N]``), ``ended`` (indices of the envs
      whose episode ended), ``obs`` and ``next_obs`` (the true next observations) as the loop holds
      them (off-policy: raw numpy; on-policy: normalized tensors). The place for a curriculum or
      a logger of per-step values;
    - ``on_rollout_end(step, stats)``: after each collection, before the updates learn from it:
      on-policy, each rollout of ``n_steps * N`` transitions (and the shorter last one);
      off-policy, each env step of the ``N`` envs, as SB3 calls it with ``train_freq=1``. ``stats``
      holds floats:
      ``rollout/transitions``, ``rollout/episodes`` (episodes that ended in it) and
      ``rollout/reward_mean`` (the rewards the learner sees: scaled under ``--norm-reward``), and
      on-policy ``rollout/value_mean``, ``rollout/advantage_mean``, ``rollout/return_mean``.

    ``on_step`` and ``on_rollout_end`` cost nothing when no callback has them: the session looks
    for them once, as it begins.
    """

    def on_log(self, step: int, metrics: dict[str, float]) -> bool | None: ...

    def on_evaluation(self, step: int, result: dict[str, Any]) -> bool | None: ...

    def on_checkpoint(self, step: int, path: Path) -> bool | None: ...

    def on_step(self, step: int, transitions: Any) -> bool | None: ...

    def on_rollout_end(self, step: int, stats: dict[str, float]) -> bool | None: ...

    def on_video(self, step: int, recording: Any) -> bool | None: ...


@dataclass
class TrainResult:
    """What a training run returns."""

    run_dir: Path
    policy: Any
    step: int
    interrupted: bool
    last_eval: dict[str, Any] | None = field(default=None)
    stopped_by: str | None = None
    """The callback hook that stopped the run early (``"EarlyStop.on_evaluation"``), if one did."""
    stop_reason: str | None = None
    """Why a callback stopped the run: a stop rule's sentence, else which hook returned True."""


class Session:
    """The lifecycle of one training session of a run (see the module docstring)."""

    def __init__(self, cfg: Any, name: str, resume: bool = False, stop_at: int | None = None,
                 env_snapshot: bool = True, callbacks: Sequence[Any] = (),
                 origin: dict[str, Any] | None = None) -> None:
        self.name, self.label = name, cfg.label
        self.cfg = replace(cfg, run_dir=default_run_dir(cfg.run_dir, cfg.env, name, cfg.seed))
        self.resuming = resume
        self.env_snapshot = env_snapshot
        """Whether a resume may unpickle the env snapshot of ``last.pt`` (else: fresh episodes)."""
        self.run = RunDir(self.cfg.run_dir)
        self.end = cfg.steps if stop_at is None else min(cfg.steps, stop_at)
        self.recent_return: float | None  # the last episode's return (None before the first)
        self.step, self.episodes, self.best_return, self.recent_return = 0, 0, -math.inf, None
        self.marks = {"log": 0, "eval": 0, "checkpoint": 0, "history": 0}  # each one's last step
        self.best_step = 0
        """The step of the best evaluation (``best.pt``): where ``--stop-no-improvement`` counts
        from."""
        self.acc = Accumulator()
        self.last_eval: dict[str, Any] | None = None
        self.interrupted = False
        self._stack = ExitStack()
        self._logger: MetricsLogger | None = None
        self._progress: Progress | None = None
        self._signals: StopOnSignal | None = None
        self._trackers: list[Any] = []
        self._begun = False
        self._cleared = False
        """Whether a fresh session that failed before its first checkpoint removed its files."""
        self.callbacks = [*callbacks, *rules_from_config(self.cfg)]
        self.step_hooks: list[tuple[Any, Callable[..., Any]]] = []
        """The callbacks' ``on_step`` and ``on_rollout_end`` (found as the session begins)."""
        self.rollout_hooks: list[tuple[Any, Callable[..., Any]]] = []
        self.origin = origin
        """Where the config came from (preset, config file), for ``config.json``."""
        self.stopped_by: str | None = None
        """The callback that stopped the run, if one did."""
        self.stop_reason: str | None = None
        self._video: TrainingVideo | None = None

    # -- setup ----------------------------------------------------------------------------------
    def __enter__(self) -> Session:
        try:
            self.device = resolve_device(self.cfg.device)
            # a missing package: refused before any file is written
            self._trackers = make_trackers(self.cfg.track)
            if self.resuming and not self.run.path.is_dir():
                raise HelmsmanError(
                    f"run folder {str(self.run.path)!r} does not exist; pass the --run-dir of a "
                    "training run."
                )
            lock = RunLock(self.run).acquire()
            # a session that fails before it starts leaves no half-made folder behind
            self._stack.callback(lambda: lock.release(remove_if_empty=self._removable()))
            # ... nor does one that fails before its first checkpoint (see _clear_failed_start)
            self._stack.push(self._clear_failed_start)
            if not self.resuming:
                refuse_overwrite(self.run)
            remove_orphans(self.run)
            for warning in self.cfg.warnings():
                print(f"warning: {warning}", file=sys.stderr)
            self.threads = ThreadChoice(self.cfg)
            self._stack.enter_context(torch_threads(self.threads.start()))
            torch.manual_seed(self.cfg.seed)
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stack.__exit__(*exc)  # the trackers learn whether the session raised
        problem = env_failure(exc[1])
        if problem is not None:  # the env's own code failed: one sentence, the files settled
            raise HelmsmanError(self._env_failure_message(*problem)) from None

    def _env_failure_message(self, where: str, exc: BaseException) -> str:
        error = f"{type(exc).__name__}: {_first_line(exc)}"
        if where == "snapshot":
            return (
                f"the env snapshot in {self.run.last} cannot be restored ({error}); resume with "
                f"'helmsman train --resume {self.run.path} --no-env-snapshot' to start fresh "
                "episodes."
            )
        if self._cleared or not self.run.last.exists():
            fix = "run the same command again"
        else:
            fix = f"resume with 'helmsman train --resume {self.run.path}'"
        return f"the env {self.cfg.env}'s {where} raised {error}; fix the environment, then {fix}."

    def open_env(self) -> tuple[int, int, np.ndarray, np.ndarray]:
        """Make (and check) the evaluation env; returns ``(obs_dim, action_dim, low, high)``."""
        self.eval_env = EnvRef.of(self.cfg).make()
        self._stack.callback(self.eval_env.close)
        obs_dim, action_dim, low, high = check_box_env(self.eval_env, self.name)
        # A Dict with image keys: its layout, recorded (config.json) for load and export
        self.cfg = record_layout(self.cfg, self.eval_env, self.resuming)
        if getattr(self.cfg, "augment", "none") != "none" and not has_images(self.cfg):
            raise HelmsmanError(f"--augment shifts image observations, and {self.cfg.env} has "
                                "none; add --pixels or drop --augment.")
        if has_images(self.cfg):
            check_image_sizes(self.cfg)
            keep_freed_memory()  # frame batches of tens of MB: reuse their pages
        space = cast(gym.spaces.Box, self.eval_env.observation_space)  # check_box_env's
        self.spaces = {
            "action_low": torch.as_tensor(low),
            "action_high": torch.as_tensor(high),
            "obs_low": torch.as_tensor(space.low.astype(np.float64)),
            "obs_high": torch.as_tensor(space.high.astype(np.float64)),
        }
        self.dims = (obs_dim, action_dim)
        if self.cfg.video_every:  # refused here, before any file is written, when it cannot work
            self._video = TrainingVideo(EnvRef.of(self.cfg), self.cfg.video_every,
                                        self.cfg.seed + EVAL_SEED_OFFSET, video_dir(self.run.path),
                                        self.cfg.env)
            self._stack.callback(self._video.close)
        return obs_dim, action_dim, low, high

    def on_exit(self, close: Callable[[], Any]) -> None:
        """Call ``close`` when the session ends (envs, files)."""
        self._stack.callback(close)

    def attach(self, agent: nn.Module, optimizers: Any, policy: nn.Module) -> None:
        """The networks (all checkpointed), their optimizers and the policy that is evaluated and
        saved."""
        self.agent, self.optimizers, self.policy = agent, optimizers, policy

    def restore(self) -> dict | None:
        """On resume, load ``last.pt`` into the attached parts and the counters and return it (for
        the loop's own entries); ``None`` for a fresh run."""
        if not self.resuming:
            return None
        ckpt = load_checkpoint(self.run.last, algo=self.name, env_id=self.cfg.env)
        self._check_horizon(ckpt)
        self.agent.load_state_dict(ckpt["agent"])
        self.optimizers.load_state_dict(ckpt["optimizers"])
        self.acc.load_state_dict(ckpt["accumulator"], self.device)
        set_rng_state(ckpt["rng"])
        loop = ckpt["loop"]
        self.step, self.episodes = loop["step"], loop["episodes"]
        self.best_return, self.recent_return = loop["best_return"], loop["recent_return"]
        # Older off-policy checkpoints kept no marks: each was last done at or before this step.
        self.marks = {k: self.step for k in self.marks} | dict(loop.get("marks", {}))
        self.best_step = int(loop.get("best_step", self.step))  # older checkpoints kept none
        for note in self.cfg.extension_notes(
            int(ckpt["config"].get("steps", self.cfg.steps)), self.step
        ):
            print(f"note: {note}", file=sys.stderr)
        return ckpt

    def _check_horizon(self, ckpt: dict) -> None:
        """Refuse a resume whose ``steps`` ends before the step the run reached (before
        ``config.json`` is rewritten)."""
        reached, own = ckpt["loop"]["step"], ckpt["config"].get("steps")
        if self.cfg.steps < reached:
            keep = f" (or leave it out to keep {own:,})" if isinstance(own, int) else ""
            raise HelmsmanError(
                f"{self.run.path} already reached step {reached:,}, past steps={self.cfg.steps:,}; "
                f"give --steps {reached:,} or more{keep}."
            )

    def begin(self) -> None:
        """Start the trackers, write the config (a resume may have extended the steps), open the
        logger and the progress bar, and take over Ctrl-C and SIGTERM."""
        self._start_rules()  # a rule the env cannot serve is refused before any file is written
        for tracker in self._trackers:  # first: one that cannot start leaves no run files behind
            tracker.start(self.run, self.name, asdict(self.cfg), self.resuming)
            self._stack.push(lambda kind, *_, tracker=tracker: tracker.close(self._outcome(kind)))
            self.callbacks.append(tracker)
        self._begun = True
        self.run.create()
        if self.origin is None and self.resuming:  # a resume keeps what the run was started from
            self.origin = read_origin(self.run)
        if self.resuming:
            self._note_stop()
        write_config(self.run, self.name, self.cfg, self.origin)
        self._logger = MetricsLogger(
            self.run, self.step if self.resuming else None, self.cfg.tensorboard
        )
        self._stack.callback(self._logger.close)
        self._progress = Progress(
            self.cfg.steps, self.step, self.cfg.progress, f"{self.label} {self.cfg.env}"
        )
        self._stack.callback(self._progress.close)
        self._signals = self._stack.enter_context(StopOnSignal())
        self._t_start, self._step_start = time.perf_counter(), self.step
        self._shown = self._t_start
        self.step_hooks = self._hooks("on_step")  # looked for once: none, no per-step cost
        self.rollout_hooks = self._hooks("on_rollout_end")

    # -- the loop's calls -----------------------------------------------------------------------
    def running(self) -> bool:
        """Whether to take another step: not at the session's end, no stop requested."""
        if self.stopped_by is not None or (self._signals is not None and self._signals.requested):
            self.interrupted = True
            return False
        return self.step < self.end

    def episode_done(self, ep_return: float, ep_length: int) -> None:
        self.episodes += 1
        self.recent_return = float(ep_return)
        self._log({"rollout/ep_return": ep_return, "rollout/ep_length": ep_length})

    def periodic(self, snapshot: Snapshot) -> None:
        """Log, evaluate and checkpoint when due (and log and evaluate at the run's last step)."""
        final = self.step >= self.cfg.steps
        log, evaluate = self._due("log") or final, self._due("eval") or final
        save = self._due("checkpoint") and self.step < self.end
        history = self._due("history")
        if history and not self.cfg.keep_checkpoints:  # no files, but the cadence goes on
            self.marks["history"], history = self.step, False
        if not (log or evaluate or save or history):
            self.show()
            return
        self._check_parameters()
        if log:
            self.marks["log"] = self.step
            means = self.acc.means()
            bad = non_finite(means)
            if bad:
                raise self._diverged(f"its {', '.join(bad)} became NaN or inf")
            sps = self._sps()
            self._log({**means, "time/sps": sps, "time/threads": self.threads.adjust()})
        if evaluate:
            self.evaluate()
        self.show(now=True)
        if history:  # before last.pt of the same step: see helmsman.training.history
            self.save_history()
        if save:
            self.checkpoint(*snapshot())

    def show(self, now: bool = False) -> None:
        """Move the progress bar to this step: cheap enough for every env step, as it moves at most
        every :attr:`Progress.INTERVAL` seconds (``now``: at once)."""
        t = time.perf_counter()
        if now or t - self._shown >= Progress.INTERVAL:
            self._shown = t
            evaluated = None if self.last_eval is None else self.last_eval["mean_return"]
            assert self._progress is not None, "begin() makes the progress bar"
            self._progress.update(self.step, self._sps(), self.recent_return, evaluated)

    def evaluate(self) -> dict[str, Any]:
        """A deterministic evaluation, logged; ``best.pt`` keeps the policy when it beats the
        best."""
        previous, self.marks["eval"] = self.marks["eval"], self.step
        self.policy.eval()
        result = evaluate_policy(
            cast(Policy, self.policy), self.eval_env, self.cfg.eval_episodes,
            self.cfg.seed + EVAL_SEED_OFFSET
        )
        self._record_video(previous)
        self.policy.train()
        self._log(eval_metrics(result))
        if result["mean_return"] > self.best_return:
            self.best_return, self.best_step = result["mean_return"], self.step
            self._save(
                self.run.best,
                {**self.policy_payload(), "step": self.step, "eval_return": self.best_return},
            )
        self.last_eval = result
        self._hook("on_evaluation", self.step, result)
        return result

    def _record_video(self, previous: int) -> None:
        """``--video-every``: record this evaluation's first episode when a multiple of it was
        passed since the evaluation at ``previous`` (to RUN/videos, TensorBoard and the trackers,
        which get :meth:`Callback.on_video <Callback>`)."""
        if self._video is None or not self._video.due(previous, self.step):
            return
        recording = self._video.record(self.step, cast(Any, self.policy))
        assert self._logger is not None  # open from begin() on
        self._logger.video(recording)
        self._hook("on_video", self.step, recording)

    def checkpoint(self, entries: dict[str, Any], loop: dict[str, Any]) -> None:
        """Write ``last.pt``: the shared state, the loop's ``entries`` and its ``loop`` counters."""
        self.marks["checkpoint"] = self.step
        self._save(
            self.run.last,
            {
                **self.policy_payload(),
                "agent": self.agent.state_dict(),
                "optimizers": self.optimizers.state_dict(),
                "accumulator": self.acc.state_dict(),
                "rng": rng_state(),
                **entries,
                "loop": {
                    "step": self.step,
                    "episodes": self.episodes,
                    "best_return": self.best_return,
                    "recent_return": self.recent_return,
                    "best_step": self.best_step,
                    "marks": dict(self.marks),
                    **loop,
                },
            },
        )
        self._hook("on_checkpoint", self.step, self.run.last)

    def broken_env(self, problem: str, snapshot: Snapshot) -> HelmsmanError:
        """Checkpoint the last good state (``snapshot`` without the broken env) and say what
        broke."""
        self.checkpoint(*snapshot())
        return HelmsmanError(
            f"{problem} in {self.cfg.env}; stopped after writing a checkpoint of the last good "
            f"state to {self.run.last} (fix the environment, then resume)."
        )

    def finish(self, snapshot: Snapshot) -> None:
        """The checkpoint at the end of the session (the run's end, ``stop_at`` or a stop
        request); a run a callback stopped says why in ``config.json`` (``"stopped"``)."""
        self.checkpoint(*snapshot())
        if self.stopped_by is not None:
            record_stop(self.run, {"step": self.step, "by": self.stopped_by,
                                   "reason": self.stop_reason})

    def result(self) -> TrainResult:
        return TrainResult(self.run.path, self.policy.eval(), self.step,
                           self.interrupted or self.step < self.cfg.steps, self.last_eval,
                           self.stopped_by, self.stop_reason)

    def save_history(self) -> None:
        """Write this step's policy to the checkpoint history and keep its
        ``keep_checkpoints`` newest files (:mod:`helmsman.training.history`)."""
        self.marks["history"] = self.step
        self._save(history_path(self.run, self.step), {**self.policy_payload(), "step": self.step})
        rotate(self.run, self.cfg.keep_checkpoints)

    def step_end(self, transitions: Any) -> None:
        """The callbacks' ``on_step`` (the loop calls it only when :attr:`step_hooks` is not
        empty)."""
        for callback, hook in self.step_hooks:
            self._stop_if(callback, "on_step", hook(self.step, transitions))

    def rollout_end(self, stats: dict[str, float]) -> None:
        """The callbacks' ``on_rollout_end`` (the loop calls it only when :attr:`rollout_hooks`
        is not empty)."""
        for callback, hook in self.rollout_hooks:
            self._stop_if(callback, "on_rollout_end", hook(self.step, stats))

    def policy_payload(self) -> dict[str, Any]:
        """What a checkpoint needs to rebuild the policy without an env: config, sizes, bounds,
        weights."""
        obs_dim, action_dim = self.dims
        return {
            "algo": self.name,
            "env_id": self.cfg.env,
            "config": asdict(self.cfg),
            "obs_dim": obs_dim,
            "action_dim": action_dim,
            **self.spaces,
            "actor": self.policy.state_dict(),
        }

    # -- internals ------------------------------------------------------------------------------
    def _fresh_without_checkpoint(self) -> bool:
        """Whether this is a fresh session that has not written ``last.pt`` (nothing to resume)."""
        return not self.resuming and not self.run.last.exists()

    def _removable(self) -> bool:
        """Whether the lock may remove the run folder it created (when nothing else is in it)."""
        return not self._begun or self._cleared

    def _clear_failed_start(self, kind: type[BaseException] | None, *_: Any) -> bool:
        """A fresh session that raised before its first checkpoint leaves nothing to resume: its
        files (config, metrics, TensorBoard events, a best.pt) go, as a failed sweep seed's do,
        so that the same command can start again. (Runs after the logger closed, before the lock
        is released; returns False: the error goes on.)"""
        if kind is None or not self._begun or not self._fresh_without_checkpoint():
            return False
        import shutil

        shutil.rmtree(self.run.tb, ignore_errors=True)
        shutil.rmtree(video_dir(self.run.path), ignore_errors=True)
        for path in (self.run.config, self.run.metrics, self.run.best, *history(self.run).values()):
            path.unlink(missing_ok=True)  # trackers' runs stay
        self._cleared = True
        return False

    def _log(self, metrics: dict[str, float]) -> None:
        assert self._logger is not None, "begin() makes the metrics logger"
        self._logger.log(self.step, metrics)
        self._hook("on_log", self.step, {k: float(v) for k, v in metrics.items()})

    def _hook(self, name: str, *args: Any) -> None:
        for callback, hook in self._hooks(name):
            self._stop_if(callback, name, hook(*args))

    def _hooks(self, name: str) -> list[tuple[Any, Callable[..., Any]]]:
        """``(callback, its hook called name)`` of the callbacks that have one, in order."""
        found = ((callback, getattr(callback, name, None)) for callback in self.callbacks)
        return [(callback, hook) for callback, hook in found if hook is not None]

    def _stop_if(self, callback: Any, name: str, answer: Any) -> None:
        """A hook's answer: ``True`` stops the run (the first one to ask names the stop)."""
        if answer is True and self.stopped_by is None:
            self.stopped_by = f"{type(callback).__name__}.{name}"
            reason = getattr(callback, "reason", None)
            own = isinstance(reason, str)
            self.stop_reason = reason if own else f"{self.stopped_by} returned True"

    def _start_rules(self) -> None:
        """Start the stop rules from the run's state (its step and best evaluation, restored on a
        resume); each may refuse the env (:meth:`StopRule.start`)."""
        progress = RunProgress(self.step, self.best_return, self.best_step, self.cfg.env,
                               self.eval_env)
        for callback in self.callbacks:
            if isinstance(callback, StopRule):
                callback.start(progress)

    def _note_stop(self) -> None:
        """On a resume of a run a callback had stopped, say so: its rules are judged afresh."""
        stopped = read_stop(self.run)
        if stopped is None:
            return
        why = f"this run had stopped at step {stopped.get('step', 0):,} because " + str(
            stopped.get("reason") or stopped.get("by"))
        if str(stopped.get("by", "")).startswith("StopOn"):
            why += ("; stop rules still on are judged again from its next evaluation (give "
                    "--stop-return none, --stop-success none or --stop-no-improvement 0 to drop "
                    "one)")
        print(f"note: {why}.", file=sys.stderr)

    def _outcome(self, kind: type[BaseException] | None) -> Outcome:
        if kind is None:
            return "finished" if self.step >= self.cfg.steps else "interrupted"
        return "interrupted" if issubclass(kind, KeyboardInterrupt) else "failed"

    def _sps(self) -> float:
        return (self.step - self._step_start) / max(time.perf_counter() - self._t_start, 1e-9)

    def _save(self, path: Path, payload: dict[str, Any]) -> None:
        existed = path.exists()
        try:
            save_checkpoint(path, payload)
        except OSError as exc:
            why = f"could not write the checkpoint {path} ({exc.strerror or exc})"
            fix = "Free disk space or raise the file-size limit (ulimit -f), then"
            if self._fresh_without_checkpoint():  # nothing to resume: the files go (see above)
                raise HelmsmanError(
                    f"{why} before the run's first checkpoint, so nothing of it is kept; {fix} "
                    "run the same command again to start it afresh."
                ) from None
            kept = "the previous one is intact" if existed else "no earlier one exists"
            raise HelmsmanError(
                f"{why}; {kept}. {fix} resume with 'helmsman train --resume {self.run.path}'."
            ) from None

    def _due(self, what: str) -> bool:
        every = {
            "log": self.cfg.log_every,
            "eval": self.cfg.eval_every,
            "checkpoint": self.cfg.checkpoint_every,
            "history": self.cfg.history_every or self.cfg.checkpoint_every,
        }[what]
        return self.step // every > self.marks[what] // every

    def _check_parameters(self) -> None:
        if not all(torch.isfinite(p).all() for p in self.agent.parameters()):
            raise self._diverged("its parameters became NaN or inf")

    def _diverged(self, what: str) -> HelmsmanError:
        kept = (
            f"the last checkpoint ({self.run.last}) is intact"
            if self.run.last.exists()
            else "no checkpoint was written yet"
        )
        return HelmsmanError(
            f"{self.label} diverged by env step {self.step:,} on {self.cfg.env}: {what}; {kept}. "
            "Lower the learning rates (or scale the rewards), then train again."
        )


# -- env failures ---------------------------------------------------------------------------------
def env_failure(exc: BaseException | None) -> tuple[str, BaseException] | None:
    """``(where, exc)`` when ``exc`` was raised by the env's own code: ``"snapshot"`` while an env
    snapshot was unpickled, ``"step"`` or ``"reset"`` inside an env's method of that name (the
    innermost, the user's env under Gymnasium's wrappers); ``None`` for any other exception (a
    :class:`HelmsmanError` already says what to do, and helmsman's own errors keep their
    traceback)."""
    from helmsman.training.envs import restore_env

    if not isinstance(exc, Exception) or isinstance(exc, HelmsmanError):
        return None
    where, tb = None, exc.__traceback__
    while tb is not None:
        code, owner = tb.tb_frame.f_code, tb.tb_frame.f_locals.get("self")
        if code is restore_env.__code__:
            return "snapshot", exc
        if code.co_name in ("step", "reset") and isinstance(owner, gym.Env):
            where = code.co_name
        tb = tb.tb_next
    return None if where is None else (where, exc)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else "(no message)"


# -- interruption ---------------------------------------------------------------------------------
class StopOnSignal:
    """Turns the first Ctrl-C (SIGINT) or SIGTERM into a request to stop at the next safe point.

    The loop polls ``requested`` between steps, writes a checkpoint and returns. A second signal
    acts at once, as usual. SIGTERM is what schedulers, ``timeout``, Docker and Ray send.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = True
        self._restore()

    def _restore(self) -> None:
        for sig, previous in self._previous.items():
            if sig == signal.SIGINT and previous in (None, signal.SIG_DFL):
                previous = signal.default_int_handler  # a second Ctrl-C raises KeyboardInterrupt
            signal.signal(sig, signal.SIG_DFL if previous is None else previous)

    def __enter__(self) -> StopOnSignal:
        try:
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        except ValueError:  # not in the main thread (a Ray worker, say): leave signals alone
            self._previous = {}
        return self

    def __exit__(self, *exc: Any) -> None:
        self._restore()


# -- progress -------------------------------------------------------------------------------------
class Progress:
    """A live one-line bar that fits 80 columns: env steps, steps/s, the last episode's return and
    evaluation, time left (rich). The bar takes the width the text leaves; a long description is
    cut with an ellipsis."""

    INTERVAL = 0.2
    """Seconds between the bar's moves between log rows (it redraws four times a second)."""

    def __init__(
        self, total: int, start: int, enabled: bool, description: str, console: Any = None
    ) -> None:
        self._bar = None
        self.total = total
        if not enabled:
            return
        from rich.progress import BarColumn, TextColumn, TimeRemainingColumn
        from rich.progress import Progress as RichProgress
        from rich.table import Column

        self._bar = RichProgress(
            TextColumn("[bold]{task.description}",
                       table_column=Column(no_wrap=True, overflow="ellipsis", max_width=20)),
            BarColumn(bar_width=None),  # the one column that shrinks to fit
            TextColumn("{task.fields[status]}",
                       table_column=Column(no_wrap=True, min_width=40, justify="right")),
            TimeRemainingColumn(compact=True, elapsed_when_finished=True),
            refresh_per_second=4,
            console=console,
        )
        self._task = self._bar.add_task(
            description, total=total, completed=start, status=self._status(start, 0.0, None, None)
        )
        self._bar.start()

    def update(
        self, step: int, sps: float, recent_return: float | None, eval_return: float | None = None
    ) -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=step,
                             status=self._status(step, sps, recent_return, eval_return))

    def _status(
        self, step: int, sps: float, recent_return: float | None, eval_return: float | None
    ) -> str:
        return (
            f"{step:,}/{self.total:,} {sps:,.0f}/s ret {_short(recent_return)} "
            f"eval {_short(eval_return)}"
        )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def _short(value: float | None) -> str:
    """A return, short: ``-854.3``, ``-1308``, ``12345``; ``-`` before the first."""
    if value is None:
        return "-"
    return f"{value:.1f}" if abs(value) < 1000 else f"{value:.0f}"


# -- devices and RNGs -------------------------------------------------------------------------
def rng_state() -> dict:
    """Torch RNG states (CPU and every CUDA device), for a checkpoint."""
    state: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def resolve_device(name: str) -> torch.device:
    """``'auto'`` (CUDA when available), ``'cpu'``, ``'cuda'`` or ``'cuda:N'``, with clear
    errors."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise HelmsmanError(
            f"unknown device {name!r}; use 'auto', 'cpu', 'cuda' or 'cuda:N'."
        ) from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise HelmsmanError(
            f"device {name!r} was asked for but this torch sees no CUDA GPU; use --device cpu."
        )
    return device
