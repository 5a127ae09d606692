"""TD3/DDPG and DQN-grid: losses, delayed updates, the K^m refusal, resume and the CLI."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import assert_clean_error, run_cli

import helmsman
from helmsman.algos import ALGORITHMS, dqn_grid, td3
from helmsman.core.buffers import Batch
from helmsman.core.optim import Optimizers, make_adam
from helmsman.errors import HelmsmanError
from helmsman.training.update import q_actor_loss

OBS_DIM, ACT_DIM = 3, 2
LOW, HIGH = np.array([-1.0, 0.0]), np.array([3.0, 0.5])


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory


def random_batch(b: int = 64, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(b, OBS_DIM, generator=g),
        action=torch.rand(b, ACT_DIM, generator=g) * 2 - 1,
        reward=torch.randn(b, generator=g),
        next_obs=torch.randn(b, OBS_DIM, generator=g),
        terminated=(torch.rand(b, generator=g) < 0.3).float(),
        truncated=(torch.rand(b, generator=g) < 0.3).float(),
    )


def td3_agent(cls=td3.TD3Config, **overrides):
    cfg = cls(hidden=(32, 32), **overrides)
    torch.manual_seed(0)
    agent = td3.TD3Agent(OBS_DIM, ACT_DIM, LOW, HIGH, cfg)
    opt = Optimizers(actor=make_adam(agent.actor.parameters(), cfg.actor_lr),
                     critic=make_adam(agent.critic.parameters(), cfg.critic_lr))
    return agent, opt, cfg


def flat(module: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()])


# -- TD3 ------------------------------------------------------------------------------------------
def test_target_action_is_smoothed_clipped_and_bounded():
    agent, _, cfg = td3_agent(target_noise=0.5, target_noise_clip=0.3)
    obs = torch.randn(4096, OBS_DIM) * 10  # large inputs: many saturated actions
    torch.manual_seed(1)
    smoothed = td3.target_action(agent, obs, cfg)
    plain = agent.actor_target(obs)
    assert smoothed.abs().max() <= 1.0
    assert (smoothed - plain).abs().max() <= 0.3 + 1e-6  # the clip on the noise
    assert (smoothed - plain).abs().mean() > 0.05  # and the noise is really there
    ddpg_agent, _, ddpg_cfg = td3_agent(td3.DDPGConfig)
    assert torch.equal(td3.target_action(ddpg_agent, obs, ddpg_cfg), ddpg_agent.actor_target(obs))


def test_critic_target_by_hand():
    agent, _, cfg = td3_agent(td3.DDPGConfig, gamma=0.9)  # no noise: the target is deterministic
    batch = random_batch()
    result = td3.critic_loss(agent, batch, cfg)
    with torch.no_grad():
        next_q = agent.critic_target(batch.next_obs, agent.actor_target(batch.next_obs))[0]
        y = batch.reward + 0.9 * (1 - batch.terminated) * next_q  # truncation still bootstraps
        q = agent.critic(batch.obs, batch.action)[0]
    torch.testing.assert_close(result.metrics()["train/critic_loss"], ((q - y) ** 2).mean())


def test_twin_target_takes_the_minimum():
    agent, _, cfg = td3_agent(target_noise=0.0)
    batch = random_batch()
    with torch.no_grad():
        agent.critic_target.biases[-1][1].add_(-5.0)  # member 1 is now far lower
        qs = agent.critic_target(batch.next_obs, agent.actor_target(batch.next_obs))
    loss, _ = td3.critic_loss(agent, batch, cfg)
    y = batch.reward + cfg.gamma * (1 - batch.terminated) * qs.min(0).values
    q = agent.critic(batch.obs, batch.action)
    torch.testing.assert_close(loss, ((q - y) ** 2).mean(1).sum())


def test_actor_loss_leaves_no_gradient_on_the_critic():
    agent, _, _ = td3_agent()
    loss = q_actor_loss(td3.actor_objective(agent, random_batch().obs)).loss
    loss.backward()
    assert all(p.grad is None for p in agent.critic.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.actor.parameters())


@pytest.mark.parametrize("cls,delay", [(td3.TD3Config, 2), (td3.DDPGConfig, 1)])
def test_actor_and_targets_move_every_policy_delay_updates(cls, delay):
    agent, opt, cfg = td3_agent(cls)
    assert cfg.policy_delay == delay
    moved = []
    for index in range(4):
        before = [
            flat(agent.actor),
            flat(agent.actor_target),
            flat(agent.critic_target),
            flat(agent.critic),
        ]
        info = td3.definition(agent, cfg).update(opt, cfg)(random_batch(seed=index), index)
        after = [
            flat(agent.actor),
            flat(agent.actor_target),
            flat(agent.critic_target),
            flat(agent.critic),
        ]
        changed = [not torch.equal(b, a) for b, a in zip(before, after, strict=True)]
        assert changed[3]  # the critic learns at every update
        assert changed[0] == changed[1] == changed[2] == ("train/actor_loss" in info)
        moved.append(changed[0])
    assert moved == [i % delay == 0 for i in range(4)]


def test_ddpg_is_td3_with_the_three_tricks_off():
    d = td3.DDPGConfig()
    assert (d.n_critics, d.target_noise, d.policy_delay) == (1, 0.0, 1)
    t = td3.TD3Config()
    assert (t.n_critics, t.target_noise, t.policy_delay) == (2, 0.2, 2)
    assert ALGORITHMS["ddpg"].make_config("Pendulum-v1").actor_lr == 1e-3  # the preset applies


# -- DQN-grid -------------------------------------------------------------------------------------
def test_grid_lists_every_joint_action_and_indexes_back():
    policy = dqn_grid.GridQPolicy(OBS_DIM, ACT_DIM, LOW, HIGH, (16,), bins=3)
    assert policy.grid.shape == (9, 2)
    assert sorted(map(tuple, policy.grid.tolist()))[0] == (-1.0, -1.0)
    np.testing.assert_array_equal(policy.index_of(policy.grid).numpy(), np.arange(9))
    # the seed's gamepad: hard left, centre, hard right, in the env's (asymmetric) units
    env_actions = policy.to_env(policy.grid).numpy()
    np.testing.assert_allclose(np.unique(env_actions[:, 0]), [-1.0, 1.0, 3.0])
    np.testing.assert_allclose(np.unique(env_actions[:, 1]), [0.0, 0.25, 0.5])
    # greedy actions are grid points, in bounds
    act = policy.act(np.random.default_rng(0).normal(size=(50, OBS_DIM)) * 100)
    assert ((act >= LOW) & (act <= HIGH)).all()


def test_q_loss_uses_the_stored_action_and_double_q_target():
    cfg = dqn_grid.DQNGridConfig(hidden=(16,), bins=5, gamma=0.5)
    torch.manual_seed(0)
    agent = dqn_grid.DQNAgent(OBS_DIM, ACT_DIM, LOW, HIGH, cfg)
    with torch.no_grad():
        for p in agent.target.parameters():
            p.add_(0.1 * torch.randn_like(p))
    b = random_batch()
    idx = torch.randint(25, (len(b.obs),))
    b = b._replace(action=agent.policy.grid[idx])
    loss, _ = dqn_grid.q_loss(agent, b, cfg)
    with torch.no_grad():
        pick = agent.policy(b.next_obs).argmax(1)
        y = (
            b.reward
            + 0.5 * (1 - b.terminated) * agent.target(b.next_obs)[torch.arange(len(pick)), pick]
        )
        q = agent.policy(b.obs)[torch.arange(len(idx)), idx]
    torch.testing.assert_close(loss, torch.nn.functional.smooth_l1_loss(q, y))


def test_epsilon_anneals_linearly_from_learning_starts():
    cfg = dqn_grid.DQNGridConfig(steps=10_000, learning_starts=1_000, exploration_fraction=0.1)
    assert dqn_grid.epsilon_at(0, cfg) == 1.0
    assert dqn_grid.epsilon_at(1_500, cfg) == pytest.approx(1.0 + 0.5 * (0.05 - 1.0))
    assert dqn_grid.epsilon_at(5_000, cfg) == pytest.approx(0.05)


def test_k_to_the_m_refusal_names_the_count_and_the_cost(tmp_path):
    with pytest.raises(HelmsmanError) as err:
        dqn_grid.check_grid(10, 7, 256, 256, 65_536, "Pusher-v5")
    message = str(err.value)
    assert "10^7 = 10,000,000 discrete actions" in message
    assert "9.5 GiB" in message  # 256 * 10^7 float32 weights in the head
    assert "--bins" in message
    # the factorized alternative is offered with its own output count, K*m = 10 * 7
    assert "add --factorized (one Q head per dimension: 10x7 = 70 outputs)" in message
    assert message.count(". ") == 0 and message.endswith(".")  # one sentence
    assert dqn_grid.check_grid(3, 7, 256, 256, 65_536, "Pusher-v5") == 3**7
    # refused before anything is written
    with pytest.raises(HelmsmanError, match="10,000,000"):
        helmsman.train("dqn-grid", "Pusher-v5", steps=10, bins=10, run_dir=str(tmp_path / "r"))
    assert not (tmp_path / "r").exists()


def test_cli_refuses_a_huge_grid_in_one_sentence(tmp_path):
    result = run_cli(
        "train", "dqn-grid", "--env", "Pusher-v5", "--bins", "10", "--steps", "10", cwd=tmp_path
    )
    assert_clean_error(result)
    assert "10,000,000" in result.stderr and "--factorized" in result.stderr


def test_cli_trains_td3_and_evaluates(tmp_path):
    run_dir = tmp_path / "td3"
    result = run_cli("train", "td3", "--env", "Pendulum-v1", "--steps", "300", "--learning-starts",
                     "100", "--hidden", "16", "16", "--eval-every", "300", "--eval-episodes", "1",
                     "--run-dir", str(run_dir), "--no-progress", "--no-tensorboard", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "final evaluation" in result.stdout
    out = run_cli("evaluate", str(run_dir), "--episodes", "1", "--json", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert '"algo": "td3"' in out.stdout


@pytest.mark.parametrize("layer_norm", [False, True])
def test_critic_subset_forward_equals_the_first_members(layer_norm):
    from helmsman.core.nets import CriticEnsemble, NetSpec

    torch.manual_seed(0)
    critic = CriticEnsemble(OBS_DIM, ACT_DIM, NetSpec((32, 32), layer_norm=layer_norm), n=3)
    obs, action = torch.randn(20, OBS_DIM), torch.rand(20, ACT_DIM) * 2 - 1
    full = critic(obs, action)
    for k in (1, 2):
        torch.testing.assert_close(critic(obs, action, members=k), full[:k], rtol=1e-6, atol=1e-6)
