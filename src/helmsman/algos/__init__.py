"""One module per algorithm; they import the shared building blocks, never each other."""

from helmsman.algos import sac

ALGORITHMS = {"sac": sac}
