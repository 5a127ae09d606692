"""CrossQ, TQC and SAC's DroQ options: the critic options of the shared ensemble, BatchRenorm,
the quantile Huber loss and truncation, CrossQ's joint forward, gradient isolation, resume and
the CLI."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from conftest import run_cli
from torch.nn import functional as F

from helmsman.algos import crossq, sac, tqc
from helmsman.core.buffers import Batch
from helmsman.core.nets import BatchRenorm, CriticEnsemble, NetSpec, RenormSettings
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.runs import RunDir
from helmsman.training.update import q_actor_loss

OBS_DIM, ACT_DIM = 3, 2
LOW, HIGH = np.array([-1.0, 0.0]), np.array([3.0, 0.5])


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory


def random_batch(b: int = 64, seed: int = 0, next_shift: float = 0.0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(b, OBS_DIM, generator=g),
        action=torch.rand(b, ACT_DIM, generator=g) * 2 - 1,
        reward=torch.randn(b, generator=g),
        next_obs=torch.randn(b, OBS_DIM, generator=g) + next_shift,
        terminated=(torch.rand(b, generator=g) < 0.3).float(),
        truncated=(torch.rand(b, generator=g) < 0.3).float(),
    )


def crossq_agent(**overrides) -> tuple[crossq.CrossQAgent, crossq.CrossQConfig]:
    cfg = crossq.CrossQConfig(hidden=(32, 32), critic_hidden=(48, 48), **overrides)
    torch.manual_seed(0)
    return crossq.CrossQAgent(OBS_DIM, ACT_DIM, LOW, HIGH, cfg), cfg


def tqc_agent(**overrides) -> tuple[tqc.TQCAgent, tqc.TQCConfig]:
    cfg = tqc.TQCConfig(
        hidden=(32, 32), critic_hidden=(32, 32), n_critics=3, n_quantiles=5, **overrides
    )
    torch.manual_seed(0)
    return tqc.TQCAgent(OBS_DIM, ACT_DIM, LOW, HIGH, cfg), cfg


# -- CriticEnsemble options -----------------------------------------------------------------------
# CriticEnsemble(3, 2, (8, 8), n=2) after torch.manual_seed(0), on inputs drawn from a generator
# seeded 1: its output computed with the ensemble as it was before the options were added.
PLAIN_Q = [
    [-0.425722599029541, -0.36355888843536377, -0.3315891921520233, -0.32477229833602905],
    [0.11691312491893768, 0.11958093196153641, -0.0585547536611557, 0.08980024605989456],
]


def fixed_inputs() -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(4, 3, generator=g)
    return obs, torch.rand(4, 2, generator=g) * 2 - 1


def test_critic_with_the_options_off_is_bit_identical_to_before():
    torch.manual_seed(0)
    critic = CriticEnsemble(3, 2, (8, 8), 2)
    assert torch.equal(critic(*fixed_inputs()), torch.tensor(PLAIN_Q, dtype=torch.float32))
    assert list(critic.state_dict()) == [
        "weights.0",
        "weights.1",
        "weights.2",
        "biases.0",
        "biases.1",
        "biases.2",
    ]
    # the options add their parameters after the plain ones, drawn from no RNG
    torch.manual_seed(0)
    options = NetSpec((8, 8), layer_norm=True, dropout=0.1, batch_renorm=RenormSettings())
    ln = CriticEnsemble(3, 2, options, 2)
    for k, v in critic.state_dict().items():
        assert torch.equal(ln.state_dict()[k], v), k


def test_layer_norm_and_dropout_follow_droq_order_per_member():
    torch.manual_seed(0)
    critic = CriticEnsemble(OBS_DIM, ACT_DIM, NetSpec((16, 16), layer_norm=True, dropout=0.5), 3)
    with torch.no_grad():
        for g, s in zip(critic.norm_weights, critic.norm_biases, strict=True):
            g.uniform_(0.5, 1.5)
            s.uniform_(-0.5, 0.5)
    obs, action = torch.randn(9, OBS_DIM), torch.rand(9, ACT_DIM) * 2 - 1
    critic.eval()  # dropout off: Linear -> LayerNorm -> ReLU, member by member
    out = []
    for i in range(3):
        x = torch.cat([obs, action], -1)
        for k in range(3):
            x = x @ critic.weights[k][i] + critic.biases[k][i]
            if k < 2:
                x = torch.relu(
                    F.layer_norm(
                        x, (16,), critic.norm_weights[k][i, 0], critic.norm_biases[k][i, 0]
                    )
                )
        out.append(x[:, 0])
    torch.testing.assert_close(critic(obs, action), torch.stack(out))
    critic.train()  # dropout on, with a mask of its own per member
    torch.manual_seed(1)
    q_train = critic(obs, action)
    assert not torch.allclose(q_train, torch.stack(out))


def test_quantile_critic_shape():
    critic = CriticEnsemble(OBS_DIM, ACT_DIM, (8,), n=5, out_dim=25)
    assert critic(torch.randn(7, OBS_DIM), torch.rand(7, ACT_DIM)).shape == (5, 7, 25)


# -- BatchRenorm ----------------------------------------------------------------------------------
def test_batch_renorm_is_batch_norm_in_warmup_and_running_stats_after():
    settings = RenormSettings(warmup_steps=3, relax_steps=0, momentum=0.5)
    layer = BatchRenorm(4, members=2, settings=settings)
    x = torch.randn(2, 64, 4) * 3 + 1
    for _ in range(3):  # warm-up: plain BatchNorm per member (biased variance)
        expected = torch.stack(
            [F.batch_norm(x[i], None, None, training=True, eps=1e-3) for i in range(2)]
        )
        torch.testing.assert_close(layer(x), expected)
    assert int(layer.steps) == 3
    torch.testing.assert_close(layer.running_mean, x.mean(1, keepdim=True) * (1 - 0.5**3))
    # after it, with r and d inside their limits, a training forward equals the eval-mode one
    r_max, d_max = layer.limits()
    assert (float(r_max), float(d_max)) == (3.0, 5.0)
    before = copy.deepcopy(layer).eval()
    torch.testing.assert_close(layer(x), before(x))


def test_renorm_limits_relax_linearly_after_the_warmup():
    layer = BatchRenorm(2, settings=RenormSettings(warmup_steps=10, relax_steps=20))
    for steps, (r, d) in {
        0: (1.0, 0.0),
        10: (1.0, 0.0),
        20: (2.0, 2.5),
        30: (3.0, 5.0),
        99: (3.0, 5.0),
    }.items():
        layer.steps.fill_(steps)
        assert [float(v) for v in layer.limits()] == [r, d], steps


# -- TQC ------------------------------------------------------------------------------------------
def test_quantile_huber_loss_by_hand():
    # 2 quantiles (tau = 1/4, 3/4) at 0 and 1 against 3 target atoms -1.5, 0.5, 3; u = atom -
    # quantile.
    # quantile 0, tau 1/4: u = -1.5 -> huber 1.0 (|u| > 1: |u| - 1/2), weight 3/4 -> 0.75
    #                      u =  0.5 -> huber 0.125,                  weight 1/4 -> 0.03125
    #                      u =  3.0 -> huber 2.5,                    weight 1/4 -> 0.625
    # quantile 1, tau 3/4: u = -2.5 -> huber 2.0,                    weight 1/4 -> 0.5
    #                      u = -0.5 -> huber 0.125,                  weight 1/4 -> 0.03125
    #                      u =  2.0 -> huber 1.5,                    weight 3/4 -> 1.125
    # sum 3.0625 over 6 pairs
    quantiles = torch.tensor([[[0.0, 1.0]]])  # [n=1, B=1, M=2]
    target = torch.tensor([[-1.5, 0.5, 3.0]])  # [B=1, K=3]
    assert tqc.quantile_huber_loss(quantiles, target).item() == pytest.approx(3.0625 / 6)


@pytest.mark.parametrize("kappa", [1.0, 0.5])
def test_quantile_huber_loss_matches_the_elementwise_formula(kappa):
    quantiles = torch.randn(3, 4, 5, requires_grad=True)  # [n, B, M]
    target = torch.randn(4, 7) * 2  # [B, K]
    tau = (torch.arange(5) + 0.5) / 5
    u = target[None, :, None, :] - quantiles[..., None]  # [n, B, M, K]
    huber = torch.where(u.abs() <= kappa, 0.5 * u**2, kappa * (u.abs() - 0.5 * kappa))
    expected = ((tau[:, None] - (u < 0).float()).abs() * huber / kappa).mean()
    loss = tqc.quantile_huber_loss(quantiles, target, kappa)
    torch.testing.assert_close(loss, expected)
    (grad,) = torch.autograd.grad(loss, quantiles)
    (expected_grad,) = torch.autograd.grad(expected, quantiles)
    torch.testing.assert_close(grad, expected_grad)


def test_truncation_drops_exactly_the_top_k_of_the_pooled_atoms():
    z = torch.randn(3, 4, 5)  # [n, B, M]
    kept = tqc.truncated_atoms(z, drop=4)
    assert kept.shape == (4, 11)
    for b in range(4):
        pooled = z[:, b].reshape(-1)
        top = pooled.topk(4).values
        assert torch.equal(kept[b], pooled.sort().values[:11])
        assert kept[b].max() <= top.min()


def test_tqc_target_is_truncated_pooled_atoms_minus_alpha_log_pi(monkeypatch):
    agent, cfg = tqc_agent(gamma=0.9)
    batch = random_batch()
    alpha = torch.tensor(0.3)
    seen = {}
    monkeypatch.setattr(
        tqc, "quantile_huber_loss", lambda q, target: seen.setdefault("target", target).sum()
    )
    torch.manual_seed(3)
    tqc.critic_loss(agent, batch, cfg, alpha)
    torch.manual_seed(3)
    with torch.no_grad():
        next_action, log_prob = agent.actor.dist(batch.next_obs).rsample()
        pooled = agent.critic_target(batch.next_obs, next_action).permute(1, 0, 2).reshape(64, 15)
        atoms = pooled.sort(1).values[:, : 15 - 2 * 3]
        y = batch.reward[:, None] + 0.9 * (1 - batch.terminated[:, None]) * (
            atoms - alpha * log_prob[:, None]
        )
    torch.testing.assert_close(seen["target"], y)


# -- CrossQ ---------------------------------------------------------------------------------------
def test_crossq_joint_forward_shares_the_batch_statistics():
    agent, cfg = crossq_agent()
    joint, manual, apart = agent, copy.deepcopy(agent), copy.deepcopy(agent)
    batch = random_batch(next_shift=2.0)  # s' distributed apart from s, as in training
    alpha = torch.tensor(0.2)

    def loss_from(q, next_q, log_prob):
        y = batch.reward + cfg.gamma * (1 - batch.terminated) * (
            next_q.min(0).values - alpha * log_prob
        )
        return 0.5 * (q - y).square().mean(1).sum()

    torch.manual_seed(7)
    loss, _ = crossq.critic_loss(joint, batch, cfg.gamma, alpha)

    def next_action(a):
        torch.manual_seed(7)
        with torch.no_grad():
            return a.actor.eval().dist(batch.next_obs).rsample()

    act, log_prob = next_action(manual)
    q_all = manual.critic.train()(
        torch.cat([batch.obs, batch.next_obs]), torch.cat([batch.action, act])
    )
    manual_loss = loss_from(q_all[:, :64], q_all[:, 64:].detach(), log_prob)
    torch.testing.assert_close(loss, manual_loss, rtol=0, atol=0)
    for (k, v), w in zip(joint.state_dict().items(), manual.state_dict().values(), strict=True):
        assert torch.equal(v, w), k  # the running statistics moved once, the same way

    act, log_prob = next_action(apart)
    apart.critic.train()
    apart_loss = loss_from(
        apart.critic(batch.obs, batch.action), apart.critic(batch.next_obs, act).detach(), log_prob
    )
    # normalized apart, the loss is another one
    assert (apart_loss - loss).abs() > 1e-3 * loss.abs()


def test_crossq_has_no_target_networks_and_checkpoints_its_statistics():
    agent, _ = crossq_agent()
    names = (
        [n for n, _ in agent.named_modules()]
        + [n for n, _ in agent.named_parameters()]
        + list(agent.state_dict())
    )
    assert not [n for n in names if "target" in n.lower() or "targ" in n.lower()]
    keys = agent.state_dict()
    assert any(k.startswith("critic.renorms.") and k.endswith("running_var") for k in keys)
    assert any(k.startswith("actor.trunk.") and k.endswith("running_mean") for k in keys)
    # input, hidden, head
    assert sum(isinstance(m, BatchRenorm) for m in agent.actor.modules()) == 3


@pytest.mark.parametrize("algo", ["crossq", "tqc", "sac-droq"])
def test_actor_loss_leaves_no_gradient_on_the_critics(algo):
    obs, alpha = random_batch().obs, torch.tensor(0.1)
    if algo == "crossq":
        agent, _ = crossq_agent()
        stats = copy.deepcopy(agent.critic.state_dict())
        loss = q_actor_loss(crossq.actor_objective(agent, obs, alpha)).loss
        for k, v in agent.critic.state_dict().items():  # eval mode: no statistics update either
            assert torch.equal(v, stats[k]), k
    elif algo == "tqc":
        agent, _ = tqc_agent()
        loss = q_actor_loss(tqc.actor_objective(agent, obs, alpha)).loss
    else:
        cfg = sac.SPEC.make_config("Pendulum-v1", "droq", hidden=(32, 32))
        agent = sac.SACAgent(OBS_DIM, ACT_DIM, LOW, HIGH, cfg)
        assert len(agent.critic.norm_weights) == 2 and agent.critic.dropout == 0.01
        loss = q_actor_loss(sac.actor_objective(agent, obs, alpha)).loss
    loss.backward()
    assert all(p.grad is None for p in agent.critic.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.actor.parameters())


def test_crossq_delays_the_actor_and_uses_beta1_one_half():
    agent, cfg = crossq_agent()
    algo = crossq.build(cfg, OBS_DIM, ACT_DIM, LOW, HIGH, torch.device("cpu"))
    assert all(g["betas"] == (0.5, 0.999) for o in algo.optimizers.values() for g in o.param_groups)
    moved = []
    for index in range(4):
        before = torch.cat([p.detach().reshape(-1) for p in algo.agent.actor.parameters()])
        info = algo.update(random_batch(seed=index), index)
        after = torch.cat([p.detach().reshape(-1) for p in algo.agent.actor.parameters()])
        moved.append(not torch.equal(before, after))
        assert moved[-1] == ("train/actor_loss" in info)
    assert moved == [True, False, False, True]


def test_crossq_refuses_a_tau_it_would_ignore(tmp_path):
    result = run_cli("train", "crossq", "--env", "Pendulum-v1", "--steps", "10", "--tau", "0.01",
                     "--run-dir", str(tmp_path / "run"))
    assert result.returncode != 0
    assert "tau does nothing in CrossQ" in result.stderr and "leave --tau unset" in result.stderr
    assert not (tmp_path / "run").exists()


def test_droq_presets():
    droq = sac.SPEC.make_config("Pendulum-v1", "droq")
    assert (droq.utd_ratio, droq.policy_delay, droq.critic_dropout, droq.critic_layer_norm) == (
        20,
        20,
        0.01,
        True,
    )
    assert droq.actor_lr == 3e-4  # a named preset replaces the env's ...
    both = sac.SPEC.make_config("Pendulum-v1", "pendulum-droq")
    assert both.actor_lr == 1e-3 and both.critic_layer_norm  # ... so this one holds both
    assert (both.utd_ratio, both.policy_delay, both.learning_starts) == (10, 10, 500)
    assert sac.SPEC.make_config("Pendulum-v1").learning_starts == 1_000
    assert sac.SPEC.make_config("Pendulum-v1").critic_dropout == 0.0  # the auto preset is unchanged


def test_tqc_presets_follow_rl_zoo_or_the_paper_per_env_and_yield_to_the_user():
    envs = ("HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "Pusher-v5", "Pendulum-v1")
    drops = {env: tqc.SPEC.make_config(env).top_quantiles_to_drop_per_net for env in envs}
    assert drops == {
        "HalfCheetah-v5": 2,
        "Hopper-v5": 5,
        "Walker2d-v5": 2,
        "Pusher-v5": 2,
        "Pendulum-v1": 2,
    }
    paper = {
        env: tqc.SPEC.make_config(env, "mujoco-paper").top_quantiles_to_drop_per_net
        for env in envs[:3]
    }
    assert paper == {"HalfCheetah-v5": 0, "Hopper-v5": 5, "Walker2d-v5": 2}
    zoo, big = (
        tqc.SPEC.make_config("HalfCheetah-v5"),
        tqc.SPEC.make_config("HalfCheetah-v5", "mujoco-paper"),
    )
    # sb3-contrib's
    assert (zoo.n_critics, zoo.critic_hidden, zoo.learning_starts) == (2, (256, 256), 10_000)
    assert (big.n_critics, big.critic_hidden, big.learning_starts) == (5, (512, 512, 512), 10_000)
    assert (
        tqc.SPEC.make_config(
            "Hopper-v5", top_quantiles_to_drop_per_net=1
        ).top_quantiles_to_drop_per_net
        == 1
    )
    assert (
        tqc.SPEC.make_config(
            "Hopper-v5", "mujoco-paper", top_quantiles_to_drop_per_net=1
        ).top_quantiles_to_drop_per_net
        == 1
    )
    # no preset: the default
    assert tqc.SPEC.make_config("Hopper-v5", None).top_quantiles_to_drop_per_net == 2


def test_cli_trains_crossq_and_tqc(tmp_path):
    for algo in ("crossq", "tqc"):
        run_dir = tmp_path / algo
        result = run_cli(
            "train",
            algo,
            "--env",
            "Pendulum-v1",
            "--steps",
            "200",
            "--learning-starts",
            "100",
            "--hidden",
            "16",
            "16",
            "--critic-hidden",
            "16",
            "16",
            "--eval-every",
            "200",
            "--eval-episodes",
            "1",
            "--batch-size",
            "32",
            "--run-dir",
            str(run_dir),
            "--no-progress",
            "--no-tensorboard",
            cwd=tmp_path,
        )
        assert result.returncode == 0, result.stderr
        assert "final evaluation" in result.stdout
        assert load_checkpoint(RunDir(run_dir).last)["algo"] == algo
