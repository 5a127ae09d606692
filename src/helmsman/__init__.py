"""helmsman: reinforcement learning for continuous actions."""

from helmsman.api import Run, load, train
from helmsman.core.distributions import LOG_STD_MAX, LOG_STD_MIN, DiagGaussian, SquashedGaussian
from helmsman.errors import HelmsmanError
from helmsman.training.lifecycle import Callback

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
