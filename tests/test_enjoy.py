"""Watching a policy (:mod:`helmsman.tools.enjoy`): returns per episode, and an MP4 read back."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import helmsman
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.tools.enjoy import _render, enjoy

# Headless MuJoCo renders through EGL only; it must be chosen before the first renderer exists.
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory) -> Path:
    """An (almost untrained) PPO policy on InvertedPendulum-v5: its episodes last ~20 steps."""
    run_dir = tmp_path_factory.mktemp("enjoy") / "ppo"
    helmsman.train("ppo", "InvertedPendulum-v5", steps=64, preset=None, n_steps=64, hidden=(8,),
                   run_dir=str(run_dir), progress=False, tensorboard=False, eval_every=64,
                   eval_episodes=1, threads=1)
    return run_dir


def test_video_of_one_episode(pendulum_run, tmp_path):
    import imageio.v2 as imageio

    video = tmp_path / "videos" / "episode.mp4"
    try:
        result = enjoy(pendulum_run, episodes=1, video=video)
    except HelmsmanError as exc:  # a machine without EGL (or OSMesa) cannot render MuJoCo offscreen
        if "could not render" in str(exc):
            pytest.skip(str(exc))
        raise
    assert video.exists() and video.stat().st_size > 0
    assert result.frames == result.lengths[0] + 1  # one frame after reset, one per step
    reader = imageio.get_reader(str(video))
    try:
        frames = list(reader.iter_data())  # list(reader) trips over its len() of inf
        fps = reader.get_meta_data()["fps"]
    finally:
        reader.close()
    assert len(frames) == result.frames
    assert frames[0].shape == (480, 480, 3) and frames[0].max() > 0  # not a black screen
    assert fps == result.fps == gym.make("InvertedPendulum-v5").metadata["render_fps"]


def test_returns_without_video_match_evaluate(pendulum_run, capsys):
    assert main(["enjoy", str(pendulum_run), "--episodes", "2", "--seed", "3"]) == 0
    printed = capsys.readouterr().out
    assert "episode 1: return" in printed and "episode 2: return" in printed
    result = enjoy(pendulum_run, episodes=2, seed=3)
    assert result.video is None and result.frames == 0
    expected = helmsman.load(pendulum_run).evaluate(episodes=2, seed=3)["returns"]
    assert result.returns == expected


def test_bad_input_is_one_sentence(pendulum_run, tmp_path, capsys):
    assert main(["enjoy", str(tmp_path / "missing")]) == 1
    assert main(["enjoy", str(pendulum_run), "--episodes", "0"]) == 1
    assert main(["enjoy", str(pendulum_run), "--video", str(tmp_path / "v.mp4"), "--fps", "0"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: ") for line in err)


def test_missing_video_package_names_the_extra(pendulum_run, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # `import imageio_ffmpeg` now fails
    with pytest.raises(HelmsmanError, match=r"helmsman\[video\]"):
        enjoy(pendulum_run, video=tmp_path / "v.mp4")
    assert not (tmp_path / "v.mp4").exists()


@pytest.mark.skipif(importlib.util.find_spec("pygame") is not None, reason="pygame is installed")
def test_missing_renderer_names_the_package():
    env = gym.make("Pendulum-v1", render_mode="rgb_array")
    env.reset(seed=0)
    with pytest.raises(HelmsmanError, match="pygame"):
        _render(env, "Pendulum-v1")
    env.close()
