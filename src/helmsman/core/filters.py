"""Deployment filters: what a motor driver puts between a policy and the plant.

``lowpass:ALPHA`` is a first-order low-pass filter, ``y_t = alpha a_t + (1 - alpha) y_{t-1}``;
``ratelimit:MAX_DELTA`` bounds the change per step, ``|y_t - y_{t-1}| <= MAX_DELTA``. Both act on
the normalized action scale ``[-1, 1]`` (so ``MAX_DELTA = 0.1`` is a tenth of the half-range on
every joint, whatever its units) and start each episode from its first action. The filtered
action is what the env receives; :attr:`ActionFilter.applied_action` keeps it, so evaluation
measures the smoothness of what the plant saw. :func:`filter_step` is the one filter equation,
used by the wrapper (float64) and by the graph ``helmsman export`` writes (float32).
"""

from __future__ import annotations

from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch

from helmsman.errors import HelmsmanError

KINDS = ("lowpass", "ratelimit")


def parse_filter(text: str) -> tuple[str, float]:
    """``"lowpass:0.3"`` -> ``("lowpass", 0.3)``, with one-sentence errors."""
    kind, sep, value = text.partition(":")
    try:
        number = float(value)
    except ValueError:
        number = float("nan")
    if not sep or kind not in KINDS or not np.isfinite(number):
        raise HelmsmanError(
            f"cannot read the action filter {text!r}; write lowpass:ALPHA or ratelimit:MAX_DELTA."
        )
    if kind == "lowpass" and not 0.0 < number <= 1.0:
        raise HelmsmanError(f"a low-pass ALPHA must lie in (0, 1] (1: no filtering), got {number}.")
    if kind == "ratelimit" and number <= 0.0:
        raise HelmsmanError(f"a rate limit must be positive (on the [-1, 1] scale), got {number}.")
    return kind, number


def filter_step(
    kind: str, value: float, action: torch.Tensor, previous: torch.Tensor
) -> torch.Tensor:
    """One filter step on the ``[-1, 1]`` scale: ``action`` (this step's, unfiltered) and
    ``previous`` (the filter's output one step earlier), both ``[..., A]``, to the filtered action.

    ``lowpass``: ``alpha a + (1 - alpha) y_prev``; ``ratelimit``:
    ``y_prev + clip(a - y_prev, -d, d)``. No clip to ``[-1, 1]``: both stay inside it when their
    inputs do, and the callers clip to the bounds in env units. A pure function of tensors, so
    ``torch.export`` and ``torch.jit.trace`` can put it in a graph.
    """
    if kind == "lowpass":
        return value * action + (1.0 - value) * previous
    if kind == "ratelimit":
        return previous + torch.clamp(action - previous, -value, value)
    raise HelmsmanError(f"unknown action filter kind {kind!r}; use one of {', '.join(KINDS)}.")


class ActionFilter(gym.ActionWrapper):
    """A low-pass filter or a rate limit on a Box action space (see the module docstring)."""

    def __init__(self, env: gym.Env, spec: str) -> None:
        super().__init__(env)
        self.kind, self.value = parse_filter(spec)
        space = cast(gym.spaces.Box, env.action_space)  # ActionFilter is for Box spaces
        self._loc = (space.high.astype(np.float64) + space.low.astype(np.float64)) / 2.0
        self._scale = (space.high.astype(np.float64) - space.low.astype(np.float64)) / 2.0
        self._previous: np.ndarray | None = None  # on [-1, 1]
        self.applied_action: np.ndarray | None = None

    def reset(self, **kwargs: Any) -> Any:
        self._previous = None
        return self.env.reset(**kwargs)

    def action(self, action: Any) -> np.ndarray:
        unit = (np.asarray(action, dtype=np.float64) - self._loc) / self._scale
        if self._previous is not None:  # an episode's first action passes unfiltered
            previous = torch.as_tensor(np.asarray(self._previous, dtype=np.float64))
            unit = filter_step(self.kind, self.value, torch.as_tensor(unit), previous).numpy()
        self._previous = unit
        space = cast(gym.spaces.Box, self.env.action_space)
        applied = np.clip(self._loc + self._scale * unit, space.low, space.high).astype(space.dtype)
        self.applied_action = applied
        return applied


def with_filter(env: Any, action_filter: str | None) -> Any:
    """``env`` (an :class:`~helmsman.training.envs.EnvRef`) with ``action_filter`` in place of its
    own (``None``: keep it; ``"none"``: remove it), for evaluate and enjoy."""
    import dataclasses

    if action_filter is None or env is None:
        return env
    if action_filter != "none":
        parse_filter(action_filter)
    return dataclasses.replace(env, action_filter="" if action_filter == "none" else action_filter)
