"""``helmsman check-env``: each broken rule is found and said in one sentence with its fix, the
other checks still pass, good envs pass all (exit 0), and the env flags are those of train."""

from __future__ import annotations

import os

import broken_envs  # noqa: F401 - registers the Broken*-v0 envs
import custom_envs  # noqa: F401 - registers HelmsmanDrive-v0 and HelmsmanReach-v0
import pytest
from conftest import INF_BOUNDS_ID, NAN_OBS_ID, NAN_REWARD_ID

from helmsman.errors import HelmsmanError
from helmsman.tools.check_env import check_env, describe
from helmsman.tools.cli import main
from helmsman.training.envs import EnvRef

os.environ.setdefault("MUJOCO_GL", "egl")
BASIC = {"action space", "observation space", "reset", "step", "observations", "rewards",
         "determinism"}


def one_sentence(text: str) -> bool:
    return text.endswith(".") and ". " not in text and "\n" not in text


@pytest.mark.parametrize("env,check,words", [
    ("BrokenNaNReward-v0", "rewards", ["the reward at env step 7 is nan", "finite rewards"]),
    (NAN_REWARD_ID, "rewards", ["the reward at env step 50 is nan"]),
    (NAN_OBS_ID, "observations", ["observation at env step 50 has non-finite values at indices "
                                  "[1]", "finite observations"]),
    ("BrokenWrongDtype-v0", "observations", ["dtype float64", "obs.astype(np.float32)"]),
    ("BrokenOutOfBounds-v0", "observations", ["outside the observation space", "bounds [-10, 10]",
                                              "widen"]),
    ("BrokenInfiniteBounds-v0", "action space", ["action bounds are infinite", "ClipAction"]),
    (INF_BOUNDS_ID, "action space", ["action bounds are infinite"]),
    ("BrokenIntegerActions-v0", "action space", ["dtype int64", "dtype=np.float32"]),
    ("BrokenRandomReset-v0", "determinism", ["reset(seed=0) twice gave different observations",
                                             "self.np_random"]),
    ("BrokenRandomStep-v0", "determinism", ["different trajectories from env step 1",
                                            "self.np_random"]),
    ("BrokenScalarComputeReward-v0", "goal env", ["returned shape ()", "not (300,)",
                                                  "vectorized"]),
    ("BrokenDisagreeingComputeReward-v0", "goal env", ["compute_reward gives -1 where step() "
                                                       "returned"]),
    ("BrokenNoDesiredGoal-v0", "goal env", ["achieved_goal but not desired_goal"]),
    ("BrokenDiscreteEntry-v0", "observation space", ["'mode' is a Discrete"]),
])
def test_each_broken_rule_is_one_finding_and_the_rest_pass(env, check, words):
    report = check_env(env)
    assert not report.ok
    (failed,) = report.failed  # that rule alone
    assert failed.check == check and one_sentence(failed.text), failed
    for word in words:
        assert word in failed.text, (word, failed.text)
    assert BASIC <= {f.check for f in report.findings}


@pytest.mark.parametrize("env,check,words", [
    ("BrokenOldReset-v0", "reset", ["reset() returned a value of type ndarray",
                                    "(observation, info)"]),
    ("BrokenFourTuple-v0", "step", ["step() returned a tuple of 4", "terminated, truncated"]),
])
def test_an_old_api_stops_the_checks_that_need_it(env, check, words):
    report = check_env(env)
    (failed,) = report.failed
    assert failed.check == check and one_sentence(failed.text)
    assert all(word in failed.text for word in words)
    # the checks that need a working reset and step are left out, not failed
    assert "determinism" not in {f.check for f in report.findings}


@pytest.mark.parametrize("env", ["BrokenFine-v0", "BrokenReach-v0", "Pendulum-v1",
                                 "HelmsmanReach-v0", "InvertedPendulum-v5"])
def test_good_envs_pass_every_check(env):
    report = check_env(env, steps=200)
    assert report.ok, describe(report)
    goal = "goal env" in {f.check for f in report.findings}
    assert goal == ("Reach" in env)  # the goal check runs for goal envs only
    assert describe(report).endswith(f"All {len(report.findings)} checks passed: {env} is ready "
                                     "for helmsman train.")


def test_render_is_checked_when_asked():
    pytest.importorskip("pygame")
    assert check_env("Pendulum-v1", steps=20, render=True).findings[-1].text == (
        "rgb_array frames of 500x500x3 uint8")
    (failed,) = check_env("BrokenFloatFrames-v0", steps=20, render=True).failed
    assert failed.check == "render" and "float32" in failed.text and "uint8" in failed.text
    (failed,) = check_env("HelmsmanDrive-v0", steps=20, render=True).failed
    assert failed.check == "render" and one_sentence(failed.text)
    assert "render" not in {f.check for f in check_env("BrokenFloatFrames-v0", steps=20).findings}


def test_the_cli_exits_0_when_all_pass_and_1_with_a_finding(capsys):
    assert main(["check-env", "Pendulum-v1", "--steps", "50"]) == 0
    out = capsys.readouterr()
    assert "ok    determinism:" in out.out and "All 7 checks passed" in out.out and not out.err
    assert main(["check-env", "broken_envs:BrokenNaNReward-v0"]) == 1
    out = capsys.readouterr()
    assert "FAIL  rewards:" in out.out
    assert out.err.strip() == ("error: 1 of 7 checks failed for broken_envs:BrokenNaNReward-v0; "
                               "fix what they say before a long run.")


def test_the_env_flags_are_those_of_train(capsys):
    # --env-kwargs reach the constructor: a target outside the observation bounds is found
    assert main(["check-env", "custom_envs:HelmsmanDrive-v0", "--env-kwargs", "target=20.0"]) == 1
    assert "outside the observation space (index 1 is 20" in capsys.readouterr().out
    assert main(["check-env", "--env-factory", "broken_envs:make_fine", "--steps", "40"]) == 0
    assert "check-env broken_envs:make_fine" in capsys.readouterr().out
    assert check_env(EnvRef("HelmsmanDrive-v0", ("target=2.0",))).ok


@pytest.mark.parametrize("argv,words", [
    (["check-env"], ["needs an env", "--env-factory"]),
    (["check-env", "Pendulum-v9"], ["unknown environment id 'Pendulum-v9'", "Pendulum-v1"]),
    (["check-env", "no_such_module:Thing-v0"], ["cannot import the module of env"]),
    (["check-env", "Pendulum-v1", "--env-kwargs", "g="], ["gives 'g' no value"]),
    (["check-env", "Pendulum-v1", "--env-kwargs", "gravity=1", "bogus=2"], ["refused its "
                                                                           "arguments"]),
    (["check-env", "Pendulum-v1", "--steps", "0"], ["--steps must be at least 1"]),
])
def test_bad_input_is_one_sentence(argv, words, capsys):
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err
    for word in words:
        assert word in err, (word, err)


def test_a_constructor_that_raises_is_named():
    import gymnasium as gym

    class Raising(gym.Env):
        def __init__(self):
            raise RuntimeError("no licence file")

    if "BrokenRaising-v0" not in gym.registry:
        gym.register("BrokenRaising-v0", entry_point=Raising)
    with pytest.raises(HelmsmanError, match="raised RuntimeError: no licence file; fix its "):
        check_env("BrokenRaising-v0")
