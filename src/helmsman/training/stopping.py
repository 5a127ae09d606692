"""Stop rules: callbacks that end a run on its evaluations (``--stop-return``, ``--stop-success``,
``--stop-no-improvement``; :class:`StopOnReturn`, :class:`StopOnSuccess`,
:class:`StopOnNoImprovement` in the API).

A rule is a :class:`~helmsman.training.lifecycle.Callback` whose ``on_evaluation`` returns True
when the run should stop: the session then writes ``last.pt``, records the rule's ``reason`` in
``config.json`` (``"stopped"``) and in the result, and the run can be resumed like one stopped by
Ctrl-C. The CLI's flags are config fields (stored in ``config.json``, changed on a resume with
the same flags, ``none`` or ``0`` to drop one); the session makes their rules
(:func:`rules_from_config`) after the user's callbacks.

A rule is judged only on the evaluations of the session it runs in, never on a stored one: a
resumed run that had stopped by a rule trains on to its next evaluation and stops there only if
the condition still holds (the return is still past the threshold, or the best is still as old).
:class:`StopOnNoImprovement` counts from the run's best evaluation, the one ``best.pt`` holds,
whose step the checkpoint keeps (``best_step``), so its count goes on across resumes. A rule on a
metric the env does not report (a success rate without ``info["is_success"]``) is refused when the
session begins, before a file is written (:meth:`StopRule.start`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from helmsman.errors import HelmsmanError


@dataclass(frozen=True)
class RunProgress:
    """What a rule starts from: the run's step, its best evaluation so far (``-inf`` and the
    current step before the first) and the evaluation env, to probe what it reports."""

    step: int
    best_return: float
    best_step: int
    env_id: str
    eval_env: Any


class StopRule:
    """A callback judged on evaluations; ``reason`` says why it stopped the run (None until it
    does). ``source`` names it in messages: the flag it came from, else the class."""

    flag: ClassVar[str] = ""

    def __init__(self, value: float, source: str | None = None) -> None:
        self.value = value
        self.source = source or f"{type(self).__name__}({value:g})"
        self.reason: str | None = None

    def start(self, run: RunProgress) -> None:
        """Called as the session begins (after a resume's restore); may refuse the run."""

    def on_evaluation(self, step: int, result: dict[str, Any]) -> bool:
        raise NotImplementedError


class StopOnReturn(StopRule):
    """Stop once an evaluation's mean return reaches ``threshold`` (SB3's
    ``StopTrainingOnRewardThreshold``)."""

    flag = "--stop-return"

    def __init__(self, threshold: float, source: str | None = None) -> None:
        super().__init__(float(threshold), source)

    def on_evaluation(self, step: int, result: dict[str, Any]) -> bool:
        value = float(result["mean_return"])
        if value >= self.value:
            self.reason = f"eval/return {value:.4g} reached {self.source}"
            return True
        return False


class StopOnSuccess(StopRule):
    """Stop once an evaluation's success rate (the share of episodes whose last step reported
    ``info["is_success"]``) reaches ``rate`` in ``(0, 1]``; refused on an env that does not
    report ``is_success``."""

    flag = "--stop-success"

    def __init__(self, rate: float, source: str | None = None) -> None:
        if not 0.0 < rate <= 1.0:
            raise HelmsmanError(f"StopOnSuccess takes a success rate in (0, 1], got {rate}.")
        super().__init__(float(rate), source)

    def start(self, run: RunProgress) -> None:
        if not reports_success(run.eval_env):
            raise HelmsmanError(
                f"{self.source} judges evaluations by info['is_success'], which {run.env_id} does "
                "not report; drop it, or stop on the return (--stop-return, StopOnReturn)."
            )

    def on_evaluation(self, step: int, result: dict[str, Any]) -> bool:
        if "success_rate" not in result:  # an env that reported it on the probe, not in episodes
            raise HelmsmanError(
                f"{self.source}: the evaluation at step {step:,} has no success rate (not every "
                "episode reported info['is_success']); stop on the return instead."
            )
        value = float(result["success_rate"])
        if value >= self.value:
            self.reason = f"eval/success_rate {value:.3g} reached {self.source}"
            return True
        return False


class StopOnNoImprovement(StopRule):
    """Stop at an evaluation when the best evaluation return (the one ``best.pt`` keeps) is
    ``patience`` env steps old or older (SB3's ``StopTrainingOnNoModelImprovement``, counted in env
    steps); the count goes on from the run's stored best across resumes."""

    flag = "--stop-no-improvement"

    def __init__(self, patience: int, source: str | None = None) -> None:
        if patience < 1:
            raise HelmsmanError(
                f"StopOnNoImprovement takes a patience of at least 1 env step, got {patience}."
            )
        super().__init__(int(patience), source or f"StopOnNoImprovement({int(patience)})")
        self.best, self.best_step = -math.inf, 0

    def start(self, run: RunProgress) -> None:
        self.best, self.best_step = run.best_return, run.best_step

    def on_evaluation(self, step: int, result: dict[str, Any]) -> bool:
        value = float(result["mean_return"])
        if value > self.best:
            self.best, self.best_step = value, step
            return False
        if step - self.best_step >= self.value:
            self.reason = (
                f"eval/return has not improved on {self.best:.4g} (step {self.best_step:,}) for "
                f"{step - self.best_step:,} steps ({self.source})"
            )
            return True
        return False


def reports_success(env: Any) -> bool:
    """Whether ``env`` reports ``info["is_success"]``: one step from a seeded reset, with the
    middle of the action bounds (no random draw; every evaluation reseeds the env afterwards)."""
    env.reset(seed=0)
    space = env.action_space
    middle = ((space.low.astype(np.float64) + space.high.astype(np.float64)) / 2.0)
    _, _, _, _, info = env.step(middle.astype(space.dtype))
    return "is_success" in info


def rules_from_config(cfg: Any) -> list[StopRule]:
    """The stop rules a config's ``stop_return``, ``stop_success`` and ``stop_no_improvement``
    ask for (none when unset)."""
    rules: list[StopRule] = []
    if cfg.stop_return is not None:
        rules.append(StopOnReturn(cfg.stop_return, f"--stop-return {cfg.stop_return:g}"))
    if cfg.stop_success is not None:
        rules.append(StopOnSuccess(cfg.stop_success, f"--stop-success {cfg.stop_success:g}"))
    if cfg.stop_no_improvement:
        rules.append(StopOnNoImprovement(
            cfg.stop_no_improvement, f"--stop-no-improvement {cfg.stop_no_improvement}"
        ))
    return rules


__all__ = ["RunProgress", "StopOnNoImprovement", "StopOnReturn", "StopOnSuccess", "StopRule"]
