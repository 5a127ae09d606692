"""Tests for the network factory (:class:`helmsman.core.nets.NetSpec`) and its encoder slot.

A flat network keeps the layers and ``state_dict`` keys it had before the factory (old checkpoints
load into it); a user's own ``nn.Module`` encoder plugs into every algorithm family's builders,
gets its gradients, and saves and loads with the network that owns it.
"""

from __future__ import annotations

import io
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn

from helmsman.algos import crossq, dqn_grid, ppo, sac, td3, tqc
from helmsman.core.nets import (
    ON_POLICY_NET,
    BatchRenorm,
    CriticEnsemble,
    GaussianActor,
    NetSpec,
    RenormSettings,
    SquashedGaussianActor,
    mlp,
)
from helmsman.training import onpolicy

OBS, ACT = 5, 2
LOW, HIGH = np.array([-1.0, 0.0]), np.array([2.0, 0.5])


class UserEncoder(nn.Module):
    """A user's encoder: a linear map to 6 features and a tanh, with the ``out_dim`` the factory
    reads."""

    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        self.proj = nn.Linear(obs_dim, 6)
        self.out_dim = 6

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.proj(obs))


# -- flat networks are the networks of before -----------------------------------------------------
def test_flat_networks_keep_their_state_dict_keys():
    torch.manual_seed(0)
    agent = sac.SACAgent(OBS, ACT, LOW, HIGH, sac.SACConfig(hidden=(8, 8), norm_obs=True))
    assert list(agent.actor.state_dict()) == [
        "action_loc", "action_scale", "trunk.0.weight", "trunk.0.bias", "trunk.2.weight",
        "trunk.2.bias", "head.weight", "head.bias", "obs_norm.mean", "obs_norm.var",
        "obs_norm.count"]
    critic_keys = [f"{k}.{i}" for k in ("weights", "biases") for i in range(3)]
    assert list(agent.critic.state_dict()) == critic_keys
    cq = crossq.make_actor(OBS, ACT, LOW, HIGH, crossq.CrossQConfig(hidden=(8,)))
    assert [type(m) for m in cq.trunk] == [BatchRenorm, nn.Linear, nn.ReLU, BatchRenorm]
    value = onpolicy.ActorCritic(OBS, ACT, LOW, HIGH, ppo.PPOConfig(hidden=(8, 8))).critic
    assert list(value.state_dict()) == [f"{i}.{p}" for i in (0, 2, 4) for p in ("weight", "bias")]


def test_the_plain_body_of_a_spec_is_the_mlp_of_before():
    torch.manual_seed(0)
    a = mlp(4, (8, 3), 2, nn.Tanh)
    torch.manual_seed(0)
    b = NetSpec((8, 3), nn.Tanh).body(4, 2)
    assert [type(m) for m in a] == [nn.Linear, nn.Tanh, nn.Linear, nn.Tanh, nn.Linear]
    assert b.out_dim == 2
    for (k, v), (k2, v2) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(v, v2)


def test_the_body_places_dropout_layer_norm_and_renorm_as_the_critics_do():
    net = NetSpec((8,), layer_norm=True, dropout=0.1, batch_renorm=RenormSettings()).body(4, 3)
    assert [type(m) for m in net] == [
        BatchRenorm, nn.Linear, nn.Dropout, nn.LayerNorm, nn.ReLU, BatchRenorm, nn.Linear]


def test_bare_widths_stand_for_the_class_default_spec():
    torch.manual_seed(0)
    a = GaussianActor(OBS, ACT, LOW, HIGH, (16,))
    torch.manual_seed(0)
    b = GaussianActor(OBS, ACT, LOW, HIGH, replace(ON_POLICY_NET, hidden=(16,)))
    assert isinstance(a.trunk[1], nn.Tanh)
    for v, w in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        assert torch.equal(v, w)


def test_orthogonal_critic_members_have_orthogonal_weights():
    torch.manual_seed(0)
    critic = CriticEnsemble(OBS, ACT, NetSpec((16, 16), orthogonal=True), n=3)
    for w, b in zip(critic.weights[:-1], critic.biases[:-1], strict=True):
        for member in w:  # [in, out]: an nn.Linear weight [out, in] of orthogonal rows or columns
            m = member.T
            gram = m.T @ m if m.shape[0] >= m.shape[1] else m @ m.T
            torch.testing.assert_close(gram, 2.0 * torch.eye(gram.shape[0]), rtol=1e-5, atol=1e-5)
        assert not b.any()


def test_specs_refuse_what_they_cannot_build():
    with pytest.raises(ValueError, match="dropout"):
        NetSpec(dropout=1.0)
    with pytest.raises(ValueError, match="widths"):
        NetSpec((0,))
    with pytest.raises(TypeError, match="out_dim"):
        NetSpec(encoder=lambda obs_dim: nn.Linear(obs_dim, 3)).body(OBS)


# -- a user's encoder, for every family -----------------------------------------------------------
FAMILIES = {  # the agent class and its config
    "sac": (sac.SACAgent, sac.SACConfig(hidden=(16, 16), norm_obs=True)),
    "sac-beta": (sac.SACAgent, sac.SACConfig(hidden=(16,), dist="beta")),
    "sac-gsde": (sac.SACAgent, sac.SACConfig(hidden=(16,), gsde=True)),
    "td3": (td3.TD3Agent, td3.TD3Config(hidden=(16, 16))),
    "crossq": (crossq.CrossQAgent, crossq.CrossQConfig(hidden=(16,), critic_hidden=(16,))),
    "tqc": (tqc.TQCAgent, tqc.TQCConfig(hidden=(16,), critic_hidden=(16,), n_quantiles=5)),
    "ppo": (onpolicy.ActorCritic, ppo.PPOConfig(hidden=(16,), norm_obs=True)),
    "ppo-beta": (onpolicy.ActorCritic, ppo.PPOConfig(hidden=(16,), dist="beta")),
    "ppo-gsde": (onpolicy.ActorCritic, ppo.PPOConfig(hidden=(16,), gsde=True)),
    "dqn-grid": (dqn_grid.DQNAgent, dqn_grid.DQNGridConfig(hidden=(16,), bins=3)),
}


def agent_of(family: str) -> nn.Module:
    """The family's agent with a :class:`UserEncoder` in every network."""
    agent_class, cfg = FAMILIES[family]
    return agent_class(OBS, ACT, LOW, HIGH, cfg, UserEncoder)


def loss_of(agent: nn.Module, obs: torch.Tensor) -> torch.Tensor:
    """A loss through every trained network of ``agent``, the way its algorithm reads them."""
    if isinstance(agent, dqn_grid.DQNAgent):
        return agent.policy(obs).square().mean()
    if isinstance(agent, onpolicy.ActorCritic):
        dist = agent.actor.dist(obs)
        sample, log_prob = agent.actor.sample(dist)
        return -log_prob.mean() + agent.value(obs).square().mean()
    if isinstance(agent, td3.TD3Agent):
        action, log_prob = agent.actor(obs), torch.zeros(())
    else:
        action, log_prob = agent.actor.dist(obs).rsample()
    return agent.critic(obs, action).square().mean() + log_prob.mean()


def outputs(agent: nn.Module, obs: torch.Tensor) -> list[torch.Tensor]:
    agent.eval()
    with torch.no_grad():
        if isinstance(agent, dqn_grid.DQNAgent):
            return [agent.policy(obs), agent.target(obs)]
        values = [agent.actor.deterministic_action(obs)]
        if isinstance(agent, onpolicy.ActorCritic):
            return [*values, agent.value(obs)]
        return [*values, agent.critic(obs, torch.zeros(len(obs), ACT))]


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_a_user_encoder_plugs_into_every_algorithm(family):
    torch.manual_seed(0)
    agent = agent_of(family)
    encoders = [m for m in agent.modules() if isinstance(m, UserEncoder)]
    networks = [m for name, m in agent.named_children() if name != "log_alpha"]
    assert len(encoders) == len(networks) == len({id(e) for e in encoders})  # one each
    obs = torch.randn(8, OBS)

    trained = [p for p in agent.parameters() if p.requires_grad]
    opt = torch.optim.Adam(trained, lr=1e-2)
    before = [e.proj.weight.detach().clone() for e in encoders]
    for _ in range(3):
        opt.zero_grad()
        loss_of(agent, obs).backward()
        opt.step()
    moved = [not torch.equal(b, e.proj.weight) for b, e in zip(before, encoders, strict=True)]
    # the online networks' encoders learn; the target networks' (no gradient) stay as they were
    assert moved == [e.proj.weight.requires_grad for e in encoders] and any(moved)

    buf = io.BytesIO()
    torch.save(agent.state_dict(), buf)
    assert any(k.endswith(".encoder.proj.weight") for k in agent.state_dict())
    torch.manual_seed(1)
    loaded = agent_of(family)
    buf.seek(0)
    loaded.load_state_dict(torch.load(buf, weights_only=True))
    for a, b in zip(outputs(agent, obs), outputs(loaded, obs), strict=True):
        assert torch.equal(a, b)


def test_the_actor_loss_leaves_no_gradient_on_the_critic_encoder():
    torch.manual_seed(0)
    critic = CriticEnsemble(OBS, ACT, NetSpec((8,), encoder=UserEncoder), n=2)
    action = torch.zeros(4, ACT, requires_grad=True)
    critic(torch.randn(4, OBS), action, detach=True).sum().backward()
    assert action.grad is not None and critic.encoder.proj.weight.grad is None


def test_a_policy_with_an_encoder_loads_into_make_policy_and_acts():
    torch.manual_seed(0)
    cfg = sac.SACConfig(hidden=(8,))
    actor = sac.make_actor(OBS, ACT, LOW, HIGH, cfg, UserEncoder)
    assert isinstance(actor, SquashedGaussianActor)
    assert list(actor.state_dict())[2] == "trunk.encoder.proj.weight"
    policy = sac.SPEC.make_policy(OBS, ACT, LOW, HIGH, cfg, encoder=UserEncoder)
    policy.load_state_dict(actor.state_dict())
    action = policy.act(np.zeros(OBS, dtype=np.float32))
    assert action.shape == (ACT,) and np.all(action >= LOW) and np.all(action <= HIGH)
