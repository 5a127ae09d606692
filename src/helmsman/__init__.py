"""helmsman: reinforcement learning for continuous actions.

The package's layers, each importing only those before it: ``core`` (primitives), ``training``
(session, collector, loops, update machinery), ``algos`` (one file per algorithm), ``tools`` (CLI
and the tools around runs) and ``studies`` (the seed article's claims, measured).

The names below are imported on first use (PEP 562): ``import helmsman`` and the ``helmsman``
command start without torch, so that a Ctrl-C while torch loads is the command's one line, not
an import's traceback.

``__version__`` is the installed distribution's version (``importlib.metadata``), whose one
source is ``version`` in ``pyproject.toml``; a checkout imported without being installed reads
that file instead (docs/releases.md).
"""

from importlib import import_module
from typing import TYPE_CHECKING, Any

from helmsman.errors import HelmsmanError

if TYPE_CHECKING:
    from helmsman.api import Run, load, train
    from helmsman.core import distributions
    from helmsman.core.distributions import (
        LOG_STD_MAX,
        LOG_STD_MIN,
        DiagGaussian,
        SquashedGaussian,
    )
    from helmsman.training.lifecycle import Callback
    from helmsman.training.stopping import StopOnNoImprovement, StopOnReturn, StopOnSuccess

    __version__: str

_LAZY = {
    "Run": "helmsman.api", "load": "helmsman.api", "train": "helmsman.api",
    "LOG_STD_MAX": "helmsman.core.distributions", "LOG_STD_MIN": "helmsman.core.distributions",
    "DiagGaussian": "helmsman.core.distributions",
    "SquashedGaussian": "helmsman.core.distributions",
    "Callback": "helmsman.training.lifecycle",
    "StopOnReturn": "helmsman.training.stopping", "StopOnSuccess": "helmsman.training.stopping",
    "StopOnNoImprovement": "helmsman.training.stopping",
}


def _version() -> str:
    """The installed helmsman's version; uninstalled, the checkout's ``pyproject.toml``'s (src
    layout: two folders up), else ``0+unknown``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("helmsman")
    except PackageNotFoundError:
        import re
        from pathlib import Path

        pyproject = Path(__file__).resolve().parents[2] / "pyproject.toml"
        text = pyproject.read_text() if pyproject.is_file() else ""
        found = re.search(r'^version = "([^"]+)"', text, re.M)
        return found.group(1) if found else "0+unknown"


def __getattr__(name: str) -> Any:
    # ``helmsman.distributions`` was the policy distributions' documented name before the layout
    # by layer (issue 41): helmsman/distributions.py makes it the same module.
    if name == "distributions":
        return import_module("helmsman.core.distributions")
    if name == "__version__":
        globals()[name] = found = _version()
        return found
    if name not in _LAZY:
        raise AttributeError(f"module 'helmsman' has no attribute {name!r}")
    value = getattr(import_module(_LAZY[name]), name)
    globals()[name] = value
    return value


__all__ = [
    "Callback",
    "LOG_STD_MAX",
    "LOG_STD_MIN",
    "DiagGaussian",
    "HelmsmanError",
    "Run",
    "SquashedGaussian",
    "StopOnNoImprovement",
    "StopOnReturn",
    "StopOnSuccess",
    "__version__",
    "distributions",
    "load",
    "train",
]
