"""Tests for SAC's losses and update step (:mod:`helmsman.algos.sac`).

Gradient isolation is checked on every parameter group, the Bellman target is read back out of
the critic loss's own gradient, and the Polyak step is compared against its formula.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from torch import nn

from helmsman.algos import maxent, sac
from helmsman.algos.maxent import alpha_loss
from helmsman.algos.sac import SACAgent, critic_loss
from helmsman.core.buffers import Batch
from helmsman.core.optim import Optimizers, make_adam
from helmsman.training.noise import NoiseBank, WhiteNoise
from helmsman.training.update import q_actor_loss

OBS_DIM, ACT_DIM = 3, 2
LOW, HIGH = np.array([-1.0, 0.0]), np.array([3.0, 0.5])


def make_agent(seed: int = 0, **overrides):
    cfg = sac.SPEC.make_config("Pendulum-v1", None, hidden=(32, 32), batch_size=64, **overrides)
    torch.manual_seed(seed)
    agent = SACAgent(OBS_DIM, ACT_DIM, LOW, HIGH, cfg)
    opt = Optimizers(
        actor=make_adam(agent.actor.parameters(), cfg.actor_lr),
        critic=make_adam(agent.critic.parameters(), cfg.critic_lr),
        alpha=make_adam([agent.log_alpha], cfg.alpha_lr) if cfg.alpha is None else None,
    )
    return agent, opt, cfg


def actor_loss(agent: SACAgent, obs: torch.Tensor, alpha: torch.Tensor):
    """SAC's actor loss as its update forms it (CAPS off), and its metrics."""
    result = q_actor_loss(sac.actor_objective(agent, obs, alpha))
    return result.loss, result.metrics()


def update(
    agent: SACAgent, opt: Optimizers, batch: Batch, cfg, target_entropy: float, index: int = 0
):  # noqa: ANN001
    """One eager SAC update, made from its one definition."""
    return sac.definition(agent, cfg, target_entropy).update(opt, cfg)(batch, index)


def random_batch(b: int = 64, seed: int = 0, terminated=None, truncated=None) -> Batch:
    g = torch.Generator().manual_seed(seed)
    term = (torch.rand(b, generator=g) < 0.2).float() if terminated is None else terminated
    trunc = (torch.rand(b, generator=g) < 0.2).float() if truncated is None else truncated
    return Batch(obs=torch.randn(b, OBS_DIM, generator=g),
                 action=torch.rand(b, ACT_DIM, generator=g) * 2 - 1,
                 reward=torch.randn(b, generator=g), next_obs=torch.randn(b, OBS_DIM, generator=g),
                 terminated=term, truncated=trunc)


def perturb_target(agent: SACAgent, scale: float = 0.3, seed: int = 5) -> None:
    """Make the target critics differ from the online ones (they start as copies)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in agent.critic_target.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))


# -- gradient isolation ---------------------------------------------------------------------------
@pytest.mark.parametrize("dist", ["gaussian", "beta"])
def test_actor_loss_leaves_no_gradient_on_the_critics(dist):
    agent, _, _ = make_agent(dist=dist)
    batch = random_batch()
    alpha = agent.log_alpha.detach().exp()
    loss, info = actor_loss(agent, batch.obs, alpha)
    loss.backward()
    for p in agent.critic.parameters():
        assert p.grad is None or torch.count_nonzero(p.grad) == 0
    for p in agent.critic_target.parameters():
        assert p.grad is None
    actor_grads = [p.grad for p in agent.actor.parameters()]
    assert all(g is not None for g in actor_grads)
    assert sum(float(g.abs().sum()) for g in actor_grads) > 0
    assert agent.log_alpha.grad is None
    assert not info["train/entropy"].requires_grad
    assert set(info) >= {"train/entropy", "train/log_std_mean", "train/saturation"}


def test_critic_loss_leaves_no_gradient_on_actor_target_or_alpha():
    agent, _, _ = make_agent()
    loss, _ = critic_loss(agent, random_batch(), 0.99, agent.log_alpha.detach().exp())
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.critic.parameters())
    assert all(p.grad is None for p in agent.actor.parameters())
    assert all(p.grad is None for p in agent.critic_target.parameters())
    assert agent.log_alpha.grad is None


def test_alpha_loss_reaches_only_log_alpha_and_has_the_right_sign():
    agent, _, _ = make_agent()
    _, info = actor_loss(agent, random_batch().obs, agent.log_alpha.detach().exp())
    agent.zero_grad(set_to_none=True)
    loss = alpha_loss(agent.log_alpha, info["train/entropy"], target_entropy=-2.0).loss
    loss.backward()
    assert all(p.grad is None for p in agent.actor.parameters())
    assert all(p.grad is None for p in agent.critic.parameters())
    # d/d log_alpha of -E[log_alpha (log pi + target)] = H - target, H = -E[log pi]
    torch.testing.assert_close(agent.log_alpha.grad, info["train/entropy"] - -2.0)
    # entropy above target (H = 5 > -2) => gradient pushes log alpha down (positive grad)
    log_alpha = torch.tensor(0.0, requires_grad=True)
    alpha_loss(log_alpha, torch.tensor(5.0), -2.0)[0].backward()
    assert log_alpha.grad > 0


def test_update_gradients_are_isolated(monkeypatch):
    agent, opt, cfg = make_agent()
    target_entropy = -float(ACT_DIM)
    seen: dict = {}

    critic_step, actor_step, alpha_step = opt["critic"].step, opt["actor"].step, opt["alpha"].step

    def on_critic_step(*a, **k):
        seen["critic_grads"] = [p.grad.clone() for p in agent.critic.parameters()]
        seen["actor_grads_at_critic_step"] = [p.grad for p in agent.actor.parameters()]
        seen["log_alpha_at_critic_step"] = agent.log_alpha.grad
        return critic_step(*a, **k)

    def on_actor_step(*a, **k):
        seen["critic_grads_at_actor_step"] = [p.grad.clone() for p in agent.critic.parameters()]
        seen["log_alpha_at_actor_step"] = agent.log_alpha.grad
        return actor_step(*a, **k)

    def on_alpha_step(*a, **k):
        seen["log_alpha_grad"] = agent.log_alpha.grad.clone()
        seen["actor_grads_at_alpha_step"] = [p.grad.clone() for p in agent.actor.parameters()]
        return alpha_step(*a, **k)

    monkeypatch.setattr(opt["critic"], "step", on_critic_step)
    monkeypatch.setattr(opt["actor"], "step", on_actor_step)
    monkeypatch.setattr(opt["alpha"], "step", on_alpha_step)

    real_actor_objective = sac.actor_objective

    def recording_actor_objective(*a, **k):
        made = real_actor_objective(*a, **k)
        seen["entropy"] = made.stats.entropy
        return made

    monkeypatch.setattr(sac, "actor_objective", recording_actor_objective)

    update(agent, opt, random_batch(), cfg, target_entropy)

    # the critic step saw no actor or alpha gradients
    assert all(g is None for g in seen["actor_grads_at_critic_step"])
    assert seen["log_alpha_at_critic_step"] is None
    # the actor backward left the critic gradients exactly as the critic loss made them
    for before, after in zip(seen["critic_grads"], seen["critic_grads_at_actor_step"], strict=True):
        assert torch.equal(before, after)
    assert seen["log_alpha_at_actor_step"] is None
    # log alpha's gradient is that of the alpha loss alone: -E[log pi + target] = H - target
    expected = seen["entropy"] - target_entropy
    torch.testing.assert_close(seen["log_alpha_grad"], expected)
    # ... and the alpha loss added nothing to the actor's gradients
    for p, g in zip(agent.actor.parameters(), seen["actor_grads_at_alpha_step"], strict=True):
        assert torch.equal(p.grad, g)
    # the target critics never take part in autograd
    for p in agent.critic_target.parameters():
        assert not p.requires_grad and p.grad is None


def test_target_critics_never_get_gradients_over_many_updates():
    agent, opt, cfg = make_agent()
    for i in range(5):
        update(agent, opt, random_batch(seed=i), cfg, -2.0)
    for p in agent.critic_target.parameters():
        assert not p.requires_grad and p.grad is None
    assert all(p.requires_grad for p in agent.critic.parameters())


# -- the Bellman target
# -----------------------------------------------------------------------------
class QRecorder(nn.Module):
    """Wraps the online critic and keeps its output's gradient, to read the target back."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner
        self.q: torch.Tensor | None = None

    def forward(self, obs, action, detach: bool = False):
        q = self.inner(obs, action, detach=detach)
        if q.requires_grad:
            q.retain_grad()
            self.q = q
        return q


def targets_from_loss(agent: SACAgent, batch: Batch, gamma: float, alpha: torch.Tensor, seed: int):
    """``y`` of ``0.5 sum_i mean_b (q_ib - y_b)^2``, from ``dL/dq = (q - y) / B``."""
    recorder = QRecorder(agent.critic)
    agent.critic = recorder
    try:
        torch.manual_seed(seed)
        loss, _ = critic_loss(agent, batch, gamma, alpha)
        loss.backward()
    finally:
        agent.critic = recorder.inner
    q = recorder.q
    b = q.shape[1]
    y = (q - q.grad * b).detach()  # one row per member, all the same
    torch.testing.assert_close(y[0], y[-1], rtol=1e-5, atol=1e-5)
    q_d = q.detach()
    torch.testing.assert_close(
        loss.detach(), 0.5 * (q_d - y[0]).square().mean(1).sum(), rtol=1e-5, atol=1e-5
    )
    return y[0]


def expected_targets(agent: SACAgent, batch: Batch, gamma: float, alpha: torch.Tensor, seed: int):
    """The soft Bellman target, written out, drawing the same next actions (same seed)."""
    torch.manual_seed(seed)
    with torch.no_grad():
        next_action, next_log_prob = agent.actor.dist(batch.next_obs).rsample()
        q_next = agent.critic_target(batch.next_obs, next_action)  # [n, B]
        soft = q_next.min(0).values - alpha * next_log_prob
    return batch.reward + gamma * soft, batch.reward + gamma * (1 - batch.terminated) * soft


def test_bellman_target_stops_at_termination_and_bootstraps_through_truncation():
    agent, _, _ = make_agent(n_critics=3)
    perturb_target(agent)
    # rows: terminated, truncated, both, neither (repeated to a batch of 8)
    term = torch.tensor([1.0, 0.0, 1.0, 0.0] * 2)
    trunc = torch.tensor([0.0, 1.0, 1.0, 0.0] * 2)
    batch = random_batch(8, seed=1, terminated=term, truncated=trunc)
    gamma, alpha = 0.97, torch.tensor(0.3)
    y = targets_from_loss(agent, batch, gamma, alpha, seed=11)
    bootstrap, _ = expected_targets(agent, batch, gamma, alpha, seed=11)

    ended = term == 1
    torch.testing.assert_close(y[ended], batch.reward[ended], rtol=0, atol=2e-5)
    torch.testing.assert_close(y[~ended], bootstrap[~ended], rtol=1e-5, atol=2e-5)
    truncated_only = (trunc == 1) & ~ended
    assert ((y[truncated_only] - batch.reward[truncated_only]).abs() > 1e-3).all()


def test_bellman_target_uses_the_target_critics_min_and_alpha():
    agent, _, _ = make_agent(n_critics=2)
    perturb_target(agent, scale=0.5)
    batch = random_batch(16, seed=2, terminated=torch.zeros(16), truncated=torch.ones(16))
    gamma, alpha = 0.9, torch.tensor(0.7)
    y = targets_from_loss(agent, batch, gamma, alpha, seed=3)
    _, expected = expected_targets(agent, batch, gamma, alpha, seed=3)
    torch.testing.assert_close(y, expected, rtol=1e-5, atol=2e-5)

    # the same formula on the *online* critics, or with the mean of the ensemble, is different
    torch.manual_seed(3)
    with torch.no_grad():
        a2, lp2 = agent.actor.dist(batch.next_obs).rsample()
        online = batch.reward + gamma * (
            agent.critic(batch.next_obs, a2).min(0).values - alpha * lp2
        )
        mean = batch.reward + gamma * (
            agent.critic_target(batch.next_obs, a2).mean(0) - alpha * lp2
        )
    assert (y - online).abs().max() > 1e-2
    assert (y - mean).abs().max() > 1e-2

    # alpha enters the target: another alpha, another target
    y_other = targets_from_loss(agent, batch, gamma, torch.tensor(0.0), seed=3)
    assert (y - y_other).abs().max() > 1e-3


def test_terminated_targets_ignore_next_obs_and_truncated_ones_do_not():
    agent, _, _ = make_agent()
    perturb_target(agent)
    gamma, alpha = 0.99, torch.tensor(0.2)
    for flags, should_change in [((1.0, 0.0), False), ((0.0, 1.0), True)]:
        term, trunc = torch.full((8,), flags[0]), torch.full((8,), flags[1])
        batch = random_batch(8, seed=4, terminated=term, truncated=trunc)
        moved = batch._replace(next_obs=batch.next_obs + 3.0)
        torch.manual_seed(0)
        loss_a, _ = critic_loss(agent, batch, gamma, alpha)
        torch.manual_seed(0)
        loss_b, _ = critic_loss(agent, moved, gamma, alpha)
        assert (not torch.equal(loss_a, loss_b)) == should_change


def test_gamma_zero_target_is_the_reward():
    agent, _, _ = make_agent()
    batch = random_batch(32, seed=6)
    y = targets_from_loss(agent, batch, 0.0, torch.tensor(0.2), seed=0)
    torch.testing.assert_close(y, batch.reward, rtol=0, atol=2e-5)


# -- Polyak averaging and the temperature
# -----------------------------------------------------------
@pytest.mark.parametrize("tau", [0.3, 0.005, 1.0])
def test_polyak_update_of_the_target(tau):
    agent, opt, cfg = make_agent(tau=tau)
    perturb_target(agent)
    old_target = [p.detach().clone() for p in agent.critic_target.parameters()]
    old_online = [p.detach().clone() for p in agent.critic.parameters()]
    update(agent, opt, random_batch(), cfg, -2.0)
    new_online = [p.detach().clone() for p in agent.critic.parameters()]
    # the critic moved
    assert any(not torch.equal(a, b) for a, b in zip(old_online, new_online, strict=True))
    for tgt, old, new in zip(agent.critic_target.parameters(), old_target, new_online, strict=True):
        torch.testing.assert_close(tgt.detach(), (1 - tau) * old + tau * new, rtol=1e-6, atol=1e-6)


def test_fixed_alpha_never_changes():
    agent, opt, cfg = make_agent(alpha=0.2)
    assert "alpha" not in opt and not agent.log_alpha.requires_grad
    initial = agent.log_alpha.detach().clone()
    for i in range(10):
        info = update(agent, opt, random_batch(seed=i), cfg, -2.0)
        assert float(info["train/alpha"]) == pytest.approx(0.2, rel=1e-6)
        assert "train/alpha_loss" not in info
    assert torch.equal(agent.log_alpha.detach(), initial)
    assert agent.log_alpha.item() == pytest.approx(math.log(0.2), abs=1e-7)
    assert agent.log_alpha.grad is None


def test_learned_alpha_moves_from_its_initial_value():
    agent, opt, cfg = make_agent(init_alpha=0.5)
    assert float(agent.log_alpha.detach().exp()) == pytest.approx(0.5)
    values = []
    for i in range(10):
        info = update(agent, opt, random_batch(seed=i), cfg, -2.0)
        values.append(float(info["train/alpha"]))
    assert values[0] == pytest.approx(0.5, rel=1e-6)  # metric is the alpha the losses used
    assert abs(agent.log_alpha.item() - math.log(0.5)) > 1e-3
    assert len(set(values)) > 5
    assert math.isfinite(float(info["train/alpha_loss"]))


def test_optimizers_state_dict_round_trip():
    agent, opt, cfg = make_agent()
    update(agent, opt, random_batch(), cfg, -2.0)
    state = copy.deepcopy(opt.state_dict())  # a state_dict holds references to live tensors
    agent2, opt2, _ = make_agent(seed=1)
    agent2.load_state_dict(agent.state_dict())
    opt2.load_state_dict(state)
    batch = random_batch(seed=9)
    torch.manual_seed(0)
    update(agent, opt, batch, cfg, -2.0)
    torch.manual_seed(0)
    update(agent2, opt2, batch, cfg, -2.0)
    for a, b in zip(agent.state_dict().values(), agent2.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_fixed_alpha_in_a_training_run(tmp_path):
    from conftest import small_config

    from helmsman.training.metrics import read_metrics

    sac.SPEC.train(
        small_config("Pendulum-v1", tmp_path / "run", steps=250, learning_starts=100, log_every=50,
                     eval_every=250, alpha=0.2)
    )
    alphas = [v for _, v in read_metrics(tmp_path / "run")["train/alpha"]]
    assert len(alphas) == 4  # steps 100 (one update), 150, 200, 250
    assert all(v == pytest.approx(0.2, rel=1e-6) for v in alphas)


def test_threads_setting_applies_during_the_run_and_is_restored(tmp_path, monkeypatch):
    import torch

    import helmsman

    seen = []
    real = torch.set_num_threads
    monkeypatch.setattr(torch, "set_num_threads", lambda n: (seen.append(n), real(n))[1])
    before = torch.get_num_threads()
    helmsman.train("sac", "Pendulum-v1", steps=30, run_dir=str(tmp_path / "r"), learning_starts=10,
                   hidden=(8,), batch_size=8, eval_every=30, eval_episodes=1, tensorboard=False,
                   threads=1)
    assert seen == [1, before]
    assert torch.get_num_threads() == before


# -- the Beta actor (--dist beta) -----------------------------------------------------------------
def test_beta_actor_climbs_a_known_q_through_the_implicit_reparameterization():
    # For Q = -|a - target|^2 the pathwise gradient of the actor loss (through torch's implicit
    # Beta gradient) must carry the mean action to the target. A small temperature keeps the
    # concentrations finite: at alpha = 0 the loss rewards zero variance, both concentrations run
    # off, and the mean's sensitivity beta / (alpha + beta)^2 vanishes before it arrives.
    agent, _, _ = make_agent(dist="beta")
    target = torch.tensor([0.6, -0.3])  # on [-1, 1]
    opt = make_adam(agent.actor.parameters(), 1e-2)
    obs = torch.randn(256, OBS_DIM, generator=torch.Generator().manual_seed(1))
    for _ in range(300):
        result = q_actor_loss(
            maxent.actor_objective(
                agent.actor, obs, torch.tensor(0.01), lambda a: -(a - target).square().sum(-1)
            )
        )
        loss, info = result.loss, result.metrics()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        mean = agent.actor.dist(obs).mean
    torch.testing.assert_close(mean.mean(0), target, rtol=0, atol=0.02)
    # it sharpened
    assert float(info["train/concentration_max"]) > 5.0 and float(info["train/log_std_mean"]) < -1.0


def test_beta_exploration_stays_inside_the_bounds_and_the_policy_deploys_its_mean():
    agent, _, cfg = make_agent(dist="beta")
    algo = sac.build(cfg, OBS_DIM, ACT_DIM, LOW, HIGH, torch.device("cpu"))
    # 300 envs' rows
    actions = algo.explore(torch.randn(300, OBS_DIM), 0, NoiseBank([WhiteNoise()]))
    assert ((actions > -1) & (actions < 1)).all() and actions.std(0).min() > 0.2
    obs = np.random.default_rng(0).normal(size=(5, OBS_DIM)).astype(np.float32)
    with torch.no_grad():
        dist = agent.actor.dist(torch.from_numpy(obs))
        expected = agent.actor.action_loc + agent.actor.action_scale * (dist.alpha - dist.beta) / (
            dist.alpha + dist.beta
        )
    np.testing.assert_allclose(agent.actor.act(obs), expected.numpy(), rtol=1e-6)


def test_beta_refuses_the_squashed_gaussian_settings():
    from helmsman.errors import HelmsmanError

    for setting in (dict(jacobian="epsilon"), dict(log_std_clamp=False)):
        with pytest.raises(
            HelmsmanError,
            match="invalid SAC config: jacobian and log_std_clamp shape the squashed Gaussian only",
        ):
            sac.SPEC.make_config("Pendulum-v1", dist="beta", **setting)
