"""Tests for :mod:`helmsman.core.nets` and :mod:`helmsman.core.buffers`.

The critic ensemble is checked against a plain per-member loop over its own weights; the
actor's env mapping against asymmetric bounds; the replay buffer against a list model.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from helmsman.core.buffers import ReplayBuffer
from helmsman.core.nets import CriticEnsemble, SquashedGaussianActor

LOW = np.array([-1.0, 0.0])
HIGH = np.array([3.0, 0.5])


# -- CriticEnsemble -------------------------------------------------------------------------------
def reference_q(critic: CriticEnsemble, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Member by member with plain ops: ``[n, B]``."""
    x0 = torch.cat([obs, action], dim=-1)
    out = []
    layers = len(critic.weights)
    for i in range(critic.n):
        x = x0
        for k in range(layers):
            x = x @ critic.weights[k][i] + critic.biases[k][i]  # [B, in] @ [in, out] + [1, out]
            if k < layers - 1:
                x = torch.relu(x)
        out.append(x[:, 0])
    return torch.stack(out)


@pytest.mark.parametrize("hidden,n", [((32, 32), 2), ((16,), 1), ((8, 8, 8), 5)])
def test_critic_ensemble_equals_per_member_loop(hidden, n):
    torch.manual_seed(0)
    critic = CriticEnsemble(obs_dim=4, action_dim=3, net=hidden, n=n)
    obs, action = torch.randn(17, 4), torch.rand(17, 3) * 2 - 1
    q = critic(obs, action)
    assert q.shape == (n, 17)
    torch.testing.assert_close(q, reference_q(critic, obs, action), rtol=1e-5, atol=1e-5)
    # detach=True changes the graph, never the values
    torch.testing.assert_close(critic(obs, action, detach=True), q, rtol=0, atol=0)


def test_critic_members_are_initialised_independently():
    torch.manual_seed(0)
    critic = CriticEnsemble(obs_dim=3, action_dim=1, net=(32, 32), n=3)
    for w, b in zip(critic.weights, critic.biases, strict=True):
        for i in range(3):
            for j in range(i + 1, 3):
                assert not torch.equal(w[i], w[j])
                assert not torch.equal(b[i], b[j])
    q = critic(torch.randn(8, 3), torch.rand(8, 1))
    assert (q[0] - q[1]).abs().max() > 1e-4
    # each layer like nn.Linear: uniform in +-1/sqrt(fan_in)
    for w in critic.weights:
        assert w.abs().max() <= 1.0 / np.sqrt(w.shape[1]) + 1e-7


def test_critic_detach_blocks_parameter_grads_but_not_action_grads():
    torch.manual_seed(0)
    critic = CriticEnsemble(obs_dim=3, action_dim=2, net=(32, 32), n=2)
    obs = torch.randn(10, 3)
    action = (torch.rand(10, 2) * 2 - 1).requires_grad_(True)
    critic(obs, action, detach=True).min(0).values.sum().backward()
    for p in critic.parameters():
        assert p.grad is None
    assert action.grad is not None and action.grad.abs().sum() > 0

    # and without detach the same loss does reach every parameter
    critic(obs, action).min(0).values.sum().backward()
    assert all(p.grad is not None for p in critic.parameters())


# -- SquashedGaussianActor.act --------------------------------------------------------------------
def make_actor(seed: int = 0) -> SquashedGaussianActor:
    torch.manual_seed(seed)
    return SquashedGaussianActor(obs_dim=3, action_dim=2, low=LOW, high=HIGH, net=(32, 32))


def set_head(actor: SquashedGaussianActor, mean: float, log_std: float) -> None:
    with torch.no_grad():
        actor.head.weight.zero_()
        actor.head.bias.copy_(torch.tensor([mean, mean, log_std, log_std]))


@pytest.mark.parametrize("deterministic", [True, False])
def test_act_stays_inside_asymmetric_bounds(deterministic):
    actor = make_actor()
    rng = np.random.default_rng(0)
    batch = rng.normal(size=(512, 3)) * np.array([1.0, 100.0, 1e4])  # drives the head to extremes
    out = actor.act(batch, deterministic=deterministic)
    assert out.shape == (512, 2)
    assert np.all(out >= LOW) and np.all(out <= HIGH)
    for obs in batch[:20]:
        a = actor.act(obs, deterministic=deterministic)
        assert a.shape == (2,)
        assert np.all(a >= LOW) and np.all(a <= HIGH)


def test_act_maps_the_unit_box_onto_the_env_bounds():
    actor = make_actor()
    obs = np.zeros((4, 3))
    set_head(actor, mean=20.0, log_std=-20.0)
    np.testing.assert_allclose(actor.act(obs), np.tile(HIGH, (4, 1)), atol=1e-6)
    set_head(actor, mean=-20.0, log_std=-20.0)
    np.testing.assert_allclose(actor.act(obs), np.tile(LOW, (4, 1)), atol=1e-6)
    set_head(actor, mean=0.0, log_std=-20.0)
    np.testing.assert_allclose(actor.act(obs[0]), (LOW + HIGH) / 2, atol=1e-6)

    # a wide policy fills the whole asymmetric box, not [-1, 1]^2
    set_head(actor, mean=0.0, log_std=2.0)
    torch.manual_seed(1)
    samples = actor.act(np.zeros((4000, 3)), deterministic=False)
    assert np.all(samples >= LOW) and np.all(samples <= HIGH)
    assert samples[:, 0].max() > 2.5 and samples[:, 0].min() < -0.5
    assert samples[:, 1].max() > 0.45 and samples[:, 1].min() < 0.05
    assert len(np.unique(samples[:, 0])) > 100  # stochastic means stochastic


# -- ReplayBuffer ---------------------------------------------------------------------------------
def fill(buffer: ReplayBuffer, values, obs_dim: int = 2, action_dim: int = 1) -> None:
    for v in values:
        buffer.add(
            np.full(obs_dim, v), np.full(action_dim, v / 10), float(v), np.full(obs_dim, v + 0.5),
            terminated=v % 3 == 0, truncated=v % 4 == 0,
        )


def test_buffer_wraps_around_overwriting_the_oldest():
    buf = ReplayBuffer(5, 2, 1)
    fill(buf, range(8))
    assert len(buf) == 5 and buf.size == 5
    assert buf.pos == 3  # 8 mod 5
    ring = [5.0, 6.0, 7.0, 3.0, 4.0]  # slots 0..2 overwritten by transitions 5..7
    assert buf.reward.tolist() == ring
    assert buf.obs[:, 0].tolist() == ring
    assert buf.next_obs[:, 1].tolist() == [v + 0.5 for v in ring]
    torch.testing.assert_close(buf.action[:, 0], torch.tensor(ring) / 10)
    assert buf.terminated.tolist() == [float(v % 3 == 0) for v in ring]
    assert buf.truncated.tolist() == [float(v % 4 == 0) for v in ring]
    fill(buf, [8])
    assert buf.pos == 4 and buf.reward[3] == 8.0 and buf.size == 5


def test_terminated_and_truncated_are_stored_apart():
    buf = ReplayBuffer(4, 1, 1)
    for term, trunc in [(True, False), (False, True), (True, True), (False, False)]:
        buf.add(np.zeros(1), np.zeros(1), 0.0, np.ones(1), term, trunc)
    assert buf.terminated.tolist() == [1.0, 0.0, 1.0, 0.0]
    assert buf.truncated.tolist() == [0.0, 1.0, 1.0, 0.0]
    batch = buf.sample(256, generator=torch.Generator().manual_seed(0))
    assert set(zip(batch.terminated.tolist(), batch.truncated.tolist(), strict=True)) == {
        (1.0, 0.0), (0.0, 1.0), (1.0, 1.0), (0.0, 0.0)
    }


@pytest.mark.parametrize("added", [3, 12])
def test_buffer_state_dict_round_trip(added):
    buf = ReplayBuffer(7, 2, 1)
    fill(buf, range(added))
    state = buf.state_dict()
    assert state["obs"].shape[0] == min(added, 7)  # only the filled part is stored
    other = ReplayBuffer(7, 2, 1)
    other.load_state_dict(state)
    assert (other.pos, other.size) == (buf.pos, buf.size)
    for name in ReplayBuffer.FIELDS:
        assert torch.equal(getattr(other, name), getattr(buf, name)), name
    a = buf.sample(50, generator=torch.Generator().manual_seed(3))
    b = other.sample(50, generator=torch.Generator().manual_seed(3))
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    # both continue identically
    fill(buf, [100, 101])
    fill(other, [100, 101])
    for name in ReplayBuffer.FIELDS:
        assert torch.equal(getattr(other, name), getattr(buf, name)), name
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(8, 2, 1).load_state_dict(state)


def test_sampling_only_from_the_filled_part():
    buf = ReplayBuffer(100, 2, 1)
    fill(buf, [1, 2, 3])
    batch = buf.sample(1000, generator=torch.Generator().manual_seed(0))
    assert batch.obs.shape == (1000, 2) and batch.reward.shape == (1000,)
    assert set(batch.reward.tolist()) == {1.0, 2.0, 3.0}  # never an empty (zero) slot
    # rows stay together: reward, obs and next_obs of one transition
    assert torch.equal(batch.obs[:, 0], batch.reward)
    assert torch.equal(batch.next_obs[:, 0], batch.reward + 0.5)


def test_sampling_an_empty_buffer_raises():
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(10, 2, 1).sample(4)
    with pytest.raises(ValueError):
        ReplayBuffer(0, 2, 1)


@settings(max_examples=60, deadline=None)
@given(capacity=st.integers(1, 8), n=st.integers(0, 25))
def test_buffer_matches_a_ring_model(capacity, n):
    buf = ReplayBuffer(capacity, 1, 1)
    model: list[float] = [0.0] * capacity
    for v in range(n):
        buf.add(np.array([v]), np.array([0.0]), float(v), np.array([v]), False, False)
        model[v % capacity] = float(v)
    assert buf.size == min(n, capacity)
    assert buf.pos == n % capacity
    assert buf.reward.tolist() == model
    if n:
        drawn = set(buf.sample(200, generator=torch.Generator().manual_seed(n)).reward.tolist())
        assert drawn <= set(range(max(0, n - capacity), n))
