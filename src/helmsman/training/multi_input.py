"""The multi-input layout a run records: the keys of an env's flattened ``Dict`` observation with
image keys (``--pixels keep-state`` too), read from the env when a run starts and stored as
``obs_layout`` in ``config.json``, so that load, export and ``--resume`` rebuild the networks
without an env.

An env whose observation is a ``Dict`` with at least one image key (a ``uint8`` Box on
``[0, 255]`` of three axes, :func:`~helmsman.core.nets.image_layout`), and every
``--pixels keep-state`` env (``{"pixels": frames, "state": vector}``,
:class:`~helmsman.training.pixels.PixelsAndState`), is flattened by
:class:`~helmsman.training.envs.FlatDictObservation` as every ``Dict`` is; its
:class:`~helmsman.core.multi_input.InputLayout` gives the networks one encoder per key
(:class:`~helmsman.core.multi_input.MultiInputEncoder`), the replay buffer its ``uint8`` image
keys and export one input per key. A ``Dict`` of vector keys alone records no layout and trains
exactly as before (HER's goal envs among them).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, cast

import gymnasium as gym
import numpy as np

from helmsman.core.multi_input import InputKey, InputLayout, has_image_keys
from helmsman.core.nets import image_layout
from helmsman.errors import HelmsmanError
from helmsman.training.envs import dict_layout
from helmsman.training.pixels import DictFrameStack


def env_layout(env: gym.Env) -> InputLayout | None:
    """The multi-input layout of ``env`` (made by :meth:`~helmsman.training.envs.EnvRef.make`):
    its flattened ``Dict``'s keys in the flat vector's order, where one of them is an image;
    ``None`` for any other env (a ``Dict`` of vectors alone included)."""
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


def record_layout(cfg: Any, env: gym.Env, resuming: bool = False) -> Any:
    """``cfg`` with ``obs_layout`` set to ``env``'s layout (:func:`env_layout`): a fresh run
    records it; a resumed one must find the same (one sentence otherwise). A run resumed without
    a layout (one trained before multi-input networks, on the flat vector) keeps training as it
    was, on the flat vector."""
    layout = env_layout(env)
    texts = () if layout is None else layout.texts()
    stored = tuple(getattr(cfg, "obs_layout", ()))
    if stored and stored != texts:
        raise HelmsmanError(
            f"the run's observation layout {list(stored)} differs from its env's "
            f"{list(texts)}; train afresh on this env, or give the env the run was trained on."
        )
    if stored == texts or (resuming and not stored):
        return cfg
    return replace(cfg, obs_layout=texts)
