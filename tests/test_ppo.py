"""Tests for PPO (:mod:`helmsman.algos.ppo`): the ratio, the loss, the CLI, and a short learning
run."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import run_cli

import helmsman
import helmsman.training.metrics
from helmsman.algos import ppo
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.onpolicy import ActorCritic, RolloutBatch
from helmsman.training.runs import RunDir


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def record_losses(monkeypatch):
    calls = []
    inner = ppo.ppo_loss

    def spy(agent, mb, cfg):
        loss, info = inner(agent, mb, cfg)
        calls.append(info)
        return loss, info

    monkeypatch.setattr(ppo, "ppo_loss", spy)
    return calls


@pytest.mark.parametrize(
    "dist,squash,norm_obs",
    [("gaussian", False, False), ("gaussian", True, True), ("beta", False, True)],
)
def test_ratio_is_exactly_one_on_the_first_minibatch(monkeypatch, tmp_path, dist, squash, norm_obs):
    calls = record_losses(monkeypatch)
    cfg = ppo.SPEC.make_config("InvertedPendulum-v5", None, run_dir=str(tmp_path / "r"), steps=128,
                               num_envs=2, n_steps=64, batch_size=32, n_epochs=2, hidden=(16, 16),
                               squash=squash, dist=dist, norm_obs=norm_obs, eval_every=10**6,
                               eval_episodes=1, progress=False, tensorboard=False)
    ppo.SPEC.train(cfg)
    assert len(calls) == 2 * 4  # 2 epochs of 128 / 32 minibatches
    first = calls[0]
    # Same parameters, same samples: 1 up to float32 rounding (a [N, D] matmul at collection, a
    # [batch, D] one here: a few ulp in log pi, about 1e-6 measured on HalfCheetah).
    assert float(first["train/ratio_max_dev"]) <= 1e-5
    assert float(first["train/clip_fraction"]) == 0.0
    assert abs(float(first["train/approx_kl"])) <= 1e-6
    assert float(calls[-1]["train/ratio_max_dev"]) > 1e-6  # later minibatches see a moved policy


def test_clipped_surrogate_and_value_clipping():
    cfg = ppo.SPEC.make_config("Pendulum-v1", None, hidden=(8,), clip_value=True, norm_adv=False)
    torch.manual_seed(0)
    agent = ActorCritic(3, 1, np.array([-2.0]), np.array([2.0]), cfg)
    obs = torch.randn(16, 3)
    with torch.no_grad():
        dist = agent.actor.dist(obs)
        sample = dist.sample()
        value = agent.value(obs)
    # old log-probs 1 nat higher than now: ratio e^-1 < 1 - clip for every sample
    batch = RolloutBatch(
        obs, sample, dist.log_prob(sample) + 1.0, value + 10.0, torch.ones(16), value + 20.0
    )
    loss, info = ppo.ppo_loss(agent, batch, cfg)
    assert float(info["train/clip_fraction"]) == 1.0
    # positive advantages, ratio below 1 - eps: min(r A, clip(r) A) = r A, unclipped
    torch.testing.assert_close(info["train/policy_loss"],
                               -torch.tensor(np.exp(-1.0), dtype=torch.float32), rtol=1e-5,
                               atol=1e-6)
    # the value may move at most clip_coef from old value (+10), so the clipped error (20 - 10.2)
    # counts
    assert float(info["train/value_loss"]) >= (20.0 - 10.0 - cfg.clip_coef) ** 2 - 1e-3


def test_target_kl_stops_the_epochs_early(tmp_path):
    cfg = ppo.SPEC.make_config("Pendulum-v1", None, run_dir=str(tmp_path / "r"), steps=64,
                               num_envs=1, n_steps=64, batch_size=16, n_epochs=50, hidden=(8,),
                               target_kl=1e-9, lr=1e-2, eval_every=10**6, eval_episodes=1,
                               progress=False, tensorboard=False)
    run = ppo.SPEC.train(cfg)
    epochs = helmsman.training.metrics.read_metrics(run.run_dir)["train/epochs"]
    assert epochs[-1][1] < 50


def test_lr_anneals_linearly(tmp_path):
    cfg = ppo.SPEC.make_config("Pendulum-v1", None, run_dir=str(tmp_path / "r"), steps=256,
                               num_envs=2, n_steps=32, hidden=(8,), n_epochs=1, log_every=1,
                               eval_every=10**6, eval_episodes=1, progress=False, tensorboard=False)
    lrs = [
        v
        for _, v in helmsman.training.metrics.read_metrics(ppo.SPEC.train(cfg).run_dir)[
            "train/learning_rate"
        ]
    ]
    np.testing.assert_allclose(lrs, [3e-4 * (1 - i / 4) for i in range(4)], rtol=1e-5)


def test_presets():
    assert ppo.SPEC.make_config("HalfCheetah-v5").norm_obs  # mujoco preset
    cheetah = ppo.SPEC.make_config("HalfCheetah-v5")
    assert (cheetah.n_steps, cheetah.batch_size, cheetah.n_epochs, cheetah.lr) == (
        2048,
        64,
        10,
        3e-4,
    )
    assert (cheetah.gamma, cheetah.gae_lambda, cheetah.clip_coef) == (0.99, 0.95, 0.2)
    assert ppo.SPEC.default_preset("InvertedPendulum-v5") == "invertedpendulum"
    assert (
        ppo.SPEC.make_config("Pendulum-v1", learning_rate=1e-3).lr == 1e-3
    )  # the old name still reads
    with pytest.raises(helmsman.HelmsmanError, match="unknown PPO setting"):
        ppo.SPEC.make_config("Pendulum-v1", learning_rat=1.0)
    with pytest.raises(helmsman.HelmsmanError, match="invalid PPO config"):
        ppo.SPEC.train(replace(ppo.SPEC.make_config("Pendulum-v1"), clip_coef=0.0))


def test_cli_train_and_evaluate_ppo(tmp_path):
    run_dir = tmp_path / "run"
    proc = run_cli("train", "ppo", "--env", "InvertedPendulum-v5", "--num-envs", "2", "--n-steps",
                   "32", "--steps", "128", "--batch-size", "32", "--n-epochs", "1", "--hidden", "8",
                   "8", "--eval-every", "128", "--eval-episodes", "1", "--run-dir", str(run_dir),
                   "--no-progress", "--no-tensorboard", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "Trained InvertedPendulum-v5 for 128 steps" in proc.stdout
    cfg = json.loads(RunDir(run_dir).config.read_text())["config"]
    assert (cfg["num_envs"], cfg["n_steps"], cfg["norm_obs"]) == (
        2,
        32,
        True,
    )  # flags over the preset
    assert load_checkpoint(RunDir(run_dir).last)["loop"]["step"] == 128
    proc = run_cli("evaluate", str(run_dir), "--episodes", "2", "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (
        result["algo"] == "ppo"
        and result["episodes"] == 2
        and result["env_id"] == "InvertedPendulum-v5"
    )
    proc = run_cli("train", "ppo", "--help")
    assert proc.returncode == 0 and "--clip-coef" in proc.stdout and "--num-envs" in proc.stdout


@pytest.mark.slow
def test_ppo_learns_inverted_pendulum(tmp_path):
    # The InvertedPendulum preset, 32x32 networks, 10,240 steps: about 20 s on 2 busy cores with one
    # torch thread. Measured over seeds 0-2 the final evaluation is 187, 173 and 164; the initial
    # (zero-mean) policy scores about 22.
    run = helmsman.train("ppo", "InvertedPendulum-v5", steps=10_240, seed=0,
                         run_dir=str(tmp_path / "r"), hidden=(32, 32), eval_every=5_120,
                         eval_episodes=5, tensorboard=False, threads=1)
    curve = run.metrics()["eval/return"]
    assert curve[-1][1] > 100, curve
    loaded = helmsman.load(run.run_dir)
    assert loaded.evaluate(episodes=3, seed=123)["mean_return"] > 100


@pytest.mark.slow
def test_ppo_with_a_beta_policy_learns_inverted_pendulum(tmp_path):
    # The Gaussian test's settings with --dist beta: 30-45 s on 2 busy cores (its log-density costs
    # about 4x the Gaussian's per minibatch on CPU). Measured over seeds 0-2 the evaluations at
    # 5,120 and 10,240 steps are (116, 260), (111, 397) and (393, 549); the initial policy scores
    # about 25 deterministically and 4 sampled.
    run = helmsman.train("ppo", "InvertedPendulum-v5", steps=10_240, seed=0,
                         run_dir=str(tmp_path / "r"), dist="beta", hidden=(32, 32),
                         eval_every=5_120, eval_episodes=5, tensorboard=False, threads=1)
    curve = run.metrics()["eval/return"]
    assert curve[-1][1] > 150, curve
    assert (
        run.metrics()["train/log_std_mean"][-1][1] < run.metrics()["train/log_std_mean"][0][1]
    )  # it sharpens
    loaded = helmsman.load(run.run_dir)
    assert type(loaded.policy).__name__ == "BetaActor"
    assert loaded.evaluate(episodes=3, seed=123)["mean_return"] > 150
