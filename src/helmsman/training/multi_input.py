"""Multi-input runs: ``--pixels keep-state`` (frames beside the state vector), the frame stack of a
``Dict`` observation's image keys, the layout a run records in ``config.json``, and the networks,
buffer and augmentation a run with image keys gets.

An env whose observation is a ``Dict`` with at least one image key (a ``uint8`` Box on
``[0, 255]`` of three axes, :func:`~helmsman.core.nets.image_layout`), and every
``--pixels keep-state`` env (``{"pixels": frames, "state": vector}``), is flattened by
:class:`~helmsman.training.envs.FlatDictObservation` as every ``Dict`` is; the run records its
:class:`~helmsman.core.multi_input.InputLayout` as ``obs_layout`` (:func:`record_layout`), from
which the networks (one encoder per key, :class:`~helmsman.core.multi_input.MultiInputEncoder`),
the replay buffer (image keys as ``uint8``) and export rebuild without an env. A ``Dict`` of vector
keys alone records no layout and trains exactly as before (HER's goal envs among them).

SAC shares one multi-input encoder between its actor and critic as a pixel run does
(:mod:`helmsman.training.pixels`): the critic's loss trains it, the actor reads its features
detached, and the target critic holds its own copy, Polyak-averaged.
"""

from __future__ import annotations

import collections
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch

from helmsman.core.multi_input import InputKey, InputLayout, multi_input_encoder
from helmsman.core.nets import EncoderFactory, image_layout
from helmsman.errors import HelmsmanError
from helmsman.training.pixels import PixelObservation, random_shift

PIXELS_KEY, STATE_KEY = "pixels", "state"
"""The keys of a ``--pixels keep-state`` observation."""


def has_image_keys(space: gym.Space) -> bool:
    """Whether ``space`` is a ``Dict`` with at least one image entry."""
    return isinstance(space, gym.spaces.Dict) and any(
        image_layout(sub) is not None for sub in space.spaces.values())


class PixelsAndState(PixelObservation):
    """``--pixels keep-state``: ``{"pixels": the rendered frame, "state": the env's own
    observation}``, the state a flat ``Box`` vector as the env gives it. Frame stacks
    (:class:`DictFrameStack`) stack the frames alone: the state of the envs that render (MuJoCo's
    positions and velocities) is Markov already, and a stack of it would only widen the input."""

    def __init__(self, env: gym.Env, size: int) -> None:
        state = env.observation_space
        if not isinstance(state, gym.spaces.Box) or len(state.shape) != 1:
            label = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
            raise HelmsmanError(
                f"--pixels keep-state keeps the env's state vector beside its frames, but "
                f"{label}'s observation is {state}, not a flat Box vector; use --pixels on."
            )
        super().__init__(env, size)
        self.observation_space = gym.spaces.Dict(
            {PIXELS_KEY: self.observation_space, STATE_KEY: state})

    def observation(self, observation: Any) -> dict[str, np.ndarray]:
        return {PIXELS_KEY: super().observation(observation),
                STATE_KEY: np.asarray(observation)}


class DictFrameStack(gym.Wrapper):
    """``--frame-stack N`` on a ``Dict`` observation: each image key the last ``n`` frames, oldest
    first, stacked along its channels (as :class:`~helmsman.training.pixels.FrameStack` stacks an
    image); the vector keys as the newest observation gives them. A reset fills each stack with
    the episode's first frame."""

    def __init__(self, env: gym.Env, n: int) -> None:
        super().__init__(env)
        if n < 1:
            raise HelmsmanError(f"frame_stack must be at least 1 (1: no stacking), got {n}.")
        spaces = cast(gym.spaces.Dict, env.observation_space).spaces
        self.n, self.axes = n, {}
        out = {}
        for key, sub in spaces.items():
            layout = image_layout(sub)
            if layout is None:
                out[key] = sub
                continue
            axis = 0 if layout == "chw" else 2
            tile = [1, 1, 1]
            tile[axis] = n
            self.axes[key] = axis
            box = cast(gym.spaces.Box, sub)
            out[key] = gym.spaces.Box(np.tile(box.low, tile), np.tile(box.high, tile),
                                      dtype=np.uint8)
        self.observation_space = gym.spaces.Dict(out)
        self.frames: dict[str, collections.deque[np.ndarray]] = {
            key: collections.deque(maxlen=n) for key in self.axes}

    def _stacked(self, obs: dict[str, Any]) -> dict[str, Any]:
        out = dict(obs)
        for key, axis in self.axes.items():
            out[key] = np.concatenate(list(self.frames[key]), axis=axis)
        return out

    def reset(self, **kwargs: Any) -> tuple[dict[str, Any], dict]:
        obs, info = self.env.reset(**kwargs)
        for key in self.axes:
            for _ in range(self.n):
                self.frames[key].append(obs[key])
        return self._stacked(obs), info

    def step(self, action: Any) -> tuple[dict[str, Any], Any, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        for key in self.axes:
            self.frames[key].append(obs[key])
        return self._stacked(obs), reward, terminated, truncated, info


def env_layout(env: gym.Env) -> InputLayout | None:
    """The multi-input layout of ``env`` (made by :meth:`~helmsman.training.envs.EnvRef.make`):
    its flattened ``Dict``'s keys in the flat vector's order, where one of them is an image;
    ``None`` for any other env (a ``Dict`` of vectors alone included)."""
    from helmsman.training.envs import dict_layout

    flat = dict_layout(env)
    if flat is None or not has_image_keys(flat.env.observation_space):
        return None
    spaces = cast(gym.spaces.Dict, flat.env.observation_space).spaces
    stack = _find(env, DictFrameStack)
    keys = []
    for name in flat.layout:
        sub, axes = spaces[name], image_layout(spaces[name])
        shape = tuple(int(s) for s in sub.shape or ())
        if axes is None:
            keys.append(InputKey(name, "vector", (int(np.prod(shape)),)))
        else:
            frames = stack.n if stack is not None and name in stack.axes else 1
            keys.append(InputKey(name, "image", shape, axes, frames))
    return InputLayout(tuple(keys))


def _find(env: gym.Env, cls: type) -> Any:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, cls):
            return env
        env = env.env
    return None


def record_layout(cfg: Any, env: gym.Env) -> Any:
    """``cfg`` with ``obs_layout`` set to ``env``'s layout (:func:`env_layout`): a fresh run
    records it; a resumed or loaded one must find the same (one sentence otherwise)."""
    layout = env_layout(env)
    texts = () if layout is None else layout.texts()
    stored = tuple(getattr(cfg, "obs_layout", ()))
    if stored and stored != texts:
        raise HelmsmanError(
            f"the run's observation layout {list(stored)} differs from its env's "
            f"{list(texts)}; train afresh on this env, or give the env the run was trained on."
        )
    if stored == texts:
        return cfg
    from dataclasses import replace

    return replace(cfg, obs_layout=texts)


def input_layout(cfg: Any) -> InputLayout | None:
    """The multi-input layout ``cfg`` records (``None`` without one)."""
    texts = getattr(cfg, "obs_layout", ())
    return InputLayout.parse(texts) if texts else None


def encoder_factory(cfg: Any) -> EncoderFactory | None:
    """The multi-input encoder factory of a run with a layout (``None`` without one)."""
    layout = input_layout(cfg)
    return None if layout is None else multi_input_encoder(layout)


def shift_images(obs: torch.Tensor, layout: InputLayout,
                 generator: torch.Generator | None = None) -> torch.Tensor:
    """DrQ's random shift (:func:`~helmsman.training.pixels.random_shift`) of each image key of
    flat multi-input observations ``obs: [B, layout.size]``, with offsets of its own per key and
    row; the vector keys as they are."""
    parts = []
    for key, part in layout.slices():
        x = obs[:, part]
        if key.kind == "image" and key.axes == "chw":  # shifted as HWC frames, then back
            c, h, w = key.shape
            hwc = x.reshape(-1, c, h, w).permute(0, 2, 3, 1).reshape(len(x), -1)
            x = random_shift(hwc, (h, w, c), generator).reshape(-1, h, w, c)
            x = x.permute(0, 3, 1, 2).reshape(len(obs), -1)
        elif key.kind == "image":
            x = random_shift(x, key.shape, generator)
        parts.append(x)
    return torch.cat(parts, dim=1)
