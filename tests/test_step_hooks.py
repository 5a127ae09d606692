"""The ``on_step`` and ``on_rollout_end`` hooks: called once per env step and once per collection
by both loops, able to stop a run, and free when no callback has them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import helmsman
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import RunDir

OFF = dict(preset=None, learning_starts=50, hidden=(16, 16), batch_size=32, eval_every=100,
           eval_episodes=1, log_every=50, checkpoint_every=100, tensorboard=False, threads=1)
ON = dict(preset=None, n_steps=32, hidden=(16, 16), batch_size=32, n_epochs=1, eval_every=128,
          eval_episodes=1, log_every=64, checkpoint_every=128, tensorboard=False, threads=1)


class Recorder:
    """Every call of the two hooks, with what they were given."""

    def __init__(self) -> None:
        self.steps: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
        self.rollouts: list[tuple[int, dict[str, float]]] = []
        self.episodes = 0

    def on_step(self, step, transitions):
        self.steps.append((step, transitions.reward.copy(), transitions.terminated.copy(),
                           transitions.truncated.copy()))

    def on_rollout_end(self, step, stats):
        self.rollouts.append((step, dict(stats)))


def _train(algo, run_dir, steps, **overrides):
    base = OFF if algo == "sac" else ON
    return helmsman.train(algo, "Pendulum-v1", steps=steps, run_dir=str(run_dir),
                          **{**base, **overrides})


def test_off_policy_calls_on_step_and_on_rollout_end_once_per_env_step(tmp_path):
    recorder = Recorder()
    run = _train("sac", tmp_path / "r", 400, num_envs=2, callbacks=[recorder])
    assert [s for s, *_ in recorder.steps] == list(range(2, 401, 2))
    assert all(r.shape == (2,) and t.dtype == bool for _, r, t, _ in recorder.steps)
    assert [s for s, _ in recorder.rollouts] == list(range(2, 401, 2))
    assert all(st["rollout/transitions"] == 2.0 for _, st in recorder.rollouts)
    for (_, reward, *_), (_, stats) in zip(recorder.steps, recorder.rollouts, strict=True):
        assert stats["rollout/reward_mean"] == pytest.approx(float(np.mean(reward)))
    ended = sum(int(np.sum(t | u)) for _, _, t, u in recorder.steps)
    assert ended == len(read_metrics(run.run_dir)["rollout/ep_return"]) == 2  # 200 steps each
    assert sum(st["rollout/episodes"] for _, st in recorder.rollouts) == ended


def test_on_policy_calls_on_rollout_end_once_per_rollout(tmp_path):
    recorder = Recorder()
    run = _train("ppo", tmp_path / "r", 400, num_envs=2, callbacks=[recorder])
    assert [s for s, *_ in recorder.steps] == list(range(2, 401, 2))
    sizes = [st["rollout/transitions"] for _, st in recorder.rollouts]
    assert sizes == [64.0] * 6 + [16.0]  # six full rollouts of 32 x 2, then the last 16
    assert [s for s, _ in recorder.rollouts] == [64, 128, 192, 256, 320, 384, 400]
    episodes = len(read_metrics(run.run_dir)["rollout/ep_return"])
    assert sum(st["rollout/episodes"] for _, st in recorder.rollouts) == episodes == 2
    assert all(np.isfinite(list(st.values())).all() for _, st in recorder.rollouts)


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_on_step_returning_true_stops_the_run_resumably(algo, tmp_path):
    class StopAt:
        def on_step(self, step, transitions):
            return step >= 90

    run = _train(algo, tmp_path / "r", 300, callbacks=[StopAt()])
    assert run.interrupted and run.step == 90 and run.stopped_by == "StopAt.on_step"
    assert run.stop_reason == "StopAt.on_step returned True"
    assert load_checkpoint(RunDir(run.run_dir).last)["loop"]["step"] == 90
    resumed = helmsman.train(algo, resume=True, run_dir=str(run.run_dir))
    assert resumed.step == 300 and not resumed.interrupted


def test_on_rollout_end_returning_true_stops_after_that_rollouts_update(tmp_path):
    class Once:
        def on_rollout_end(self, step, stats):
            return True

    run = _train("ppo", tmp_path / "r", 300, callbacks=[Once()])
    assert run.step == 32 and run.stopped_by == "Once.on_rollout_end"
    ckpt = load_checkpoint(RunDir(run.run_dir).last)
    assert ckpt["buffer"]["pos"] == 0  # the rollout was learnt from before the stop


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_hooks_change_nothing_of_the_run(algo, tmp_path):
    """A run with callbacks that only look equals one without: the hooks draw no random number
    and leave the loop's order alone."""
    plain = _train(algo, tmp_path / "plain", 200)
    hooked = _train(algo, tmp_path / "hooked", 200, callbacks=[Recorder()])
    a = load_checkpoint(RunDir(plain.run_dir).last)["agent"]
    b = load_checkpoint(RunDir(hooked.run_dir).last)["agent"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_without_hooks_the_session_finds_none(tmp_path, monkeypatch):
    """No callback has them: the session's hook lists are empty, so the loops never call in."""
    from helmsman.training import lifecycle

    calls = []
    monkeypatch.setattr(lifecycle.Session, "step_end", lambda self, t: calls.append("step"))
    monkeypatch.setattr(lifecycle.Session, "rollout_end", lambda self, s: calls.append("roll"))

    class OnlyLogs:
        def on_log(self, step, metrics):
            pass

    _train("sac", tmp_path / "off", 100, callbacks=[OnlyLogs()])
    _train("ppo", tmp_path / "on", 64)
    assert calls == []
