"""helmsman: reinforcement learning for continuous actions."""

import os

# MKL's float32 products may differ in the last bit with the memory alignment of their operands
# (a resumed session allocates differently from the run it continues), so a resume would not be
# exact: its conditional numerical reproducibility mode makes them alignment-independent, at no
# cost measured here (benchmarks/RESULTS.md, "Exact resume and MKL"). MKL reads the setting at its
# first call; a user's own MKL_CBWR is kept.
os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

from helmsman.api import Run, load, train
from helmsman.distributions import LOG_STD_MAX, LOG_STD_MIN, DiagGaussian, SquashedGaussian
from helmsman.errors import HelmsmanError
from helmsman.lifecycle import Callback

__version__ = "0.1.0"

__all__ = [
    "Callback",
    "LOG_STD_MAX",
    "LOG_STD_MIN",
    "DiagGaussian",
    "HelmsmanError",
    "Run",
    "SquashedGaussian",
    "__version__",
    "load",
    "train",
]
