"""Watch a trained policy: deterministic episodes, their returns, and optionally an MP4.

Episodes follow each other in one video; frames, the writer and the episode loop are those of
:mod:`helmsman.training.video`, which ``--video-every`` records with while training too (MuJoCo
renders through EGL unless ``MUJOCO_GL`` is set).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from helmsman.errors import HelmsmanError
from helmsman.training.envs import EnvRef, Trust
from helmsman.training.video import (
    INSTALL_VIDEO,
    VideoWriter,
    env_fps,
    offscreen_rendering,
    record_episode,
    render_frame,
    require_imageio,
)

_render = render_frame  # its name before it moved to helmsman.training.video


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


def enjoy(run_dir: str | Path, episodes: int = 1, video: str | Path | None = None, seed: int = 0,
          checkpoint: str = "best", fps: float | None = None,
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
    imageio = require_imageio() if video is not None else None
    if video is not None:
        offscreen_rendering()  # before any env exists: the backend is chosen by the first renderer
    run = load(run_dir, checkpoint, trust_env_code=trust_env_code)
    run.check_env()
    ref = with_filter(EnvRef.of(run.env or run.env_id), action_filter)
    env = ref.make(render_mode="rgb_array" if video is not None else None)
    recorder: VideoWriter | None = None
    if video is not None:
        fps = float(fps) if fps is not None else env_fps(env)
        recorder = VideoWriter(imageio, Path(video), fps, env, run.env_id)
    returns: list[float] = []
    lengths: list[int] = []
    try:
        for i in range(episodes):
            ep_return, length = record_episode(env, run, seed + i, recorder)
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


__all__ = ["INSTALL_VIDEO", "EnjoyResult", "describe", "enjoy"]
