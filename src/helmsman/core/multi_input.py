"""Multi-input observations: the layout of a flattened ``Dict`` of images and vectors, the encoder
that reads each key with its own network, and the replay buffer that stores the image keys as
``uint8``.

A ``Dict`` observation reaches the networks as one flat ``float32`` vector, its keys in a fixed
order (:class:`~helmsman.training.envs.FlatDictObservation`: the goal keys first, then the others
sorted), each key flattened in its own (C) order: ``uint8`` pixel values are exact in ``float32``,
so nothing is lost, and the collector, evaluation, HER's slices and the checkpoints keep their
flat-vector contract. :class:`InputLayout` says where each key sits in that vector and whether it
is an image (a ``uint8`` Box on ``[0, 255]`` of three axes,
:func:`~helmsman.core.nets.image_layout`) or a vector (any other numeric Box, flattened).

:class:`MultiInputEncoder` splits the vector back into its keys: each image key through its own
convolutional encoder (DrQ's by default: it scales to ``[0, 1]`` itself, so an exported policy
takes raw frames), each vector key as it is (identity, as Stable-Baselines3's ``CombinedExtractor``
passes vector keys: the MLP trunk after the encoder is already the network that reads them, and an
identity keeps the state's information whole in the actor's detached view of a shared encoder),
the features concatenated in the layout's order.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, cast

import numpy as np
import torch
from torch import nn

from helmsman.core.buffers import Batch, ReplayBuffer
from helmsman.core.nets import IMAGE_ENCODERS, EncoderFactory, ImageLayout, image_layout

Kind = Literal["image", "vector"]


def has_image_keys(space: Any) -> bool:
    """Whether ``space`` is a ``Dict`` with at least one image entry."""
    spaces = getattr(space, "spaces", None)  # a gymnasium.spaces.Dict's entries
    return isinstance(spaces, dict) and any(image_layout(sub) is not None
                                            for sub in spaces.values())


@dataclass(frozen=True)
class InputKey:
    """One key of a flattened ``Dict`` observation: its name, kind, shape and, for an image, its
    axes (``hwc`` or ``chw``) and the frames stacked in its channels (``--frame-stack``)."""

    name: str
    kind: Kind
    shape: tuple[int, ...]
    axes: ImageLayout = "hwc"
    frames: int = 1

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    @property
    def channel_axis(self) -> int:
        """The axis of the channels in one observation of this (image) key."""
        return 0 if self.axes == "chw" else len(self.shape) - 1

    @property
    def newest_size(self) -> int:
        """Entries of this key's newest frame alone (the whole key for a vector or one frame)."""
        return self.size // self.frames

    def text(self) -> str:
        """``name:image:HxWxC:hwc:N`` or ``name:vector:D`` (what ``config.json`` stores)."""
        dims = "x".join(str(s) for s in self.shape)
        if self.kind == "vector":
            return f"{self.name}:vector:{dims}"
        return f"{self.name}:image:{dims}:{self.axes}:{self.frames}"

    @classmethod
    def parse(cls, text: str) -> InputKey:
        """The key :meth:`text` wrote (a key's name may itself hold colons)."""
        parts = text.split(":")
        if len(parts) >= 5 and parts[-4] == "image":
            name, dims, axes, frames = ":".join(parts[:-4]), parts[-3], parts[-2], parts[-1]
            if axes not in ("hwc", "chw"):
                raise ValueError(f"not an input key: {text!r}")
            return cls(name, "image", _dims(dims, text), axes, int(frames))  # type: ignore[arg-type]
        if len(parts) >= 3 and parts[-2] == "vector":
            return cls(":".join(parts[:-2]), "vector", _dims(parts[-1], text))
        raise ValueError(f"not an input key: {text!r}")


def _dims(text: str, whole: str) -> tuple[int, ...]:
    try:
        dims = tuple(int(d) for d in text.split("x"))
    except ValueError:
        raise ValueError(f"not an input key: {whole!r}") from None
    if not dims or min(dims) < 1:
        raise ValueError(f"not an input key: {whole!r}")
    return dims


@dataclass(frozen=True)
class InputLayout:
    """The keys of a flattened ``Dict`` observation, in the flat vector's order."""

    keys: tuple[InputKey, ...]

    @classmethod
    def parse(cls, texts: Sequence[str]) -> InputLayout:
        return cls(tuple(InputKey.parse(t) for t in texts))

    def texts(self) -> tuple[str, ...]:
        return tuple(k.text() for k in self.keys)

    @property
    def size(self) -> int:
        return sum(k.size for k in self.keys)

    @property
    def has_images(self) -> bool:
        return any(k.kind == "image" for k in self.keys)

    @property
    def images_only(self) -> bool:
        """Whether every key is an image (its flat vector is all ``uint8`` pixels)."""
        return all(k.kind == "image" for k in self.keys)

    def slices(self) -> list[tuple[InputKey, slice]]:
        """Each key with its entries in the flat vector."""
        out, start = [], 0
        for key in self.keys:
            out.append((key, slice(start, start + key.size)))
            start += key.size
        return out


class MultiInputEncoder(nn.Module):
    """``[B, layout.size]`` (the flat vector) ``-> [B, out_dim]``: each image key through its own
    ``image`` encoder (:data:`~helmsman.core.nets.IMAGE_ENCODERS`, DrQ's by default), each vector
    key as it is, concatenated in the layout's order. The image encoders are ``images.0``,
    ``images.1``, ... in the order of the image keys."""

    def __init__(self, layout: InputLayout, image: str = "drq") -> None:
        super().__init__()
        self.layout = layout
        self.parts = layout.slices()
        cls = IMAGE_ENCODERS[image]
        self.images = nn.ModuleList(
            [cls(key.shape, key.axes) for key, _ in self.parts if key.kind == "image"])
        self.out_dim = sum(cast(int, enc.out_dim) for enc in self.images) + sum(
            key.size for key, _ in self.parts if key.kind == "vector")

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        features, encoders = [], iter(self.images)
        for key, part in self.parts:
            x = obs[:, part]
            features.append(next(encoders)(x) if key.kind == "image" else x.to(torch.float32))
        return torch.cat(features, dim=-1)


def multi_input_encoder(layout: InputLayout, image: str = "drq") -> EncoderFactory:
    """The :data:`~helmsman.core.nets.EncoderFactory` of ``layout``: each network it is called for
    gets its own :class:`MultiInputEncoder`."""
    return functools.partial(_multi_input_encoder, layout, image)


def _multi_input_encoder(layout: InputLayout, image: str, obs_dim: int) -> MultiInputEncoder:
    if obs_dim != layout.size:
        raise ValueError(f"the multi-input encoder of {layout.size} inputs was called for "
                         f"{obs_dim}")
    return MultiInputEncoder(layout, image)


def newest_frame(x: torch.Tensor, key: InputKey) -> torch.Tensor:
    """``x: [B, *key.shape]`` -> its newest frame ``[B, newest_size]`` (the last channels)."""
    channels = key.shape[key.channel_axis] // key.frames
    return x.narrow(key.channel_axis + 1, key.shape[key.channel_axis] - channels,
                    channels).reshape(len(x), -1)


def shifted_stack(obs: torch.Tensor, newest: torch.Tensor, key: InputKey) -> torch.Tensor:
    """The next frame stack ``[B, size]``: ``obs: [B, *shape]``'s frames less the oldest, then
    ``newest: [B, newest_size]`` (the frame stack's one step)."""
    axis = key.channel_axis + 1
    channels = key.shape[key.channel_axis] // key.frames
    kept = obs.narrow(axis, channels, key.shape[key.channel_axis] - channels)
    shape = list(key.shape)
    shape[key.channel_axis] = channels
    return torch.cat([kept, newest.reshape(len(obs), *shape)], dim=axis).reshape(len(obs), -1)


class MultiInputReplayBuffer(ReplayBuffer):
    """A replay buffer of flattened multi-input observations that stores the image keys as
    ``uint8`` (``image``, ``next_image``) and the vector keys as ``float32`` (``obs``,
    ``next_obs``: the vector keys alone, in the layout's order).

    For an image key of stacked frames only the newest frame of ``next_obs`` is stored, as
    :class:`~helmsman.core.buffers.FrameStackReplayBuffer` does: a transition's next observation
    is its observation with the frames shifted by one (the oldest out, the new one in), at an
    episode's end too (``next_obs`` is the true final one), so it is rebuilt exactly at sampling.
    Sampling draws the indices as :class:`~helmsman.core.buffers.ReplayBuffer` does and returns
    the flat ``float32`` vectors the networks read."""

    FIELDS = (*ReplayBuffer.FIELDS, "image", "next_image")

    def __init__(self, capacity: int, layout: InputLayout, action_dim: int,
                 device: str | torch.device = "cpu") -> None:
        self.layout = layout
        self.parts = layout.slices()
        vectors = sum(k.size for k in layout.keys if k.kind == "vector")
        super().__init__(capacity, vectors, action_dim, device)
        images = sum(k.size for k in layout.keys if k.kind == "image")
        newest = sum(k.newest_size for k in layout.keys if k.kind == "image")
        self.image = torch.zeros(capacity, images, dtype=torch.uint8, device=self.device)
        self.next_image = torch.zeros(capacity, newest, dtype=torch.uint8, device=self.device)

    def _split(self, obs: np.ndarray, newest: bool) -> tuple[np.ndarray, np.ndarray]:
        """A flat observation as ``(image entries as uint8, vector entries)``; with ``newest``
        each image key's newest frame alone."""
        flat = np.asarray(obs).reshape(-1)
        images, vectors = [], []
        for key, part in self.parts:
            if key.kind == "vector":
                vectors.append(flat[part])
                continue
            x = flat[part].reshape(key.shape)
            if newest and key.frames > 1:  # the last channels along the channel axis
                channels = key.shape[key.channel_axis] // key.frames
                at = [slice(None)] * len(key.shape)
                at[key.channel_axis] = slice(-channels, None)
                x = x[tuple(at)]
            images.append(np.rint(x.reshape(-1)).astype(np.uint8))
        empty = np.zeros(0, np.float32)
        return (np.concatenate(images) if images else empty.astype(np.uint8),
                np.concatenate(vectors) if vectors else empty)

    def add(self, obs: np.ndarray, action: np.ndarray | torch.Tensor, reward: float,
            next_obs: np.ndarray, terminated: bool, truncated: bool) -> None:
        image, vector = self._split(obs, newest=False)
        next_image, next_vector = self._split(next_obs, newest=True)
        self.image[self.pos] = torch.as_tensor(image)
        self.next_image[self.pos] = torch.as_tensor(next_image)
        super().add(vector, action, reward, next_vector, terminated, truncated)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer.")
        idx = torch.randint(0, self.size, (batch_size,), device=self.device, generator=generator)
        obs, next_obs = self._join(idx)
        return Batch(obs, self.action[idx], self.reward[idx], next_obs, self.terminated[idx],
                     self.truncated[idx])

    def _join(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The flat ``float32`` observations and next observations of the rows ``idx``."""
        image, next_image = self.image[idx], self.next_image[idx]
        vector, next_vector = self.obs[idx], self.next_obs[idx]
        obs, nxt = [], []
        at = {"image": 0, "newest": 0, "vector": 0}
        for key, _ in self.parts:
            if key.kind == "vector":
                i = at["vector"]
                obs.append(vector[:, i:i + key.size])
                nxt.append(next_vector[:, i:i + key.size])
                at["vector"] += key.size
                continue
            i, j = at["image"], at["newest"]
            frames = image[:, i:i + key.size]
            newest = next_image[:, j:j + key.newest_size]
            obs.append(frames)
            nxt.append(shifted_stack(frames.reshape(len(idx), *key.shape), newest, key)
                       if key.frames > 1 else newest)
            at["image"] += key.size
            at["newest"] += key.newest_size
        return (torch.cat([x.to(torch.float32) for x in obs], dim=1),
                torch.cat([x.to(torch.float32) for x in nxt], dim=1))
