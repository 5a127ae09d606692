"""A2C: Stable-Baselines3's defaults, its loss and its one step per rollout, and that it learns."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import torch

from helmsman.algos import ALGORITHMS, a2c
from helmsman.tools.cli import main
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.envs import make_env
from helmsman.training.evaluation import evaluate_policy
from helmsman.training.metrics import read_metrics
from helmsman.training.onpolicy import ActorCritic, RolloutBatch
from helmsman.training.runs import RunDir

SPEC = ALGORITHMS["a2c"]


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def test_the_defaults_are_sb3s():
    sb3 = pytest.importorskip("stable_baselines3")
    theirs = {k: p.default for k, p in inspect.signature(sb3.A2C.__init__).parameters.items()}
    cfg = SPEC.make_config("InvertedPendulum-v5")
    ours = dict(learning_rate=cfg.lr, n_steps=cfg.n_steps, gamma=cfg.gamma,
                gae_lambda=cfg.gae_lambda, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef,
                max_grad_norm=cfg.max_grad_norm, rms_prop_eps=cfg.rms_prop_eps,
                use_rms_prop=cfg.use_rms_prop, normalize_advantage=cfg.norm_adv)
    assert ours == {k: theirs[k] for k in ours}
    assert cfg.hidden == (64, 64) and cfg.init_log_std == 0.0 and cfg.lr_schedule == "constant"


def test_one_rmsprop_for_both_networks():
    cfg = SPEC.make_config("Pendulum-v1", hidden=(8,))
    agent = ActorCritic(3, 1, np.array([-2.0]), np.array([2.0]), cfg)
    opt = a2c.make_optimizers(agent, cfg)["model"]
    assert isinstance(opt, torch.optim.RMSprop)
    group = opt.param_groups[0]
    assert (group["lr"], group["alpha"], group["eps"], group["momentum"]) == (7e-4, 0.99, 1e-5, 0)
    assert {id(p) for p in group["params"]} == {id(p) for p in agent.parameters()}
    adam = a2c.make_optimizers(agent, SPEC.make_config("Pendulum-v1", use_rms_prop=False))
    assert isinstance(adam["model"], torch.optim.Adam)


def batch(agent: ActorCritic, advantage: torch.Tensor, returns: torch.Tensor) -> RolloutBatch:
    torch.manual_seed(0)
    obs = torch.randn(len(advantage), 3)
    with torch.no_grad():
        dist = agent.actor.dist(obs)
        sample = dist.sample()
        log_prob = agent.actor.log_prob(dist, sample)
        value = agent.value(obs)
    return RolloutBatch(obs, sample, log_prob, value, advantage, returns)


def test_the_loss_is_the_score_function_plus_the_value_regression():
    cfg = SPEC.make_config("Pendulum-v1", hidden=(8,))
    agent = ActorCritic(3, 1, np.array([-2.0]), np.array([2.0]), cfg)
    b = batch(agent, torch.zeros(6), torch.randn(6))
    # no advantage: the policy gets no gradient, the value network that of vf_coef * MSE
    loss, info = a2c.a2c_loss(agent, b, cfg)
    loss.backward()
    assert all(p.grad is None or not p.grad.any() for p in agent.actor.parameters())
    grads = [p.grad.clone() for p in agent.critic.parameters()]
    agent.zero_grad()
    (0.5 * (agent.value(b.obs) - b.returns).square().mean()).backward()
    for g, p in zip(grads, agent.critic.parameters(), strict=True):
        torch.testing.assert_close(g, p.grad)
    # collected by the same parameters: the KL estimate is 0 up to rounding
    assert abs(float(info["train/approx_kl"])) < 1e-6
    # with advantages: the policy part is -E[log pi A], here computed from the distribution
    agent.zero_grad()
    adv = torch.linspace(-1.0, 1.0, 6)
    b = b._replace(advantage=adv)
    expected = -(agent.actor.log_prob(agent.actor.dist(b.obs), b.sample) * adv).mean()
    torch.testing.assert_close(a2c.a2c_loss(agent, b, cfg)[1]["train/policy_loss"],
                               expected.detach())


def test_one_gradient_step_per_rollout(tmp_path):
    cfg = SPEC.make_config("Pendulum-v1", run_dir=str(tmp_path / "r"), steps=200, num_envs=4,
                           hidden=(8,), eval_every=10**6, eval_episodes=1, progress=False,
                           tensorboard=False)
    SPEC.train(cfg)
    state = load_checkpoint(RunDir(tmp_path / "r").last)["optimizers"]["model"]["state"]
    assert {float(s["step"]) for s in state.values()} == {200 / (5 * 4)}


def test_a2c_is_listed_and_has_its_flags(capsys):
    assert main(["train", "--help"]) == 0
    assert "a2c" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["train", "a2c", "--help"])
    text = capsys.readouterr().out
    assert all(f in text for f in ("--use-rms-prop", "--rms-prop-eps", "--vf-coef", "--n-steps"))


def test_a2c_learns_inverted_pendulum(tmp_path):
    """Eight envs of SB3's default A2C: 16k steps lift the deterministic return far above what the
    untrained policy of the same seed balances."""
    cfg = SPEC.make_config("InvertedPendulum-v5", None, run_dir=str(tmp_path / "r"),
                           steps=16_000, num_envs=8, eval_every=4_000, eval_episodes=5,
                           progress=False, tensorboard=False, threads=1)
    env = make_env(cfg.env)
    torch.manual_seed(cfg.seed)
    untrained = SPEC.make_policy(4, 1, env.action_space.low, env.action_space.high, cfg).eval()
    before = evaluate_policy(untrained, env, 5, 1_000_000)["mean_return"]
    SPEC.train(cfg)
    curve = [v for _, v in read_metrics(tmp_path / "r")["eval/return"]]
    assert curve[-1] >= max(50.0, 2 * before), (before, curve)
