"""One module per algorithm; they import the shared building blocks, never each other."""

from helmsman.algos import ppo, reinforce, sac, trpo

ALGORITHMS = {"sac": sac, "ppo": ppo, "trpo": trpo, "reinforce": reinforce}
