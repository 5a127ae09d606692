"""The DeepMind Control Suite through Shimmy (issue 43, item 2): ``--env dm_control/...`` from
states and from pixels, and one sentence where the extra is missing."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

import helmsman
from helmsman.errors import HelmsmanError
from helmsman.training import envs
from helmsman.training.runs import RunDir

ENV = "dm_control/cartpole-swingup-v0"
SMALL = dict(learning_starts=50, batch_size=32, hidden=(32, 32), eval_every=10_000,
             eval_episodes=1, threads=1, buffer_size=1_000, progress=False, tensorboard=False)
needs_dmc = pytest.mark.skipif(
    importlib.util.find_spec("shimmy") is None or importlib.util.find_spec("dm_control") is None,
    reason="the dmc extra (shimmy, dm_control) is not installed")


@needs_dmc
def test_a_control_suite_task_is_a_gymnasium_env_with_its_dict_laid_out_flat():
    env = envs.make_env(ENV)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"position", "velocity"}  # the raw env: a Dict of vectors
    assert env.action_space.shape == (1,)
    env.close()


@needs_dmc
def test_sac_trains_on_a_control_suite_task_from_states(tmp_path):
    result = helmsman.train("sac", ENV, steps=120, run_dir=str(tmp_path / "states"), **SMALL)
    assert result.step == 120
    cfg = json.loads(RunDir(tmp_path / "states").config.read_text())
    assert cfg["config"]["env"] == ENV
    policy = helmsman.load(tmp_path / "states").policy
    action = policy.act(np.zeros(5, dtype=np.float32))  # position 3 + velocity 2
    assert action.shape == (1,) and -1.0 <= float(action[0]) <= 1.0


@needs_dmc
def test_sac_trains_on_a_control_suite_task_from_pixels(tmp_path):
    result = helmsman.train("sac", ENV, steps=80, run_dir=str(tmp_path / "pixels"),
                            pixels="on", pixels_size=32, frame_stack=2, action_repeat=4,
                            augment="shift", **SMALL)
    assert result.step == 80
    run = helmsman.load(tmp_path / "pixels")
    frames = np.zeros((32, 32, 6), dtype=np.uint8)  # 2 stacked RGB frames, HWC
    assert run.act(frames).shape == (1,)  # one frame as the camera gives it
    assert run.act(frames[None].repeat(3, 0)).shape == (3, 1)  # a batch of them
    assert run.act(frames.reshape(-1)).shape == (1,)  # or flattened
    with pytest.raises(HelmsmanError, match=r"takes an observation of shape \(32, 32, 6\)"):
        run.act(np.zeros((32, 32, 3), dtype=np.uint8))


def test_a_control_suite_id_without_the_extra_is_one_sentence(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name in ("shimmy", "dm_control") else real(name))
    monkeypatch.setattr(envs, "register_known_providers", lambda: None)
    monkeypatch.setattr(envs.gym, "registry", {})
    with pytest.raises(HelmsmanError, match=r"needs Shimmy and dm_control: pip install "
                                            r"'helmsman\[dmc\]'"):
        envs.make_env("dm_control/walker-walk-v0")


@needs_dmc
def test_pixels_render_square_at_the_pixel_size_from_camera_0():
    ref = envs.EnvRef(ENV, pixels="on", pixels_size=40)
    assert ref.dmc_render() == {"render_kwargs": {"height": 40, "width": 40, "camera_id": 0}}
    env = ref.make()
    env.reset(seed=0)
    assert env.unwrapped.render().shape == (40, 40, 3)  # no resize: the suite renders 40x40
    env.close()
    assert envs.EnvRef(ENV).dmc_render() == {}  # states: no renderer settings
    own = envs.EnvRef(ENV, kwargs=("render_kwargs={'height': 64, 'width': 64}",), pixels="on")
    assert own.dmc_render() == {}  # the user's own render_kwargs win
    assert envs.EnvRef("dm_control/quadruped-walk-v0", pixels="on").dmc_render()[
        "render_kwargs"]["camera_id"] == 2


def test_the_drq_preset_sets_the_action_repeat_per_task():
    sac = helmsman.algos.get("sac")
    for task, repeat in [("cartpole-swingup", 8), ("cheetah-run", 4), ("walker-walk", 2)]:
        cfg = sac.make_config(f"dm_control/{task}-v0", "drq")
        assert (cfg.action_repeat, cfg.pixels, cfg.frame_stack, cfg.augment) == (
            repeat, "on", 3, "shift")
    given = sac.make_config("dm_control/cartpole-swingup-v0", "drq", action_repeat=2)
    assert given.action_repeat == 2  # a flag wins over the preset
