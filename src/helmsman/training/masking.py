"""Partially observed tasks on purpose: the wrapper behind ``--obs-mask``, which drops entries of
a flat Box observation.

``--env Pendulum-v1 --obs-mask 2`` observes ``(cos theta, sin theta)`` without the angular
velocity, the partially observed benchmark of recurrent policies (sb3-contrib's
``PendulumNoVel-v1``): no policy of the current observation alone can tell which way the pendulum
swings, one that remembers the last observations can. The indices are stored in the run's config
(``obs_mask``), so ``evaluate``, ``enjoy``, ``export`` and ``--resume`` rebuild the same env.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from helmsman.errors import HelmsmanError


class MaskObservation(gym.ObservationWrapper):
    """The env with the observation entries ``drop`` (indices into its flat ``[obs_dim]`` Box,
    negative ones from the end) removed; the rest keep their order, bounds and dtype."""

    def __init__(self, env: gym.Env, drop: Sequence[int]) -> None:
        super().__init__(env)
        space = env.observation_space
        name = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise HelmsmanError(
                f"--obs-mask drops entries of a flat Box observation, and {name}'s is {space}; "
                "drop --obs-mask."
            )
        dim = space.shape[0]
        bad = [i for i in drop if not -dim <= i < dim]
        if bad:
            raise HelmsmanError(
                f"--obs-mask {','.join(map(str, drop))} names entries outside {name}'s "
                f"observation of {dim} entries (indices 0 to {dim - 1}); give indices in range."
            )
        dropped = {i % dim for i in drop}
        if len(dropped) == dim:
            raise HelmsmanError(
                f"--obs-mask drops all {dim} entries of {name}'s observation; keep at least one."
            )
        self.keep = np.array([i for i in range(dim) if i not in dropped], dtype=np.int64)
        self.observation_space = gym.spaces.Box(
            space.low[self.keep], space.high[self.keep], dtype=space.dtype
        )

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return np.asarray(observation)[self.keep]
