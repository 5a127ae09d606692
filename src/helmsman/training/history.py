"""A run's checkpoint history: the ``checkpoints/step-NNNNNNNNN.pt`` files, their rotation, names.

With ``--keep-checkpoints N`` (N > 0) a run writes, every ``--history-every`` env steps (0: at every
``--checkpoint-every``), the policy of that step to ``RUN/checkpoints/step-000200000.pt`` and
keeps the ``N`` newest by step. A history file holds what ``best.pt`` holds (the config, the sizes
and spaces, the policy's weights, its ``step``): enough for ``evaluate``, ``export`` and ``enjoy``,
not to resume; the full resumable state stays in ``last.pt`` alone, so that a history is cheap
(no replay buffer, no optimizer state).

A history file is written *before* the ``last.pt`` of the same moment: a crash between the two
leaves a ``last.pt`` of an earlier step, whose resume reaches that step again and rewrites its
file (the same name, so no duplicate; with the envs' snapshot, the same content), and no step of
the history is lost. Files are named by the step with nine digits (more past a billion steps) and
always found again by the integer in their name, so ordering never depends on the padding.

The names that ``helmsman evaluate|export|enjoy --checkpoint`` and ``helmsman.load(checkpoint=)``
take are ``best``, ``last`` and ``step-K`` (``step-200000`` or ``step-000200000``; the ``.pt`` may
be given): :func:`resolve_checkpoint`.
"""

from __future__ import annotations

import re
from pathlib import Path

from helmsman.errors import HelmsmanError
from helmsman.training.runs import RunDir

_NAME = re.compile(r"step-(\d+)(?:\.pt)?")


def history_path(run: RunDir, step: int) -> Path:
    """``RUN/checkpoints/step-000200000.pt`` for ``step`` 200,000."""
    return run.checkpoints / f"step-{step:09d}.pt"


def history(run: RunDir) -> dict[int, Path]:
    """The history files of a run, ``{step: path}`` in increasing step order."""
    if not run.checkpoints.is_dir():
        return {}
    found = {}
    for path in run.checkpoints.glob("step-*.pt"):
        match = _NAME.fullmatch(path.name)
        if match is not None:
            found[int(match.group(1))] = path
    return dict(sorted(found.items()))


def rotate(run: RunDir, keep: int) -> list[Path]:
    """Remove all but the ``keep`` newest history files (by step); returns the removed ones."""
    files = list(history(run).values())
    removed = files[: max(len(files) - keep, 0)]
    for path in removed:
        path.unlink(missing_ok=True)
    return removed


def checkpoint_names(run: RunDir) -> list[str]:
    """The names a run folder's checkpoints go by: ``best``, ``last`` (those that exist) and
    ``step-K`` for each history file."""
    names = [name for name, path in (("best", run.best), ("last", run.last)) if path.is_file()]
    return names + [f"step-{step}" for step in history(run)]


def resolve_checkpoint(run: RunDir, name: str) -> Path:
    """The file of checkpoint ``name`` in a run folder: ``best`` (``last`` when the run has no
    ``best.pt``), ``last`` or ``step-K``; a name that is none of these, or a step the history does
    not hold, is refused in one sentence that lists the names the run has."""
    if name == "best":
        return run.best if run.best.exists() else run.last
    if name == "last":
        return run.last
    have = checkpoint_names(run)
    listed = ", ".join(have) if have else "none yet"
    step = history_step(name, f" (run folder {str(run.path)!r} has {listed})")
    path = history(run).get(step)
    if path is None:
        raise HelmsmanError(
            f"run folder {str(run.path)!r} has no checkpoint of step {step:,}; it has {listed} "
            "(a history of step-K checkpoints is kept with --keep-checkpoints N)."
        )
    return path


def history_step(name: str, listing: str = "") -> int:
    """The step a ``step-K`` name gives; any other name but ``best`` and ``last`` is refused."""
    match = _NAME.fullmatch(name)
    if match is None:
        raise HelmsmanError(
            f"unknown checkpoint {name!r}; choose 'best' or 'last', or 'step-K' of the run's "
            f"history{listing}."
        )
    return int(match.group(1))
