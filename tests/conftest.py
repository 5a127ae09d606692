"""Shared test helpers: small custom Gymnasium envs, tiny SAC configs, a CLI runner.

The custom envs are registered when this module is imported. The CLI subprocess tests that need
them import this module first (``cli(..., test_envs=True)``), so the real ``helmsman.tools.cli``
entry point sees them too.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

TESTS_DIR = Path(__file__).resolve().parent

# -- parallel workers (pytest-xdist, pyproject's addopts) -----------------------------------------
# The files whose tests start a local Ray: they share a worker, so that two Ray heads never start
# at once on the same machine.
RAY_MODULES = {"test_sweep", "test_tune"}
if os.environ.get("PYTEST_XDIST_WORKER"):
    # A worker shares the cores with the others: one OpenMP thread each (spin-waiting threads on a
    # busy core make torch many times slower), for the CLI subprocesses the tests start too.
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_collection_modifyitems(config, items):
    """Group the tests by module for ``--dist loadgroup``: a module's fixtures are made once, on
    one worker (the Ray modules share theirs, see :data:`RAY_MODULES`). The Ray group, the longest,
    goes first, so that it does not run alone at the end."""
    groups = {item: "ray" if item.path.stem in RAY_MODULES else item.path.stem for item in items}
    items.sort(key=lambda item: groups[item] != "ray")  # stable: the rest keep their order
    for item in items:
        item.add_marker(pytest.mark.xdist_group(groups[item]))


INF_BOUNDS_ID = "HelmsmanTestInfBounds-v0"
NAN_BOUNDS_ID = "HelmsmanTestNaNBounds-v0"
NAN_OBS_ID = "HelmsmanTestNaNObs-v0"
INF_OBS_ID = "HelmsmanTestInfObs-v0"
NAN_REWARD_ID = "HelmsmanTestNaNReward-v0"
INF_REWARD_ID = "HelmsmanTestInfReward-v0"
NO_RENDER_MODE_ID = "HelmsmanTestNoRenderMode-v0"
BAD_STEP = 50  # the env step (counted from 1) at which the non-finite envs misbehave


class BoundsEnv(gym.Env):
    """A 2-D action env whose action bounds are infinite (``kind="inf"``) or contain NaN."""

    def __init__(self, kind: str = "inf", render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        if kind == "inf":
            self.action_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        else:
            # Box refuses NaN at construction; a space edited afterwards is what a user may hold.
            self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
            self.action_space.low[0] = np.nan

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(3, np.float32), {}

    def step(self, action):
        return np.zeros(3, np.float32), 0.0, False, False, {}


class NonFiniteEnv(gym.Env):
    """A smooth 1-D control task that returns a NaN/inf observation or reward at env step ``at``.

    Steps are counted over the env's lifetime (across resets), from 1.
    """

    def __init__(self, where: str = "observation", value: float = float("nan"), at: int = BAD_STEP,
                 render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.where, self.value, self.at = where, value, at
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
        self.count = 0
        self.state = np.zeros(3, np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-1.0, 1.0, 3).astype(np.float32)
        return self.state.copy(), {}

    def step(self, action):
        self.count += 1
        a = float(np.asarray(action).reshape(-1)[0])
        self.state = (0.9 * self.state + 0.1 * a).astype(np.float32)
        obs, reward = self.state.copy(), -float(np.square(self.state).sum())
        if self.count == self.at:
            if self.where == "observation":
                obs[1] = self.value
            else:
                reward = self.value
        return obs, reward, False, False, {}


class NoRenderModeEnv(NonFiniteEnv):
    """A well-behaved env whose constructor takes no ``render_mode`` (plain ``gym.make`` is
    fine)."""

    def __init__(self) -> None:
        super().__init__(at=-1)


def register_test_envs() -> None:
    specs = {
        INF_BOUNDS_ID: (BoundsEnv, dict(kind="inf")),
        NAN_BOUNDS_ID: (BoundsEnv, dict(kind="nan")),
        NAN_OBS_ID: (NonFiniteEnv, dict(where="observation", value=float("nan"))),
        INF_OBS_ID: (NonFiniteEnv, dict(where="observation", value=float("inf"))),
        NAN_REWARD_ID: (NonFiniteEnv, dict(where="reward", value=float("nan"))),
        INF_REWARD_ID: (NonFiniteEnv, dict(where="reward", value=float("-inf"))),
        NO_RENDER_MODE_ID: (NoRenderModeEnv, {}),
    }
    for env_id, (cls, kwargs) in specs.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=cls, kwargs=kwargs, max_episode_steps=200)


register_test_envs()


# --compile auto stays eager in the suite (and its CLI subprocesses): long runs cut early must not
# compile; tests/test_compile_auto.py unsets it
os.environ.setdefault("HELMSMAN_COMPILE_AUTO", "eager")


# -- tiny configs -------------------------------------------------------------------------------
SMALL = dict(learning_starts=200, eval_every=300, eval_episodes=1, log_every=100, hidden=(32, 32),
             batch_size=64, progress=False, tensorboard=False, seed=0)


def small_config(env: str, run_dir: str | os.PathLike, **overrides):
    """A tiny SAC config (no preset) for ``env`` writing into ``run_dir``."""
    from helmsman.algos.sac import SPEC

    return SPEC.make_config(env, None, run_dir=str(run_dir), **{**SMALL, **overrides})


# -- the CLI in a subprocess ----------------------------------------------------------------------
PRELOAD = (
    "import runpy, sys; sys.path.insert(0, {tests!r}); import conftest; "
    "sys.argv = ['helmsman', *sys.argv[1:]]; runpy.run_module('helmsman.tools.cli', "
    "run_name='__main__')"
)


def assert_same_run(a: str | os.PathLike, b: str | os.PathLike) -> tuple[dict, dict]:
    """Runs ``a`` (uninterrupted) and ``b`` (cut and resumed) have the same metrics (times aside)
    and the same final networks; returns ``a``'s metrics and last checkpoint."""
    import torch

    from helmsman.training.checkpoints import load_checkpoint
    from helmsman.training.metrics import read_metrics
    from helmsman.training.runs import RunDir

    ma, mb = ({k: v for k, v in read_metrics(p).items() if not k.startswith("time/")}
              for p in (a, b))
    assert ma == mb
    la, lb = load_checkpoint(RunDir(a).last), load_checkpoint(RunDir(b).last)
    for key, value in la["agent"].items():
        assert torch.equal(value, lb["agent"][key]), key
    return ma, la


def run_cli(
    *args: str, cwd: str | os.PathLike | None = None, test_envs: bool = False, timeout: float = 120
) -> subprocess.CompletedProcess:
    """``python -m helmsman.tools.cli ARGS`` (after registering the test envs when asked)."""
    if test_envs:
        cmd = [sys.executable, "-c", PRELOAD.format(tests=str(TESTS_DIR)), *args]
    else:
        cmd = [sys.executable, "-m", "helmsman.tools.cli", *args]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)


def assert_clean_error(
    proc: subprocess.CompletedProcess, *words: str, code: int | None = None
) -> None:
    """A non-zero exit with ``words`` on stderr and no traceback."""
    assert proc.returncode != 0, proc
    if code is not None:
        assert proc.returncode == code, proc
    assert "Traceback" not in proc.stderr, proc.stderr
    for word in words:
        assert word.lower() in proc.stderr.lower(), (word, proc.stderr)


# -- one small trained Pendulum run, shared (copy it before changing anything)
# ----------------------
@pytest.fixture(scope="session")
def pendulum_trained(tmp_path_factory):
    """``helmsman.train`` of 400 Pendulum steps with TensorBoard on: the returned Run."""
    from helmsman import train

    run_dir = tmp_path_factory.mktemp("shared") / "pendulum"
    return train("sac", "Pendulum-v1", steps=400, preset=None, run_dir=str(run_dir),
                 **{**SMALL, "tensorboard": True})


@pytest.fixture(scope="session")
def pendulum_run(pendulum_trained) -> Path:
    """The shared run folder: do not change it (use ``pendulum_copy``)."""
    return Path(pendulum_trained.run_dir)


@pytest.fixture
def pendulum_copy(pendulum_run, tmp_path) -> Path:
    """A private copy of the shared Pendulum run folder."""
    dst = tmp_path / "pendulum-copy"
    shutil.copytree(pendulum_run, dst)
    return dst
