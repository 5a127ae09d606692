"""helmsman: reinforcement learning for continuous actions.

The package's layers, each importing only those before it: ``core`` (primitives), ``training``
(session, collector, loops, update machinery), ``algos`` (one file per algorithm), ``tools`` (CLI
and the tools around runs) and ``studies`` (the seed article's claims, measured).
"""

import sys

from helmsman.api import Run, load, train
from helmsman.core import distributions
from helmsman.core.distributions import LOG_STD_MAX, LOG_STD_MIN, DiagGaussian, SquashedGaussian
from helmsman.errors import HelmsmanError
from helmsman.training.lifecycle import Callback

__version__ = "0.1.0"

# The policy distributions were documented as ``helmsman.distributions`` before the layout by
# layer (issue 41); that import keeps working.
sys.modules.setdefault("helmsman.distributions", distributions)

__all__ = [
    "Callback",
    "LOG_STD_MAX",
    "LOG_STD_MIN",
    "DiagGaussian",
    "HelmsmanError",
    "Run",
    "SquashedGaussian",
    "__version__",
    "distributions",
    "load",
    "train",
]
