"""Pixel observations from any env that renders: the ``--pixels``, ``--frame-stack`` and
``--action-repeat`` wrappers, the random-shift augmentation of DrQ, and the image encoder a pixel
run's networks share; for multi-input runs (a ``Dict`` with image keys, ``--pixels keep-state``)
the ``Dict`` frame stack, the keep-state observation and the encoders and shifts of their layout
(:mod:`helmsman.core.multi_input`, :mod:`helmsman.training.multi_input`).

The wrappers, innermost first, as :meth:`~helmsman.training.envs.EnvRef.make` applies them:

- :class:`ActionRepeat` (``--action-repeat K``): each action is applied ``K`` times, the rewards
  summed, stopping early at a termination or truncation. A run's ``--steps`` counts agent steps
  (one action each), not env frames: DrQ's "100k env steps" at repeat 8 is ``--steps 12500``.
- :class:`PixelObservation` (``--pixels``): the observation is the env's ``rgb_array`` render,
  resized (area averaging) to ``--pixels-size`` square, a ``uint8`` HWC image. Rendering once per
  agent step (outside the repeat) costs one frame per action, not ``K``.
- :class:`FrameStack` (``--frame-stack N``): the last ``N`` observations, oldest first, stacked
  along the channels (HWC images) or concatenated (vectors); a reset fills the stack with the
  first observation, as Gymnasium's and SB3's frame stacks do.
- :class:`PixelsAndState` (``--pixels keep-state``) instead: ``{"pixels": the frame, "state":
  the env's own vector}``, whose :class:`DictFrameStack` stacks the frames alone, flattened by
  :class:`~helmsman.training.envs.FlatDictObservation` as every ``Dict`` observation is.
- :class:`FlatPixels`: the stacked image as one flat ``uint8`` vector (H, W, C order), so the
  replay buffer, the collector, evaluation and export keep their flat-vector contract; the
  encoder (:class:`~helmsman.core.nets.PixelEncoder`) reshapes it to the frame and scales it to
  ``[0, 1]`` inside the network, so every entry point takes raw ``uint8`` values.
"""

from __future__ import annotations

import collections
import os
from collections.abc import Callable
from typing import Any, TypeVar, cast

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from helmsman.core.multi_input import InputLayout, multi_input_encoder
from helmsman.core.nets import Encoded, EncoderFactory, Observations, image_layout
from helmsman.errors import HelmsmanError

Actor = TypeVar("Actor")
Critic = TypeVar("Critic")

SHIFT_PAD = 4
"""DrQ's random shift: frames padded by 4 pixels (replicating the border) and cropped back at a
random offset, i.e. shifted by -4..4 pixels along each axis."""


def offscreen() -> None:
    """Render headless unless the process chose otherwise: MuJoCo through EGL, pygame (classic
    control) with SDL's dummy video driver (as :func:`helmsman.training.video.offscreen_rendering`
    does)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


class ActionRepeat(gym.Wrapper):
    """Apply each action ``k`` times, summing the rewards; stop at a termination or truncation
    (the episode's end is never stepped past). ``info`` is the last step's."""

    def __init__(self, env: gym.Env, k: int) -> None:
        super().__init__(env)
        if k < 1:
            raise HelmsmanError(f"action_repeat must be at least 1 (1: no repeat), got {k}.")
        self.k = k

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        total = 0.0
        for _ in range(self.k):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
        return obs, total, terminated, truncated, info


def render_problem(env: gym.Env, label: str) -> str | None:
    """Why ``env`` cannot give pixel observations, as one sentence with its fix; ``None`` when it
    renders ``rgb_array``."""
    modes = env.metadata.get("render_modes") or ()
    if "rgb_array" not in modes or env.render_mode != "rgb_array":
        return (f"--pixels needs an env that renders rgb_array frames, but {label} offers render "
                f"modes {list(modes)}; drop --pixels or give the env an rgb_array renderer.")
    return None


class ImageAsDict(gym.ObservationWrapper):
    """An env whose observation is an image ``Box`` (``uint8`` on [0, 255], HWC or CHW: a camera,
    CarRacing's frames) as a ``Dict`` of that one key, ``image``: the multi-input path then
    encodes it with the image encoder, stacks its frames and records its layout, as it does for
    any ``Dict`` with image keys."""

    KEY = "image"

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = gym.spaces.Dict({self.KEY: env.observation_space})

    def observation(self, observation: Any) -> dict[str, Any]:
        return {self.KEY: observation}


class PixelObservation(gym.ObservationWrapper):
    """The env's ``rgb_array`` render as the observation: a ``uint8`` ``(size, size, 3)`` image,
    resized by area averaging (each output pixel the mean of the input pixels it covers, which
    keeps thin objects visible where nearest-neighbour sampling would drop them)."""

    def __init__(self, env: gym.Env, size: int) -> None:
        super().__init__(env)
        label = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
        problem = render_problem(env, label)
        if problem is not None:
            raise HelmsmanError(problem)
        self.size, self.label = size, label
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)

    def observation(self, observation: Any) -> np.ndarray:
        frame = self.env.render()
        if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] < 3:
            raise HelmsmanError(
                f"--pixels: {self.label}'s render() gave {type(frame).__name__} "
                f"{getattr(frame, 'shape', '')}, not an (H, W, 3) frame; drop --pixels or fix "
                "the env's rgb_array renderer."
            )
        return resize(frame[:, :, :3], self.size)

    def __getstate__(self) -> dict:
        """The state to pickle (env snapshots): the classic-control renderers' pygame surfaces
        and clock cannot be pickled; they are dropped (set to ``None``), and the next render
        makes them again, as it does at an env's first render."""
        base = self.env.unwrapped
        for name, value in list(vars(base).items()):
            if type(value).__module__.split(".")[0] == "pygame":
                setattr(base, name, None)
        return self.__dict__


def resize(frame: np.ndarray, size: int) -> np.ndarray:
    """``frame: [H, W, 3]`` ``uint8`` as ``[size, size, 3]`` by area averaging (rounded)."""
    if frame.shape[0] == size and frame.shape[1] == size:
        return np.ascontiguousarray(frame, dtype=np.uint8)
    x = torch.as_tensor(np.ascontiguousarray(frame)).permute(2, 0, 1)[None].to(torch.float32)
    out = nn.functional.adaptive_avg_pool2d(x, (size, size))[0].permute(1, 2, 0)
    return out.round().clamp(0, 255).to(torch.uint8).numpy()


class FrameStack(gym.Wrapper):
    """The last ``n`` observations, oldest first: HWC images stacked along the channels
    (``[H, W, n * C]``), flat vectors concatenated (``[n * D]``). A reset fills the stack with the
    episode's first observation."""

    def __init__(self, env: gym.Env, n: int) -> None:
        super().__init__(env)
        if n < 1:
            raise HelmsmanError(f"frame_stack must be at least 1 (1: no stacking), got {n}; give "
                                "--frame-stack 3 to stack three frames.")
        space = env.observation_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) not in (1, 3):
            raise HelmsmanError(f"--frame-stack stacks Box observations of one or three axes, "
                                f"not {space}; drop --frame-stack.")
        self.n = n
        self.frames: collections.deque[np.ndarray] = collections.deque(maxlen=n)
        tile = (1, 1, n) if len(space.shape) == 3 else (n,)
        self.observation_space = gym.spaces.Box(np.tile(space.low, tile), np.tile(space.high, tile),
                                                dtype=space.dtype)

    def _stacked(self) -> np.ndarray:
        return np.concatenate(list(self.frames), axis=-1)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(**kwargs)
        for _ in range(self.n):
            self.frames.append(obs)
        return self._stacked(), info

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.frames.append(obs)
        return self._stacked(), reward, terminated, truncated, info


class FlatPixels(gym.ObservationWrapper):
    """An image observation as one flat ``uint8`` vector in its own (H, W, C) order: the form
    helmsman's buffers, collector, evaluation and export take; ``shape`` keeps the frame's."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.shape = tuple(env.observation_space.shape or ())
        self.observation_space = gym.spaces.Box(0, 255, (int(np.prod(self.shape)),), np.uint8)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return np.asarray(observation, dtype=np.uint8).reshape(-1)


PIXELS_KEY, STATE_KEY = "pixels", "state"
"""The keys of a ``--pixels keep-state`` observation."""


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

    def observation(  # type: ignore[override]  # the frames' array, now a Dict beside the state
        self, observation: Any
    ) -> dict[str, np.ndarray]:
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


def wrap(env: gym.Env, ref: Any) -> gym.Env:
    """``env`` with the repeat, pixel and stack wrappers that ``ref`` (an
    :class:`~helmsman.training.envs.EnvRef`) asks for, in the order of this module's docstring."""
    if ref.action_repeat != 1:
        env = ActionRepeat(env, ref.action_repeat)
    if ref.pixels == "on":
        env = PixelObservation(env, ref.pixels_size)
    elif ref.pixels == "keep-state":  # a Dict, flattened by EnvRef.make as every Dict is
        env = PixelsAndState(env, ref.pixels_size)
    if ref.frame_stack != 1:
        dict_obs = isinstance(env.observation_space, gym.spaces.Dict)
        env = (DictFrameStack if dict_obs else FrameStack)(env, ref.frame_stack)
    if ref.pixels == "on":
        env = FlatPixels(env)
    return env


# -- the networks' side ------------------------------------------------------------------------
def frame_shape(cfg: Any) -> tuple[int, int, int] | None:
    """The HWC shape of a pixel run's stacked frames (``None`` without ``--pixels``, and for
    ``--pixels keep-state``, whose frames are a key of a multi-input layout)."""
    if getattr(cfg, "pixels", "off") != "on":
        return None
    return (cfg.pixels_size, cfg.pixels_size, 3 * cfg.frame_stack)


def has_images(cfg: Any) -> bool:
    """Whether a run's networks encode images (``--pixels``, or a ``Dict`` with image keys)."""
    layout = input_layout(cfg)
    return frame_shape(cfg) is not None or (layout is not None and layout.has_images)


def frames_only(cfg: Any) -> bool:
    """Whether a run's observation is all ``uint8`` pixels (``--pixels on``, or a ``Dict`` of
    image keys alone, an image ``Box`` among them), which a rollout can store as ``uint8``."""
    layout = input_layout(cfg)
    return frame_shape(cfg) is not None or (layout is not None and layout.images_only)


MIN_FRAME_SIDE = {"drq": 15, "nature": 36}
"""The smallest frame side each image encoder's convolutions take."""


def check_image_sizes(cfg: Any) -> None:
    """One sentence when a run's frames (``--pixels``, or a ``Dict``'s image keys) are too small
    for its image encoder's convolutions. Each encoder is tried once, under a forked RNG, so the
    run's random draws are those it would make without the check."""
    layout = input_layout(cfg)
    shapes = [(k.shape, k.axes) for k in layout.keys if k.kind == "image"] if layout else []
    shape = frame_shape(cfg)
    if shape is not None:
        shapes.append((shape, "hwc"))
    from helmsman.core.nets import IMAGE_ENCODERS

    kind = getattr(cfg, "image_encoder", "drq")
    for frames, axes in shapes:
        with torch.random.fork_rng(devices=[]):
            try:
                IMAGE_ENCODERS[kind](frames, axes)
            except ValueError:
                side = min(frames[1:] if axes == "chw" else frames[:2])
                other = "" if kind == "drq" else (
                    f", or choose --image-encoder drq ({MIN_FRAME_SIDE['drq']} or more)")
                raise HelmsmanError(
                    f"frames of {side} pixels (shape {tuple(frames)}) are too small for the "
                    f"{kind} image encoder, which needs {MIN_FRAME_SIDE.get(kind, '?')} or more; "
                    f"render larger frames (--pixels-size) or resize the env's images{other}."
                ) from None


class DetachedFeatures(nn.Module):
    """The actor's view of an encoder it shares with the critic: the features, detached. The
    actor's loss then never reaches the encoder, which the critic's loss alone trains (DrQ,
    SAC-AE: the actor's gradient through the encoder hurts learning); a policy rebuilt on its own
    (load, export) holds its encoder here the same way, under the same names."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner
        self.out_dim = int(cast(int, inner.out_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.inner(obs).detach()


def pixel_encoder(cfg: Any) -> Any:
    """The encoder factory of a pixel run's critics (DrQ's encoder on the stacked frames; a
    multi-input run's one encoder per key, :mod:`helmsman.training.multi_input`), or ``None``
    without ``--pixels`` or image keys."""
    multi = encoder_factory(cfg)
    if multi is not None:
        return multi
    shape = frame_shape(cfg)
    if shape is None:
        return None
    from helmsman.core.nets import image_encoder

    kind = getattr(cfg, "image_encoder", "drq")
    return image_encoder(gym.spaces.Box(0, 255, shape, np.uint8), kind)


class OwnHead(nn.Module):
    """The actor's view of an image encoder it shares with the critic, as DrQ and SAC-AE build it:
    the encoder's convolutions, detached, then the actor's own projection ``head`` (a fresh copy
    of the encoder's: linear, LayerNorm, tanh), which the actor's loss trains (``--actor-head
    own``). Only the critic's loss trains the convolutions."""

    def __init__(self, inner: nn.Module, head: nn.Module) -> None:
        super().__init__()
        self.inner, self.head = inner, head
        self.out_dim = int(cast(int, inner.out_dim))

    def convolved(self, obs: torch.Tensor) -> torch.Tensor:
        """``[B, flat]``: the shared convolutions' output at ``obs``, with their gradient."""
        return cast(Any, self.inner).convolved(obs)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.convolved(obs).detach())


def fresh_head(encoder: nn.Module) -> nn.Module:
    """A copy of ``encoder.head`` with parameters drawn afresh (an independent initialization)."""
    import copy

    head = copy.deepcopy(cast(Any, encoder).head)
    for layer in head.modules():
        if hasattr(layer, "reset_parameters"):
            layer.reset_parameters()
    return head


def actor_encoder(cfg: Any, shared: nn.Module | None = None) -> Any:
    """The encoder factory of a pixel (or multi-input) run's actor: the critic's encoder
    ``shared``, detached (:class:`DetachedFeatures`), or its convolutions detached through the
    actor's own projection (:class:`OwnHead`, ``--actor-head own``); a fresh encoder in the same
    wrapper where there is no critic (a policy rebuilt from a checkpoint). ``None`` without
    ``--pixels`` or image keys."""
    factory = pixel_encoder(cfg)
    if factory is None:
        return None
    own = getattr(cfg, "actor_head", "shared") == "own"

    def make(obs_dim: int) -> nn.Module:
        inner = shared if shared is not None else factory(obs_dim)
        return OwnHead(inner, fresh_head(inner)) if own else DetachedFeatures(inner)

    return make


def actor_and_critic(make_actor: Callable[[Any], Actor], make_critic: Callable[[Any], Critic],
                     cfg: Any, encoder: EncoderFactory | None = None) -> tuple[Actor, Critic]:
    """An off-policy run's actor and critic, each made by its ``make_*(encoder)``.

    From pixels or image keys (DrQ, Kostrikov et al. 2020; SAC-AE, Yarats et al. 2019) the critic
    is made first, with :func:`pixel_encoder`'s encoder, and that encoder is the actor's too, read
    detached (:func:`actor_encoder`): only the critic's loss trains it. Otherwise the actor is made
    first, then the critic, each with ``encoder`` (None: flat observations or ``cfg.encoder``)."""
    if encoder is None and pixel_encoder(cfg) is not None:
        critic = make_critic(pixel_encoder(cfg))
        return make_actor(actor_encoder(cfg, cast(Any, critic).encoder)), critic
    return make_actor(encoder), make_critic(encoder)


def encoded_once(actor: nn.Module, critic: nn.Module,
                 obs: torch.Tensor) -> tuple[Observations, Observations]:
    """``(the actor's input, the critic's input)`` for an actor objective at ``obs``. Where the
    actor reads the critic's encoder (a pixel or multi-input run), the encoder runs once,
    detached, and both read its features (:class:`~helmsman.core.nets.Encoded`): the numbers
    they would each compute, in one pass instead of two. With the actor's own projection
    (:class:`OwnHead`) the convolutions run once, the actor's head reads them and the critic's
    head reads them without gradient (its input does not depend on the actor). ``obs`` for both
    otherwise."""
    encoder = getattr(critic, "encoder", None)
    trunk = getattr(actor, "trunk", None) or getattr(actor, "net", None)
    mine = getattr(trunk, "encoder", None)
    if encoder is None or not isinstance(mine, DetachedFeatures | OwnHead) or \
            mine.inner is not encoder:
        return obs, obs
    if isinstance(mine, OwnHead):
        convolved = mine.convolved(obs).detach()
        with torch.no_grad():
            critic_view = Encoded(cast(Any, encoder).head(convolved))
        return Encoded(mine.head(convolved)), critic_view
    seen = Encoded(encoder(obs).detach())
    return seen, seen


def random_shift(obs: torch.Tensor, shape: tuple[int, ...],
                 generator: torch.Generator | None = None) -> torch.Tensor:
    """DrQ's augmentation of flat HWC frames ``obs: [B, H * W * C]``: each frame shifted by its own
    random integer offset in ``-4..4`` pixels along each axis, the border replicated into the
    gap (pad 4 by replication, crop back at a random offset: the same pixels, so ``uint8``
    frames stay ``uint8``). The offsets come from torch's generator (the global one by default,
    which a checkpoint stores: resume stays exact).

    On a GPU the crop is one gather by clamped indices; on a CPU the batch is padded once and
    each frame's crop copied as a block, which gives the same frames 3-4x faster (the gather
    moves 9 bytes at a time: 26 ms against 7 ms for 256 stacks of 84x84x9 on 2 cores)."""
    b = obs.shape[0]
    frames = obs.reshape(b, *shape)
    drawn = torch.randint(0, 2 * SHIFT_PAD + 1, (b, 2), generator=generator, device=obs.device)
    crop = block_crops if obs.device.type == "cpu" else gathered_crops
    return crop(frames, drawn).reshape(b, -1)


def block_crops(frames: torch.Tensor, corners: torch.Tensor) -> torch.Tensor:
    """``frames: [B, H, W, C]`` padded by :data:`SHIFT_PAD` (the border replicated) and each
    cropped back to ``H x W`` from its corner ``corners[i] = (row, col)`` in the padded frame,
    one block copy a frame."""
    b, h, w, _ = frames.shape
    pad = SHIFT_PAD
    rows = torch.cat([frames[:, :1].expand(-1, pad, -1, -1), frames,
                      frames[:, -1:].expand(-1, pad, -1, -1)], 1)
    padded = torch.cat([rows[:, :, :1].expand(-1, -1, pad, -1), rows,
                        rows[:, :, -1:].expand(-1, -1, pad, -1)], 2)
    out = torch.empty_like(frames)
    for i, (dy, dx) in enumerate(corners.tolist()):
        out[i] = padded[i, dy:dy + h, dx:dx + w]
    return out


def gathered_crops(frames: torch.Tensor, corners: torch.Tensor) -> torch.Tensor:
    """:func:`block_crops`' frames as one gather by clamped indices (one kernel on a GPU)."""
    b, h, w, _ = frames.shape
    offsets = corners - SHIFT_PAD
    rows = (torch.arange(h, device=frames.device) + offsets[:, :1]).clamp(0, h - 1)  # [B, H]
    cols = (torch.arange(w, device=frames.device) + offsets[:, 1:]).clamp(0, w - 1)  # [B, W]
    batch = torch.arange(b, device=frames.device)[:, None, None]
    return frames[batch, rows[:, :, None], cols[:, None, :]]


def augment_batch(batch: Any, cfg: Any) -> Any:
    """``batch`` with :func:`random_shift` applied to ``obs`` and ``next_obs`` (independent
    offsets) where ``cfg.augment == "shift"``; the batch itself otherwise. With DrQ's
    ``augment_m`` or ``augment_k`` above 1 (SAC's ``--augment-m``, ``--augment-k``), ``obs`` holds
    ``M`` shifted copies of the batch's observations, one after the other (``[M * B, ...]``), and
    ``next_obs`` ``K`` copies; the other fields keep their ``B`` rows (:func:`copies`)."""
    if getattr(cfg, "augment", "none") != "shift":
        return batch
    import functools

    layout, shape = input_layout(cfg), frame_shape(cfg)
    shift: Callable[[torch.Tensor], torch.Tensor]
    if layout is not None:  # each image key shifted, the vector keys as they are
        shift = functools.partial(shift_images, layout=layout)
    else:
        assert shape is not None  # --augment shift is refused without --pixels
        shift = functools.partial(random_shift, shape=shape)
    m, k = getattr(cfg, "augment_m", 1), getattr(cfg, "augment_k", 1)
    obs = [shift(batch.obs) for _ in range(m)]  # in this order: K = M = 1 draws as before
    next_obs = [shift(batch.next_obs) for _ in range(k)]
    return batch._replace(obs=obs[0] if m == 1 else torch.cat(obs),
                          next_obs=next_obs[0] if k == 1 else torch.cat(next_obs))


def copies(batch: Any) -> tuple[int, int]:
    """``(M, K)``: the augmented copies of ``obs`` and of ``next_obs`` that
    :func:`augment_batch` stacked in ``batch`` (``(1, 1)`` for any other batch)."""
    rows = len(batch.reward)
    return len(batch.obs) // rows, len(batch.next_obs) // rows


# -- multi-input runs (a Dict with image keys, --pixels keep-state) ----------------------------
def input_layout(cfg: Any) -> InputLayout | None:
    """The multi-input layout ``cfg`` records (``None`` without one)."""
    texts = getattr(cfg, "obs_layout", ())
    return InputLayout.parse(texts) if texts else None


def encoder_factory(cfg: Any) -> EncoderFactory | None:
    """The multi-input encoder factory of a run with a layout (``None`` without one)."""
    layout = input_layout(cfg)
    if layout is None:
        return None
    return multi_input_encoder(layout, getattr(cfg, "image_encoder", "drq"))


def shift_images(obs: torch.Tensor, layout: InputLayout,
                 generator: torch.Generator | None = None) -> torch.Tensor:
    """DrQ's random shift (:func:`random_shift`) of each image key of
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
