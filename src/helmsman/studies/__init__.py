"""Studies: the seed article's claims, measured.

::

    helmsman study NAME --out DIR [--quick] [--seed N] [--envs ENV ...]

Each study is a module with a docstring that says what it measures and a function
``run(out: Path, quick: bool = False, seed: int = 0) -> str`` that writes ``out/report.md``
(what was measured, the command, date and machine, tables, PNG plots beside it) and returns
the report's main Markdown table. ``--quick`` is a smoke test of the whole pipeline in seconds;
its numbers are not measurements.
"""

from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Annotated, Any

import tyro

from helmsman.errors import HelmsmanError

# Study modules of this package; the CLI name is the module name with dashes.
# Registering a new study is adding its module name here.
_MODULES = ("gradient_variance", "missing_jacobian", "entropy_collapse", "discretization",
            "smoothness")

STUDIES: dict[str, ModuleType] = {
    name.replace("_", "-"): importlib.import_module(f"{__name__}.{name}") for name in _MODULES
}
"""``{CLI name: study module}``."""


def summary(module: ModuleType) -> str:
    """The first line of a study's docstring."""
    return (module.__doc__ or "").strip().splitlines()[0] if module.__doc__ else ""


def study(name: str) -> ModuleType:
    """The study module called ``name``, with a one-sentence error for an unknown one."""
    if name not in STUDIES:
        raise HelmsmanError(f"unknown study {name!r}; choose one of {', '.join(STUDIES)}.")
    return STUDIES[name]


@dataclass(frozen=True)
class StudyArgs:
    """The flags of ``helmsman study``."""

    name: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="NAME")]]
    """The study to run (see the list above)."""
    out: Annotated[str, tyro.conf.arg(metavar="DIR")]
    """Folder for report.md, its plots and any training runs (created if missing)."""
    quick: tyro.conf.FlagCreatePairsOff[bool] = False
    """A smoke test in seconds: tiny sizes, numbers not meant as measurements."""
    seed: int = 0
    """Base seed of the study."""
    envs: tuple[str, ...] = ()
    """Envs to run, for the studies that train (all but gradient-variance's synthetic part);
    default: the study's own, small envs and HalfCheetah-v5 and Hopper-v5."""
    seeds: int | None = None
    """Seeds per env, from --seed on, for the claim studies; default: the study's own (3). A
    second call with more seeds trains only the new ones."""
    jobs: int = 1
    """Trainings at a time, one torch thread each, for the studies that train."""
    report_only: tyro.conf.FlagCreatePairsOff[bool] = False
    """Train nothing: write the report from the results already stored (OUT/results.json)."""
    hours: float | None = None
    """Stop by this many hours from the start: no training starts after that (smoothness: none
    that its estimated time does not fit, an SB3 peer, which cannot resume, with a margin), and
    those in flight then checkpoint and stop (the same command resumes them)."""


def main(argv: list[str]) -> int:
    """``helmsman study NAME --out DIR [--quick] [--seed N]``: run one study, print its table.

    Returns the exit code (0). An unknown study name raises :class:`HelmsmanError`.
    """
    if argv and not argv[0].startswith("-"):
        study(argv[0])  # name the valid studies before complaining about other flags
    listing = "\n".join(f"  {name:<20} {summary(module)}" for name, module in STUDIES.items())
    args = tyro.cli(
        StudyArgs,
        args=argv,
        prog="helmsman study",
        description=f"Run one study of the seed's claims, write its report.\n\nstudies:\n{listing}",
    )
    module = study(args.name)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    extra: dict[str, Any] = {}
    if args.seeds is not None:
        if "seeds" not in inspect.signature(module.run).parameters:
            raise HelmsmanError(f"the {args.name} study sets its own seeds; drop --seeds.")
        if args.seeds < 1:
            raise HelmsmanError(f"--seeds must be 1 or more, got {args.seeds}.")
        extra["seeds"] = args.seeds
    if args.envs:
        if "envs" not in inspect.signature(module.run).parameters:
            raise HelmsmanError(f"the {args.name} study runs its own envs; drop --envs.")
        extra["envs"] = args.envs
    if args.jobs != 1:
        if args.jobs < 1:
            raise HelmsmanError(f"--jobs must be 1 or more, got {args.jobs}.")
        if "jobs" not in inspect.signature(module.run).parameters:
            raise HelmsmanError(f"the {args.name} study trains one run at a time; drop --jobs.")
        extra["jobs"] = args.jobs
    if args.report_only:
        if "report_only" not in inspect.signature(module.run).parameters:
            raise HelmsmanError(
                f"the {args.name} study stores no runs to report on; drop --report-only.")
        extra["report_only"] = True
    if args.hours is not None:
        if "hours" not in inspect.signature(module.run).parameters:
            raise HelmsmanError(
                f"the {args.name} study stores no runs to resume after a stop; drop --hours.")
        if not args.hours > 0:
            raise HelmsmanError(f"--hours must be more than 0, got {args.hours:g}.")
        extra["hours"] = args.hours
    table = module.run(out, quick=args.quick, seed=args.seed, **extra)
    print(table)
    print(f"\nReport written to {out / 'report.md'}.")
    return 0


__all__ = ["STUDIES", "main", "study"]
