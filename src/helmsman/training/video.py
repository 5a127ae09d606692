"""Videos of a policy: rendered frames, the MP4 writer, and the episode recorded while training.

Frames come from ``render_mode="rgb_array"`` (one after ``reset`` and one after every step, so an
episode of ``T`` steps gives ``T + 1`` frames) and are written with imageio, whose
``imageio-ffmpeg`` brings its own ffmpeg binary (the ``video`` extra). ``helmsman enjoy --video``
and ``--video-every`` both record through :class:`VideoWriter` and :func:`record_episode`.

MuJoCo renders offscreen through the OpenGL backend named by ``MUJOCO_GL``; EGL is the one that
works headless (no X display), so :func:`offscreen_rendering` makes it the default unless the
variable is already set (before the first renderer exists, which is when Gymnasium reads it).

:class:`TrainingVideo` (``--video-every STEPS``) records one deterministic evaluation episode at
the first evaluation at or after each multiple of ``STEPS``, on an env of its own built like the
evaluation env and reset with the evaluation's first seed, so the video shows the very episode that
evaluation began with. It draws from no random generator of the run: the env has its own, and the
torch and NumPy generators' states are put back after the episode, so a run trains the same with
videos as without and resumes exactly.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from helmsman.errors import HelmsmanError
from helmsman.training.envs import EnvRef
from helmsman.training.evaluation import clamp_to_space, start_episode

INSTALL_VIDEO = "pip install -e \".[video]\" (or pip install 'helmsman[video]')"
"""How to install the encoder, for messages."""

TENSORBOARD_GIF = (120, 160)
"""The most frames and the longest side in pixels of the GIF a video leaves in TensorBoard."""


class Actor(Protocol):
    """What a recorded policy offers (a helmsman policy, or a loaded :class:`~helmsman.api.Run`)."""

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray: ...


def offscreen_rendering() -> None:
    """Render headless, unless the process chose otherwise: MuJoCo through EGL (``MUJOCO_GL``),
    pygame (the classic-control renderers) with SDL's dummy video driver, which opens no window
    and needs no display (``SDL_VIDEODRIVER``)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def require_imageio() -> Any:
    """``imageio.v2``, once it is known that imageio-ffmpeg (its MP4 writer's ffmpeg) is there."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401 - the ffmpeg binary imageio writes MP4 with
    except ImportError as exc:
        raise HelmsmanError(
            f"writing a video needs imageio and imageio-ffmpeg ({exc.name} is missing); "
            f"install them with {INSTALL_VIDEO}."
        ) from None
    writer_log = logging.getLogger("imageio_ffmpeg")
    if _PADDING_NOTICE not in writer_log.filters:
        writer_log.addFilter(_PADDING_NOTICE)
    return imageio


def _padding_notice(record: logging.LogRecord) -> bool:
    """False for imageio-ffmpeg's warning that it pads frames to a multiple of 16 pixels, which
    :class:`VideoWriter` asks for (every video of a 500x500 env would print it)."""
    return "macro_block_size" not in record.getMessage()


_PADDING_NOTICE = _padding_notice


def call_render(env: gym.Env, env_id: str) -> Any:
    """``env.render()`` as the env returns it, with one-sentence errors for missing renderers."""
    try:
        return env.render()
    except gym.error.DependencyNotInstalled as exc:
        raise HelmsmanError(
            f"rendering {env_id} needs a package that is not installed: {exc}"
        ) from None
    except Exception as exc:
        if not hasattr(env.unwrapped, "mujoco_renderer"):
            raise
        # MuJoCo raises mujoco.FatalError or RuntimeError when no OpenGL context can be made.
        backend = os.environ.get("MUJOCO_GL", "unset")
        raise HelmsmanError(
            f"MuJoCo could not render {env_id} offscreen with MUJOCO_GL={backend} ({exc}); "
            "set MUJOCO_GL=egl (needs libEGL, as from libegl1) or MUJOCO_GL=osmesa "
            "(needs libosmesa6)."
        ) from None


def frame_problem(frame: Any, env_id: str, strict: bool = False) -> str | None:
    """Why ``frame`` (what ``render()`` returned) is not an RGB image ``[H, W, 3]``, or ``None``;
    ``strict`` also asks for dtype uint8 (a video casts other dtypes)."""
    if frame is None:
        return (f"{env_id} returned no frame from render(); it does not support "
                "render_mode='rgb_array'")
    shape = frame.shape if isinstance(frame, np.ndarray) else None
    if shape is None or len(shape) != 3 or shape[2] != 3:
        what = f"an array of shape {shape}" if isinstance(frame, np.ndarray) else type(frame)
        return (f"{env_id}'s render() returned {what}, not an RGB image of shape (H, W, 3); "
                "make render_mode='rgb_array' return one")
    if strict and frame.dtype != np.uint8:
        return (f"{env_id}'s render() returned a {frame.dtype} image; return dtype uint8 "
                "(0-255), as Gymnasium's rgb_array renderers do")
    return None


def render_frame(env: gym.Env, env_id: str) -> np.ndarray:
    """One RGB frame ``[H, W, 3]`` (uint8), or a one-sentence error."""
    frame = call_render(env, env_id)
    problem = frame_problem(frame, env_id)
    if problem is not None:
        raise HelmsmanError(problem + ".")
    return np.asarray(frame, dtype=np.uint8)


class VideoWriter:
    """The MP4 being written: a frame of ``env`` at each :meth:`record`."""

    def __init__(self, imageio: Any, path: Path, fps: float, env: gym.Env, env_id: str) -> None:
        self.imageio, self.path, self.fps, self.env, self.env_id = imageio, path, fps, env, env_id
        self.writer: Any = None
        self.frames = 0

    def record(self) -> None:
        frame = render_frame(self.env, self.env_id)
        if self.writer is None:  # only once a frame exists: a failed render leaves no empty file
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # libx264 + yuv420p plays everywhere; imageio pads frames to a multiple of 16 pixels.
            self.writer = self.imageio.get_writer(str(self.path), fps=self.fps, codec="libx264",
                                                  pixelformat="yuv420p")
        self.writer.append_data(frame)
        self.frames += 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def env_fps(env: gym.Env) -> float:
    """The env's ``render_fps`` (real time for MuJoCo), 30 where it names none."""
    return float(env.metadata.get("render_fps") or 30)


def record_episode(env: gym.Env, policy: Actor, seed: int,
                   video: VideoWriter | None) -> tuple[float, int]:
    """One deterministic episode from ``reset(seed=seed)``: ``(return, length)``, every frame to
    ``video`` (one after the reset and one after each step)."""
    obs, _ = env.reset(seed=seed)
    start_episode(policy)
    if video is not None:
        video.record()
    done, ep_return, length = False, 0.0, 0
    while not done:
        action = clamp_to_space(policy.act(obs, deterministic=True), env.action_space)
        obs, reward, terminated, truncated, _ = env.step(action)
        ep_return += float(reward)
        length += 1
        done = terminated or truncated
        if video is not None:
            video.record()
    return ep_return, length


def video_dir(run_path: Path) -> Path:
    """The folder of a run's training videos, ``RUN/videos``."""
    return Path(run_path) / "videos"


@dataclass(frozen=True)
class Recording:
    """One episode recorded while training: at which step, where, its return and frames."""

    step: int
    path: Path
    ep_return: float
    frames: int
    fps: float


class TrainingVideo:
    """``--video-every``: an env of its own (checked at the start) and the episodes it records."""

    def __init__(self, ref: EnvRef, every: int, seed: int, folder: Path, env_id: str) -> None:
        self.imageio = require_imageio()  # before any env: refused at the start, in one sentence
        offscreen_rendering()
        self.every, self.seed, self.folder, self.env_id = every, seed, folder, env_id
        self.env = self._open(ref)
        self.fps = env_fps(self.env)

    def _open(self, ref: EnvRef) -> gym.Env:
        """The env made with ``render_mode="rgb_array"``, one frame rendered: refused in one
        sentence before the run starts when it cannot give frames."""
        try:
            env = ref.make(render_mode="rgb_array")
        except Exception as exc:  # a constructor without render_mode, a checker's assertion
            raise self._refusal(str(exc).rstrip(".") if isinstance(exc, HelmsmanError)
                                else f"{type(exc).__name__}: {exc}") from None
        try:
            with _own_rngs():
                env.reset(seed=self.seed)
                frame = call_render(env, self.env_id)  # a missing renderer: its own sentence
            problem = frame_problem(frame, self.env_id)
        except HelmsmanError:
            env.close()
            raise
        except Exception as exc:
            env.close()
            raise self._refusal(f"render() raised {type(exc).__name__}: {exc}") from None
        if problem is not None:
            env.close()
            raise self._refusal(problem)
        return env

    def _refusal(self, why: str) -> HelmsmanError:
        return HelmsmanError(
            f"--video-every needs rgb_array frames of {self.env_id}, but {why}; train without "
            "--video-every, or let the env take render_mode='rgb_array' and return frames."
        )

    def due(self, previous: int, step: int) -> bool:
        """Whether an evaluation at ``step`` is the first at or after a multiple of ``every``
        since the one at ``previous``."""
        return step // self.every > previous // self.every

    def record(self, step: int, policy: Actor) -> Recording:
        """Record one episode to ``RUN/videos/step-NNNNNNNNN.mp4``."""
        path = self.folder / f"step-{step:09d}.mp4"
        writer = VideoWriter(self.imageio, path, self.fps, self.env, self.env_id)
        try:
            with _own_rngs():
                ep_return, _ = record_episode(self.env, policy, self.seed, writer)
        finally:
            writer.close()
        return Recording(step, path, ep_return, writer.frames, self.fps)

    def close(self) -> None:
        self.env.close()


class _own_rngs:  # noqa: N801 - used as a context manager, like torch.random.fork_rng
    """Put the torch (CPU and initialized CUDA) and NumPy global generators back as they were."""

    def __enter__(self) -> None:
        import torch

        self.torch = torch.get_rng_state()
        self.cuda = (torch.cuda.get_rng_state_all()
                     if torch.cuda.is_available() and torch.cuda.is_initialized() else None)
        self.numpy = np.random.get_state()

    def __exit__(self, *exc: Any) -> None:
        import torch

        torch.set_rng_state(self.torch)
        if self.cuda is not None:
            torch.cuda.set_rng_state_all(self.cuda)
        np.random.set_state(self.numpy)


def tensorboard_gif(path: Path, fps: float, frames: int) -> tuple[bytes, int, int]:
    """A small animated GIF of the MP4 at ``path`` (``frames`` long): at most
    :data:`TENSORBOARD_GIF` frames and pixels, frames and pixels strided evenly, read one frame at a
    time. Returns ``(gif bytes, height, width)``: what TensorBoard's image plugin plays, as
    ``add_video`` writes it, here without moviepy."""
    import io

    import imageio.v2 as imageio

    most_frames, most_pixels = TENSORBOARD_GIF
    stride = max(1, math.ceil(frames / most_frames))
    reader = imageio.get_reader(str(path))
    try:
        small: list[Any] = [f for i, f in enumerate(reader.iter_data()) if i % stride == 0]
    finally:
        reader.close()
    scale = max(1, math.ceil(max(small[0].shape[:2]) / most_pixels))
    small = [frame[::scale, ::scale] for frame in small]
    buf = io.BytesIO()
    imageio.mimwrite(buf, small, format="GIF", duration=1000.0 * stride / fps, loop=0)
    return buf.getvalue(), small[0].shape[0], small[0].shape[1]


__all__ = [
    "INSTALL_VIDEO",
    "Recording",
    "TrainingVideo",
    "VideoWriter",
    "call_render",
    "env_fps",
    "frame_problem",
    "offscreen_rendering",
    "record_episode",
    "render_frame",
    "require_imageio",
    "tensorboard_gif",
    "video_dir",
]
