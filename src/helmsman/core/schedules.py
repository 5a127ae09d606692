"""Schedules: a setting's factor as a pure function of the run's progress, and the learning rates
of an algorithm's optimizers set from it.

A schedule is stateless: its factor depends only on ``remaining = 1 - steps done / total steps``
(Stable-Baselines3's ``progress_remaining``), where the steps are env steps summed over parallel
envs. A resumed run restores its step count, so it continues every schedule exactly where the cut
left it; nothing about a schedule is checkpointed. The factors start at 1 and fall to 0 at the
end of the run:

- ``constant``: 1 throughout (the value is never touched, so a run is bit-identical to one
  without schedules);
- ``linear``: ``remaining`` (PPO's ``--anneal-lr``, CleanRL's and SB3's linear schedule);
- ``cosine``: ``(1 + cos(pi (1 - remaining))) / 2`` (Loshchilov & Hutter 2017, arXiv 1608.03983,
  without restarts), computed as ``sin(pi remaining / 2)^2``, the same number without the
  cancellation of ``1 + cos`` near the end, so a factor taken before the end stays positive.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Literal, cast

if TYPE_CHECKING:
    import torch

Schedule = Literal["constant", "linear", "cosine"]
SCHEDULES: tuple[str, ...] = ("constant", "linear", "cosine")

NAMES: Mapping[str, str] = {
    "lr_schedule": "learning rate",
    "clip_schedule": "clip range",
    "ent_coef_schedule": "entropy coefficient",
}
"""The schedule fields of the configs and what each one scales, for messages."""


def remaining(done: int, total: int) -> float:
    """``1 - done / total``: the share of the run still ahead (1 at the start)."""
    return 1.0 - done / total


def factor(schedule: str, remaining: float) -> float:
    """The factor of ``schedule`` with ``remaining`` of the run ahead (in ``[0, 1]``)."""
    if schedule == "constant":
        return 1.0
    if schedule == "linear":
        return remaining
    if schedule == "cosine":
        return math.sin(0.5 * math.pi * remaining) ** 2
    raise ValueError(f"unknown schedule {schedule!r}; use one of {', '.join(SCHEDULES)}.")


class LearningRates:
    """The learning rates of every param group of ``optimizers`` (a name -> optimizer mapping),
    scaled by ``schedule``'s factor from the rates they were built with.

    Build it right after the optimizers, before a resume loads their state: the base rates are
    the configured ones, never a scheduled value a checkpoint holds. Groups are found by index at
    each :meth:`apply`, since ``load_state_dict`` replaces an optimizer's group dicts.
    """

    def __init__(self, optimizers: Mapping[str, torch.optim.Optimizer] | torch.optim.Optimizer,
                 schedule: str) -> None:
        named = cast(Mapping[str, "torch.optim.Optimizer"], (
            {"model": optimizers} if hasattr(optimizers, "param_groups") else optimizers  # bare
        ))
        self.optimizers, self.schedule = named, schedule
        self.base = {name: [float(g["lr"]) for g in opt.param_groups]
                     for name, opt in named.items()}

    def apply(self, remaining: float) -> None:
        """Set each group's rate to its base rate times the factor (``constant``: untouched)."""
        if self.schedule == "constant":
            return
        scale = factor(self.schedule, remaining)
        for name, opt in self.optimizers.items():
            for group, base in zip(opt.param_groups, self.base[name], strict=True):
                group["lr"] = base * scale


def extension_notes(cfg: Any, old_steps: int, step: int) -> list[str]:
    """What extending a run (resumed at ``step`` of ``old_steps`` to ``cfg.steps``) does to each
    of its schedules that is not constant: each runs over the run's total steps, so it is
    stretched over the new total and its factor jumps at the resume."""
    notes = []
    for name, what in NAMES.items():
        schedule = getattr(cfg, name, "constant")
        if schedule == "constant" or old_steps == cfg.steps:
            continue
        before = factor(schedule, max(0.0, remaining(step, old_steps)))
        after = factor(schedule, max(0.0, remaining(step, cfg.steps)))
        notes.append(
            f"the {what} anneals ({schedule} schedule) over the run's total steps, so a new total "
            f"of {cfg.steps:,} (was {old_steps:,}) moves its factor at step {step:,} from "
            f"{before:.3g} to {after:.3g}; a constant schedule is unaffected."
        )
    return notes
