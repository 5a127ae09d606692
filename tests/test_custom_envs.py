"""The user's own task: an env from their package on the CLI (``module:EnvId``, ``--env-kwargs``),
an env instance (wrapped) or a factory from Python; every later command rebuilds it from the run
(once the user trusts the code the run names: tests/test_trust.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import TESTS_DIR, assert_clean_error

import helmsman
from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.runs import RunDir

TINY = [
    "--preset",
    "none",
    "--learning-starts",
    "50",
    "--hidden",
    "16",
    "16",
    "--batch-size",
    "32",
    "--eval-every",
    "100",
    "--eval-episodes",
    "2",
    "--no-progress",
    "--no-tensorboard",
    "--threads",
    "1",
]
SMALL = dict(preset=None, learning_starts=50, hidden=(16, 16), batch_size=32, eval_every=100,
             eval_episodes=2, tensorboard=False, threads=1)


def cli(*args: str, tmp_path: Path) -> subprocess.CompletedProcess:
    """The CLI as a user runs it: their package on PYTHONPATH, nothing of the test suite
    imported."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(TESTS_DIR), os.environ.get("PYTHONPATH", "")]),
    }
    return subprocess.run([sys.executable, "-m", "helmsman.tools.cli", *args], capture_output=True,
                          text=True, cwd=tmp_path, env=env, timeout=180)


def test_an_env_of_the_users_package_works_in_every_command(tmp_path):
    run = tmp_path / "drive"
    trained = cli("train", "sac", "--env", "custom_envs:HelmsmanDrive-v0", "--env-kwargs",
                  "target=0.5", "gain=0.25", "--steps", "200", "--run-dir", str(run), *TINY,
                  tmp_path=tmp_path)
    assert trained.returncode == 0, trained.stderr
    config = json.loads(RunDir(run).config.read_text())["config"]
    assert (config["env"], config["env_kwargs"]) == (
        "custom_envs:HelmsmanDrive-v0",
        ["target=0.5", "gain=0.25"],
    )
    evaluated = cli(
        "evaluate", str(run), "--episodes", "2", "--json", "--env", "custom_envs:HelmsmanDrive-v0",
        tmp_path=tmp_path,
    )
    assert evaluated.returncode == 0, evaluated.stderr
    assert json.loads(evaluated.stdout)["mean_length"] == 30
    exported = cli("export", str(run), "--format", "torchscript", tmp_path=tmp_path)
    assert exported.returncode == 0, exported.stderr
    resumed = cli(
        "train", "--resume", str(run), "--steps", "300", "--no-progress", "--trust-env-code",
        tmp_path=tmp_path,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert load_checkpoint(RunDir(run).last)["loop"]["step"] == 300
    enjoyed = cli("enjoy", str(run), "--trust-env-code", tmp_path=tmp_path)
    assert enjoyed.returncode == 0, enjoyed.stderr
    # the env kwargs reached the env: observations carry the target
    sys.path.insert(0, str(TESTS_DIR))
    loaded = helmsman.load(run)
    env = loaded.env.make()
    assert env.reset(seed=0)[0][1] == pytest.approx(0.5)


def test_an_unregistered_id_names_the_module_form(tmp_path):
    result = cli(
        "train", "sac", "--env", "HelmsmanDrive-v0", "--steps", "10", *TINY, tmp_path=tmp_path
    )
    assert_clean_error(result, "not registered", "package.module:EnvId")
    result = cli(
        "train", "sac", "--env", "no_such_pkg:Drive-v0", "--steps", "10", *TINY, tmp_path=tmp_path
    )
    assert_clean_error(result, "cannot import", "no_such_pkg", "PYTHONPATH")
    result = cli("train", "sac", "--env", "custom_envs:HelmsmanDrive-v0", "--env-kwargs", "speed=3",
                 "--steps", "10", *TINY, tmp_path=tmp_path)
    assert_clean_error(result, "refused its arguments", "--env-kwargs")
    result = cli("train", "sac", "--env", "custom_envs:HelmsmanDrive-v0", "--env-kwargs", "3",
                 "--steps", "10", *TINY, tmp_path=tmp_path)
    assert_clean_error(result, "key=value")


def test_a_wrapped_env_instance_is_rebuilt_with_its_wrappers(tmp_path):
    wrapped = gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), -1.0, 1.0)
    run = helmsman.train("sac", wrapped, steps=200, run_dir=str(tmp_path / "r"), **SMALL)
    assert run.env_id == "Pendulum-v1"
    ckpt = load_checkpoint(RunDir(run.run_dir).last)
    assert ckpt["action_high"].tolist() == [1.0]  # the wrapper's bounds, not Pendulum's +-2
    loaded = helmsman.load(run.run_dir)
    assert isinstance(loaded.env.make(), gym.wrappers.RescaleAction)
    assert np.isfinite(loaded.evaluate(episodes=1)["mean_return"])
    resumed = helmsman.train("sac", resume=True, run_dir=run.run_dir, steps=250)
    assert resumed.step == 250


def test_a_factory_is_stored_by_its_import_path(tmp_path):
    import custom_envs

    run = helmsman.train(
        "sac", custom_envs.make_drive, steps=200, run_dir=str(tmp_path / "r"), **SMALL
    )
    config = json.loads(RunDir(run.run_dir).config.read_text())["config"]
    assert config["env_factory"] == "custom_envs:make_drive" and config["env"] == "Drive"
    assert run.evaluate(episodes=1)["mean_length"] == 30  # trained here: the caller named it
    loaded = helmsman.load(run.run_dir, trust_env_code=True)
    assert loaded.evaluate(episodes=1)["mean_length"] == 30
    with pytest.raises(HelmsmanError, match="lambda, a local function"):
        helmsman.train(
            "sac", lambda: custom_envs.make_drive(), steps=10, run_dir=str(tmp_path / "l"), **SMALL
        )
    assert not (tmp_path / "l").exists()
