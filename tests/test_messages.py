"""Issue 42's messages: a config file beside the same flag, Ctrl-C while imports run, a resume
horizon below the step reached, the advice after a first checkpoint that failed to write, the
Python API's bad names and shapes, and env code that fails: one sentence each, nothing lost."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from conftest import assert_clean_error, run_cli

from helmsman.tools.cli import main
from helmsman.training.runs import RunDir

TINY = ["--learning-starts", "50", "--hidden", "8", "--batch-size", "16", "--eval-every", "100",
        "--eval-episodes", "1", "--log-every", "50", "--checkpoint-every", "100",
        "--no-progress", "--no-tensorboard", "--threads", "1"]


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


# -- item 9: a config file's env and preset give way to the flags --------------------------------
def test_flags_win_over_the_env_and_preset_of_a_config_file(tmp_path):
    file = tmp_path / "best.toml"
    file.write_text('algo = "sac"\nenv = "Pendulum-v1"\npreset = "none"\nsteps = 100\n')
    run = RunDir(tmp_path / "r")
    assert main(["train", "sac", "--config", str(file), "--env", "MountainCarContinuous-v0",
                 "--preset", "none", *TINY, "--run-dir", str(run.path)]) == 0
    config = json.loads(run.config.read_text())["config"]
    assert (config["env"], config["steps"]) == ("MountainCarContinuous-v0", 100)


# -- item 13: Ctrl-C while the command's imports run ----------------------------------------------
# The console script's two lines, with a Ctrl-C as torch starts to load.
CTRL_C_IN_IMPORTS = """
import sys

class CtrlC:
    def find_spec(self, name, path=None, target=None):
        if name == "torch":
            raise KeyboardInterrupt

sys.meta_path.insert(0, CtrlC())
from helmsman.tools.cli import main
sys.exit(main(["train", "sac", "--env", "Pendulum-v1", "--steps", "10"]))
"""


def test_ctrl_c_while_imports_run_is_one_line():
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", CTRL_C_IN_IMPORTS], capture_output=True,
                          text=True, timeout=120)
    assert (proc.returncode, proc.stderr) == (130, "interrupted.\n"), proc.stderr


# -- item 14: a resume horizon below the step reached ---------------------------------------------
def test_a_resume_below_the_step_reached_is_refused_and_config_json_kept(tmp_path):
    run = RunDir(tmp_path / "r")
    assert main(["train", "sac", "--env", "Pendulum-v1", "--preset", "none", "--steps", "200",
                 *TINY, "--run-dir", str(run.path)]) == 0
    config, last = run.config.read_bytes(), run.last.read_bytes()
    proc = run_cli("train", "--resume", str(run.path), "--steps", "100", "--no-progress")
    assert_clean_error(proc, "already reached step 200", "--steps 200 or more", code=1)
    assert len(proc.stderr.strip().splitlines()) == 1
    assert (run.config.read_bytes(), run.last.read_bytes()) == (config, last)


# -- item 11: the first checkpoint fails to write -------------------------------------------------
def test_a_first_checkpoint_that_fails_to_write_leaves_a_folder_the_same_command_restarts(
        tmp_path):
    import resource
    import subprocess
    import sys

    def limit() -> None:  # ulimit -f 16: config.json and metrics.csv fit, a checkpoint does not
        resource.setrlimit(resource.RLIMIT_FSIZE, (16 * 1024, 16 * 1024))

    run = RunDir(tmp_path / "r")
    command = [sys.executable, "-m", "helmsman.tools.cli", "train", "sac", "--env", "Pendulum-v1",
               "--preset", "none", "--steps", "200", "--buffer-size", "5000", *TINY,
               "--run-dir", str(run.path)]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=120, preexec_fn=limit)
    assert_clean_error(proc, "could not write the checkpoint", "before the run's first checkpoint",
                       "run the same command again", code=1)
    assert not run.path.exists()  # the folder it made is gone, as a failed start's is
    proc = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and run.last.is_file(), proc.stderr


# -- item 15: the Python API's bad names and shapes, an env kwarg without a value ----------------
def test_load_refuses_an_unknown_checkpoint_name(pendulum_run):
    import helmsman
    from helmsman.errors import HelmsmanError

    with pytest.raises(HelmsmanError, match="unknown checkpoint 'middle'; choose 'best' or 'last'"):
        helmsman.load(pendulum_run, "middle")


def test_act_with_the_wrong_observation_shape_names_the_expected_one(pendulum_trained,
                                                                     pendulum_run):
    import numpy as np

    import helmsman
    from helmsman.errors import HelmsmanError

    for run in (pendulum_trained, helmsman.load(pendulum_run)):  # trained here, and loaded
        assert run.act(np.zeros(3)).shape == (1,) and run.act(np.zeros((4, 3))).shape == (4, 1)
        with pytest.raises(HelmsmanError, match=r"shape \(3,\) .* \(B, 3\) .* got shape \(2,\)"):
            run.act(np.zeros(2))
    with pytest.raises(HelmsmanError, match=r"got shape \(1, 1, 3\)"):
        helmsman.load(pendulum_run).act(np.zeros((1, 1, 3)))


def test_an_env_kwarg_without_a_value_is_refused_with_the_fix(tmp_path, capsys):
    assert main(["train", "sac", "--env", "Pendulum-v1", "--env-kwargs", "g=", "--steps", "10",
                 "--run-dir", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    assert "--env-kwargs 'g=' gives 'g' no value; write g=VALUE" in err, err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("algo, flags, words", [
    ("td3", ["--recurrent", "lstm"], "--recurrent is a flag of recurrent policies, which td3 "
                                     "does not have; train them with ppo or sac"),
    ("ppo", ["--burn-in", "4"], "--burn-in is a flag of sac, not of ppo"),
    ("td3", ["--n-epochs", "3"], "--n-epochs is a flag of ppo, not of td3"),
    ("ppo", ["--utd-ratio=2"], "--utd-ratio is a flag of"),
    ("td3", ["--no-gsde"], "--gsde is a flag of"),
])
def test_a_flag_of_another_algorithm_is_refused_naming_the_ones_that_take_it(
        algo, flags, words, tmp_path, capsys):
    assert main(["train", algo, "--env", "Pendulum-v1", *flags, "--steps", "10",
                 "--run-dir", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1, err
    assert not (tmp_path / "r").exists()


# -- item 10: env code that fails -----------------------------------------------------------------
class StepFails(gym.Env):
    """A Pendulum-sized env whose ``step`` raises at its ``at``-th call."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, at: int = 30) -> None:
        self.at, self.count = at, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(3, np.float32), {}

    def step(self, action):
        self.count += 1
        if self.count == self.at:
            raise ValueError("the sensor is lost")
        return np.zeros(3, np.float32), 0.0, False, False, {}


STEP_FAILS = "HelmsmanTestStepFails-v0"
if STEP_FAILS not in gym.registry:
    gym.register(STEP_FAILS, entry_point=StepFails, max_episode_steps=50)


def error_of(argv: list[str], capsys) -> str:
    """The one line ``helmsman ARGV`` prints on stderr, with its exit status 1."""
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), err
    return err


def test_an_env_module_that_raises_on_import_is_one_sentence(tmp_path, monkeypatch, capsys):
    (tmp_path / "broken_env_module42.py").write_text("raise RuntimeError('no licence server')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    run = tmp_path / "r"
    err = error_of(["train", "sac", "--env", "broken_env_module42:Thing-v0", *TINY,
                    "--run-dir", str(run)], capsys)
    assert "'broken_env_module42'" in err and "RuntimeError: no licence server" in err, err
    assert not run.exists()
    err = error_of(["tune", "sac", "--env", "broken_env_module42:Thing-v0", "--trials", "2",
                    "--steps", "100", "--out", str(tmp_path / "tune")], capsys)
    assert "'broken_env_module42'" in err and "RuntimeError: no licence server" in err, err
    assert not (tmp_path / "tune").exists()


def test_an_env_factory_that_returns_no_env_is_one_sentence(tmp_path, monkeypatch, capsys):
    (tmp_path / "factory_module42.py").write_text("def make(**kwargs):\n    return 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    run = tmp_path / "r"
    err = error_of(["train", "sac", "--env", "Thing", "--env-factory", "factory_module42:make",
                    *TINY, "--run-dir", str(run)], capsys)
    assert "'factory_module42:make' returned int, not a Gymnasium env" in err, err
    assert not run.exists()


def test_an_env_whose_step_raises_is_one_sentence_and_leaves_no_half_made_folder(tmp_path,
                                                                                  capsys):
    run = RunDir(tmp_path / "r")
    argv = ["train", "sac", "--env", STEP_FAILS, "--preset", "none", "--steps", "200", *TINY,
            "--run-dir", str(run.path)]
    err = error_of(argv, capsys)
    assert f"{STEP_FAILS}'s step raised ValueError: the sensor is lost" in err, err
    assert "run the same command again" in err and not run.path.exists()
    # a folder the user made stays, emptied of the run's files, so the same command starts again
    run.path.mkdir()
    assert "run the same command again" in error_of(argv, capsys)
    assert run.path.is_dir() and not run.run_files()


def test_a_broken_env_snapshot_on_a_plain_resume_is_one_sentence(pendulum_copy, capsys):
    from helmsman.training.checkpoints import load_checkpoint, save_checkpoint

    run = RunDir(pendulum_copy)
    ckpt = load_checkpoint(run.last)
    ckpt["envs"] = [b"not a pickle"]
    save_checkpoint(run.last, {k: v for k, v in ckpt.items() if k != "format"})
    config, last = run.config.read_bytes(), run.last.read_bytes()
    err = error_of(["train", "--resume", str(run.path), "--steps", "450", "--no-progress"], capsys)
    assert "env snapshot" in err and "--no-env-snapshot" in err, err
    assert (run.config.read_bytes(), run.last.read_bytes()) == (config, last)
