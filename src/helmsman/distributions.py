"""The policy distributions under their former name: the same module as
:mod:`helmsman.core.distributions` (documented as ``helmsman.distributions`` before issue 41)."""

import sys

from helmsman.core import distributions

sys.modules[__name__] = distributions
