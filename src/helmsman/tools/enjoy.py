"""Watch a trained policy: deterministic episodes, their returns, and optionally an MP4.

Frames come from ``render_mode="rgb_array"`` (one after ``reset`` and one after every step, so an
episode of ``T`` steps gives ``T + 1`` frames; episodes follow each other in one video) and are
written with imageio, whose ``imageio-ffmpeg`` brings its own ffmpeg binary.

MuJoCo renders offscreen through the OpenGL backend named by ``MUJOCO_GL``; EGL is the one that
works headless (no X display), so it is the default here unless the variable is already set.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from helmsman.errors import HelmsmanError
from helmsman.training.envs import EnvRef, Trust
from helmsman.training.evaluation import clamp_to_space

INSTALL_VIDEO = "pip install 'helmsman[video]'"


@dataclass(frozen=True)
class EnjoyResult:
    """Per-episode returns and lengths, and the video written (if any) with its frame count."""

    algo: str
    env_id: str
    step: int
    returns: list[float]
    lengths: list[int]
    video: Path | None = None
    frames: int = 0
    fps: float = 0.0


def _render(env: gym.Env, env_id: str) -> np.ndarray:
    """One RGB frame ``[H, W, 3]`` (uint8), with one-sentence errors for missing renderers."""
    try:
        frame = env.render()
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
    if frame is None:
        raise HelmsmanError(
            f"{env_id} returned no frame from render(); "
            "it does not support render_mode='rgb_array'."
        )
    return np.asarray(frame, dtype=np.uint8)


def _imageio() -> Any:
    """``imageio.v2``, once it is known that imageio-ffmpeg (its MP4 writer's ffmpeg) is there."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401 - the ffmpeg binary imageio writes MP4 with
    except ImportError as exc:
        raise HelmsmanError(
            f"writing a video needs imageio and imageio-ffmpeg ({exc.name} is missing); "
            f"install them with {INSTALL_VIDEO}."
        ) from None
    return imageio


def enjoy(run_dir: str | Path, episodes: int = 1, video: str | Path | None = None, seed: int = 0,
          checkpoint: Literal["best", "last"] = "best", fps: float | None = None,
          action_filter: str | None = None, trust_env_code: Trust = False) -> EnjoyResult:
    """Run ``episodes`` deterministic episodes (episode ``i`` from ``reset(seed=seed + i)``).

    With ``video``, every frame goes to that MP4 at ``fps`` (default: the env's ``render_fps``,
    which for MuJoCo envs is real time). The env code the run's config names (a factory, a
    ``module:``, an env spec's entry point) runs only with ``trust_env_code``
    (:data:`~helmsman.training.envs.Trust`).
    """
    from helmsman.api import load
    from helmsman.core.filters import with_filter

    if episodes < 1:
        raise HelmsmanError(f"episodes must be at least 1, got {episodes}.")
    if fps is not None and fps <= 0:
        raise HelmsmanError(f"fps must be positive, got {fps}.")
    imageio = _imageio() if video is not None else None
    if video is not None:
        # Before any env exists: the backend is chosen when the first MuJoCo renderer is made.
        os.environ.setdefault("MUJOCO_GL", "egl")
    run = load(run_dir, checkpoint, trust_env_code=trust_env_code)
    run.check_env()
    ref = with_filter(EnvRef.of(run.env or run.env_id), action_filter)
    env = ref.make(render_mode="rgb_array" if video is not None else None)
    recorder: _Video | None = None
    if video is not None:
        fps = float(fps if fps is not None else env.metadata.get("render_fps") or 30)
        recorder = _Video(imageio, Path(video), fps, env, run.env_id)
    returns: list[float] = []
    lengths: list[int] = []
    try:
        for i in range(episodes):
            ep_return, length = _episode(env, run, seed + i, recorder)
            returns.append(ep_return)
            lengths.append(length)
    finally:
        if recorder is not None:
            recorder.close()
        env.close()
    return EnjoyResult(
        algo=run.algo, env_id=run.env_id, step=run.step, returns=returns, lengths=lengths,
        video=Path(video) if video is not None else None,
        frames=recorder.frames if recorder is not None else 0, fps=fps or 0.0,
    )


class _Video:
    """The MP4 being written: a frame of ``env`` at each :meth:`record`."""

    def __init__(self, imageio: Any, path: Path, fps: float, env: gym.Env, env_id: str) -> None:
        self.imageio, self.path, self.fps, self.env, self.env_id = imageio, path, fps, env, env_id
        self.writer: Any = None
        self.frames = 0

    def record(self) -> None:
        frame = _render(self.env, self.env_id)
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


def _episode(env: gym.Env, run: Any, seed: int, video: _Video | None) -> tuple[float, int]:
    """One deterministic episode from ``reset(seed=seed)``: ``(return, length)``, every frame to
    ``video`` (one after the reset and one after each step)."""
    obs, _ = env.reset(seed=seed)
    if video is not None:
        video.record()
    done, ep_return, length = False, 0.0, 0
    while not done:
        action = clamp_to_space(run.act(obs, deterministic=True), env.action_space)
        obs, reward, terminated, truncated, _ = env.step(action)
        ep_return += float(reward)
        length += 1
        done = terminated or truncated
        if video is not None:
            video.record()
    return ep_return, length


def describe(result: EnjoyResult) -> str:
    """One line per episode, the mean, and the video written."""
    lines = [f"{result.algo.upper()} on {result.env_id} (step {result.step:,}), deterministic:"]
    lines += [
        f"  episode {i + 1}: return {r:.2f} over {n} steps"
        for i, (r, n) in enumerate(zip(result.returns, result.lengths, strict=True))
    ]
    if len(result.returns) > 1:
        lines.append(f"  mean return {np.mean(result.returns):.2f} +- {np.std(result.returns):.2f}")
    if result.video is not None:
        lines.append(f"Video: {result.video} ({result.frames} frames at {result.fps:g} fps).")
    return "\n".join(lines)


__all__ = ["EnjoyResult", "describe", "enjoy"]
