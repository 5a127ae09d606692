"""One module per algorithm; they import the shared building blocks, never each other.

:data:`ALGORITHMS` is the registry: one :class:`~helmsman.training.registry.AlgorithmSpec` per name.
"""

from helmsman.algos import a2c, crossq, dqn_grid, ppo, reinforce, sac, td3, tqc, trpo
from helmsman.errors import HelmsmanError
from helmsman.training.registry import AlgorithmSpec

ALGORITHMS: dict[str, AlgorithmSpec] = {
    spec.name: spec
    for spec in (
        sac.SPEC,
        td3.SPEC,
        td3.DDPG,
        crossq.SPEC,
        tqc.SPEC,
        dqn_grid.SPEC,
        ppo.SPEC,
        trpo.SPEC,
        reinforce.SPEC,
        a2c.SPEC,
    )
}


def get(name: str) -> AlgorithmSpec:
    """The spec of algorithm ``name``, with a clear error for an unknown one."""
    if name not in ALGORITHMS:
        raise HelmsmanError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGORITHMS)}.")
    return ALGORITHMS[name]
