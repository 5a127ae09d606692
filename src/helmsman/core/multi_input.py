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

from helmsman.core.buffers import ReplayBuffer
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

    def vector_part(self, name: str) -> slice:
        """The entries of the vector key ``name`` among the vector keys alone (what a
        :class:`MultiInputReplayBuffer` keeps in ``vectors``)."""
        start = 0
        for key in self.keys:
            if key.kind == "vector":
                if key.name == name:
                    return slice(start, start + key.size)
                start += key.size
        raise KeyError(f"{name!r} is not a vector key of this layout")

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


class MultiInputReplayBuffer:
    """A replay buffer of flattened multi-input observations that stores each image key's frames
    once, as ``uint8`` (one :class:`~helmsman.core.frames.FrameReplayBuffer` per image key: a
    transition holds the numbers of its frames, and an episode of ``T`` steps costs ``T + n``
    frames of a key of ``n`` stacked frames, not ``2 n T``), and the vector keys as ``float32``
    in ``vectors``, a replay buffer of the vector keys alone (in the layout's order) with the
    actions, rewards and flags: a :class:`~helmsman.core.buffers.ReplayBuffer`, or a
    :class:`~helmsman.core.buffers.HerReplayBuffer` whose goals are vector keys (HER relabels
    them there; the frames are the transition's own). Sampling draws the rows as ``vectors``
    does and returns the flat ``float32`` vectors the networks read, both stacks rebuilt
    exactly."""

    def __init__(self, capacity: int, layout: InputLayout, action_dim: int,
                 device: str | torch.device = "cpu", vectors: ReplayBuffer | None = None) -> None:
        from helmsman.core.frames import FrameReplayBuffer

        self.layout = layout
        self.parts = layout.slices()
        self.capacity, self.device = capacity, torch.device(device)
        width = sum(k.size for k in layout.keys if k.kind == "vector")
        self.vectors = vectors if vectors is not None else ReplayBuffer(capacity, width,
                                                                        action_dim, device)
        # one frame store per image key; their own records (rewards, flags) stay unread
        self.rings = {
            key.name: FrameReplayBuffer(capacity, key.shape, 0, device,
                                        key.shape[key.channel_axis] // key.frames, key.axes)
            for key in layout.keys if key.kind == "image"
        }

    @property
    def size(self) -> int:
        return self.vectors.size

    @property
    def pos(self) -> int:
        return self.vectors.pos

    def __len__(self) -> int:
        return self.vectors.size

    def _vector(self, obs: np.ndarray) -> np.ndarray:
        flat = np.asarray(obs).reshape(-1)
        parts = [flat[part] for key, part in self.parts if key.kind == "vector"]
        return np.concatenate(parts) if parts else np.zeros(0, np.float32)

    def add(self, obs: np.ndarray, action: np.ndarray | torch.Tensor, reward: float,
            next_obs: np.ndarray, terminated: bool, truncated: bool) -> None:
        flat, next_flat = np.asarray(obs).reshape(-1), np.asarray(next_obs).reshape(-1)
        nothing = np.zeros(0, np.float32)
        for key, part in self.parts:
            if key.kind == "image":  # exact: uint8 values are whole numbers in float32
                self.rings[key.name].pos = self.pos  # its records at the same rows
                self.rings[key.name].add(np.rint(flat[part]), nothing, reward,
                                         np.rint(next_flat[part]), terminated, truncated)
        self.vectors.add(self._vector(flat), action, reward, self._vector(next_flat), terminated,
                         truncated)

    def cut_episode(self) -> None:
        self.vectors.cut_episode()
        for ring in self.rings.values():
            ring.cut_episode()

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Any:
        idx, next_idx, batch = self.vectors.sample_rows(batch_size, generator)
        obs, next_obs = self._join(idx, next_idx, batch.obs, batch.next_obs)
        return batch._replace(obs=obs, next_obs=next_obs)

    def _join(self, idx: torch.Tensor, next_idx: torch.Tensor, vector: torch.Tensor,
              next_vector: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The flat ``float32`` observations of the rows ``idx`` and next observations of the
        rows ``next_idx`` (the same rows, or an n-step return's last), whose vector keys are
        ``vector`` and ``next_vector`` (as sampled: HER's relabelled goals)."""
        obs, nxt, at = [], [], 0
        for key, _ in self.parts:
            if key.kind == "vector":
                obs.append(vector[:, at:at + key.size])
                nxt.append(next_vector[:, at:at + key.size])
                at += key.size
                continue
            ring = self.rings[key.name]
            obs.append(ring.stacks_at(idx)[0])
            nxt.append(ring.stacks_at(next_idx)[1])
        return (torch.cat([x.to(torch.float32) for x in obs], dim=1),
                torch.cat([x.to(torch.float32) for x in nxt], dim=1))

    # -- checkpoints -----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {**self.vectors.state_dict(),
                "frames": {name: ring.state_dict() for name, ring in self.rings.items()}}

    def load_state_dict(self, state: dict) -> None:
        if "image" in state:  # helmsman 0.3's layout: each obs's stacks whole, next_obs's newest
            return self._load_stacks(state)
        self.vectors.load_state_dict(state)
        for name, ring in self.rings.items():
            ring.load_state_dict(state["frames"][name])
        return None

    def _load_stacks(self, state: dict) -> None:
        """Rebuild from a buffer that stored each transition's image stacks whole (``image``)
        and ``next_obs``'s newest frames (``next_image``): its transitions added again in the
        order they were added, each at its old position."""
        if state["capacity"] != self.capacity:
            raise ValueError(
                f"buffer capacity differs: saved {state['capacity']}, this buffer {self.capacity}."
            )
        size, pos = int(state["size"]), int(state["pos"])
        order = list(range(pos, size)) + list(range(pos)) if size == self.capacity else range(size)
        for chunk in torch.tensor(list(order), dtype=torch.long).split(1024):
            obs, next_obs = stacked_rows(self.layout, state, chunk)
            for row, i in enumerate(chunk.tolist()):
                self.vectors.pos = i
                self.add(obs[row].numpy(), state["action"][i], float(state["reward"][i]),
                         next_obs[row].numpy(), bool(state["terminated"][i]),
                         bool(state["truncated"][i]))
        self.vectors.pos, self.vectors.size = pos, size
        return None


def stacked_rows(layout: InputLayout, state: dict,
                 idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The flat ``float32`` ``(obs, next_obs)`` of rows ``idx`` of a buffer state of the earlier
    layout (``image``: the image keys' stacks; ``next_image``: their newest frames; ``obs``,
    ``next_obs``: the vector keys), each next stack rebuilt as the shifted stack."""
    image, next_image = state["image"][idx], state["next_image"][idx]
    vector, next_vector = state["obs"][idx], state["next_obs"][idx]
    obs, nxt = [], []
    at = {"image": 0, "newest": 0, "vector": 0}
    for key in layout.keys:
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


