"""Tests for the networks users choose (issue 43, item 5): --actor-hidden, --critic-hidden,
--activation, --layer-norm, --residual (SimBa's blocks) and an encoder named by import path.

Each flag changes the modules as it says; the defaults build every algorithm's networks of before
(keys, shapes, initial values and the random draws, against a list written from main's code);
runs with non-default networks resume bit-exactly, load, and export to ONNX equal to torch.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import SMALL
from torch import nn

import helmsman
from helmsman.algos import ALGORITHMS, crossq, dqn_grid, ppo, reinforce, sac, td3, tqc, trpo
from helmsman.core.nets import (
    CriticEnsemble,
    EnsembleResidualBlock,
    NetSpec,
    ResidualBlock,
)
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.tools.export import export_policy, load_exported, sample_observations
from helmsman.training import networks, onpolicy
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import RunDir

OBS, ACT = 5, 2
LOW, HIGH = np.array([-1.0, 0.0]), np.array([2.0, 0.5])
MAIN = json.loads((Path(__file__).parent / "data" / "net_keys_main.json").read_text())
"""Each default agent's state_dict keys, shapes and value sums at seed 0, and the next draw after
building it, written by main's code before this change."""

AGENTS = {  # name -> (agent class, config class, extra config)
    "sac": (sac.SACAgent, sac.SACConfig, {}),
    "td3": (td3.TD3Agent, td3.TD3Config, {}),
    "crossq": (crossq.CrossQAgent, crossq.CrossQConfig, {}),
    "tqc": (tqc.TQCAgent, tqc.TQCConfig, {}),
    "dqn-grid": (dqn_grid.DQNAgent, dqn_grid.DQNGridConfig, {"bins": 3}),
    "ppo": (onpolicy.ActorCritic, ppo.PPOConfig, {}),
    "trpo": (onpolicy.ActorCritic, trpo.TRPOConfig, {}),
    "reinforce": (onpolicy.ActorCritic, reinforce.REINFORCEConfig, {}),
}


def agent(name: str, **fields) -> nn.Module:
    agent_class, config_class, extra = AGENTS[name]
    return agent_class(OBS, ACT, LOW, HIGH, config_class(**{**extra, **fields}))


def actor_trunk(name: str, a: nn.Module) -> nn.Sequential:
    """The actor's hidden layers (dqn-grid: the Q network's)."""
    if name == "dqn-grid":
        return a.policy.q
    return a.actor.net if name == "td3" else a.actor.trunk


def critic_of(a: nn.Module) -> nn.Module:
    return a.policy.q if isinstance(a, dqn_grid.DQNAgent) else a.critic


def linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


# -- the defaults are the networks of before ------------------------------------------------------
@pytest.mark.parametrize("name", sorted(AGENTS))
def test_default_networks_are_mains(name):
    torch.manual_seed(0)
    sd = agent(name).state_dict()
    after = float(torch.rand(()))
    assert [[k, list(v.shape)] for k, v in sd.items()] == MAIN[name]["keys"]
    np.testing.assert_allclose([float(v.double().sum()) for v in sd.values()], MAIN[name]["sums"],
                               rtol=1e-6, atol=1e-6)
    assert after == pytest.approx(MAIN[name]["after"], abs=1e-7)  # the same number of draws


# -- each flag changes the modules as it says -----------------------------------------------------
ACTORS = ["sac", "td3", "crossq", "tqc", "ppo", "trpo", "reinforce"]


@pytest.mark.parametrize("name", ACTORS)
def test_actor_and_critic_widths_are_their_own(name):
    a = agent(name, actor_hidden=(24, 20, 12), critic_hidden=(40,))
    widths = [m.out_features for m in linears(actor_trunk(name, a))]
    assert widths[:3] == [24, 20, 12]
    critic = critic_of(a)
    if isinstance(critic, CriticEnsemble):
        assert [w.shape[-1] for w in critic.weights] == [40, 1 if name != "tqc" else 25]
    else:  # the value network
        assert [m.out_features for m in linears(critic)] == [40, 1]


@pytest.mark.parametrize("name", ["sac", "ppo", "dqn-grid"])
def test_hidden_sets_both_unless_they_are_given(name):
    a = agent(name, hidden=(16, 16))
    assert [m.out_features for m in linears(actor_trunk(name, a))][:2] == [16, 16]
    b = agent(name, hidden=(16, 16), critic_hidden=(8,))
    assert critic_widths(a)[0] == 16 and critic_widths(b)[0] == 8
    if name != "dqn-grid":  # the actor keeps --hidden
        assert [m.out_features for m in linears(actor_trunk(name, b))][:2] == [16, 16]


def critic_widths(a: nn.Module) -> list[int]:
    critic = critic_of(a)
    if isinstance(critic, CriticEnsemble):
        return [w.shape[-1] for w in critic.weights]
    return [m.out_features for m in linears(critic)]


@pytest.mark.parametrize("name", sorted(AGENTS))
@pytest.mark.parametrize("activation", ["elu", "silu", "gelu", "tanh", "relu"])
def test_the_activation_is_every_hidden_layers(name, activation):
    kinds = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "silu": nn.SiLU, "gelu": nn.GELU}
    a = agent(name, activation=activation)
    trunk = actor_trunk(name, a)
    found = {type(m) for m in trunk if type(m) in kinds.values()}
    assert found == {kinds[activation]}
    critic = critic_of(a)
    if isinstance(critic, CriticEnsemble):
        assert critic.activation is getattr(torch, activation, None) or isinstance(
            critic.activation, kinds[activation])
    else:
        assert {type(m) for m in critic if type(m) in kinds.values()} == {kinds[activation]}


@pytest.mark.parametrize("name", ["sac", "td3", "tqc", "ppo", "dqn-grid"])
def test_layer_norm_follows_every_hidden_linear_layer(name):
    a = agent(name, hidden=(16, 16, 16), critic_hidden=(16, 16, 16), layer_norm=True)
    trunk = list(actor_trunk(name, a))
    norms = [i for i, m in enumerate(trunk) if isinstance(m, nn.LayerNorm)]
    assert len(norms) == 3 and all(isinstance(trunk[i - 1], nn.Linear) for i in norms)
    critic = critic_of(a)
    if isinstance(critic, CriticEnsemble):
        assert len(critic.norm_weights) == 3
    else:
        assert sum(isinstance(m, nn.LayerNorm) for m in critic) == 3
    assert not any(isinstance(m, nn.LayerNorm) for m in actor_trunk(name, agent(name)))


@pytest.mark.parametrize("name", ["sac", "td3", "tqc", "ppo", "trpo", "reinforce", "dqn-grid"])
def test_residual_blocks_are_simbas(name):
    if name == "dqn-grid":  # the Q network reads the critic widths
        a = agent(name, critic_hidden=(48, 48, 48), residual=True)
        blocks = [m for m in a.policy.q if isinstance(m, ResidualBlock)]
        assert len(blocks) == 3
        return
    a = agent(name, actor_hidden=(32, 32), critic_hidden=(48, 48, 48), residual=True)
    trunk = list(actor_trunk(name, a))
    blocks = [m for m in trunk if isinstance(m, ResidualBlock)]
    assert len(blocks) == 2 and isinstance(trunk[0], nn.Linear)
    norm = next(m for m in trunk if isinstance(m, nn.LayerNorm))
    assert trunk.index(norm) == 3  # the final LayerNorm after the blocks
    inner = list(blocks[0].mlp)
    assert isinstance(inner[0], nn.LayerNorm)  # pre-LayerNorm
    assert [m.out_features for m in inner if isinstance(m, nn.Linear)] == [128, 32]  # 4x inside
    x = torch.randn(3, 32)
    torch.testing.assert_close(blocks[0](x), x + blocks[0].mlp(x))  # the skip connection
    critic = critic_of(a)
    if isinstance(critic, CriticEnsemble):
        assert len(critic.blocks) == 3 and all(
            isinstance(b, EnsembleResidualBlock) for b in critic.blocks)
        assert critic(torch.randn(4, OBS), torch.randn(4, ACT)).shape[:2] == (critic.n, 4)
    else:
        assert sum(isinstance(m, ResidualBlock) for m in critic) == 3


def test_the_residual_ensemble_equals_its_members_as_modules():
    """Each member of the batched residual critic computes what a ResidualBlock stack with its
    parameters would, and ``detach``/``members`` keep their meaning."""
    torch.manual_seed(0)
    net = NetSpec((16, 16), activation=nn.GELU, layer_norm=True, residual=True)
    critic = CriticEnsemble(OBS, ACT, net, n=3)
    obs, action = torch.randn(6, OBS), torch.randn(6, ACT)
    q = critic(obs, action)
    for m in range(3):
        body = net.replace(layer_norm=True).body(OBS + ACT, 1)
        sd = {"0.weight": critic.weights[0][m].T, "0.bias": critic.biases[0][m, 0],
              "3.weight": critic.final_norm[0][m, 0], "3.bias": critic.final_norm[1][m, 0],
              "4.weight": critic.weights[1][m].T, "4.bias": critic.biases[1][m, 0]}
        for i, block in enumerate(critic.blocks, start=1):
            sd.update({f"{i}.mlp.0.weight": block.norm_weight[m, 0],
                       f"{i}.mlp.0.bias": block.norm_bias[m, 0],
                       f"{i}.mlp.1.weight": block.inner_weight[m].T,
                       f"{i}.mlp.1.bias": block.inner_bias[m, 0],
                       f"{i}.mlp.2.weight": block.inner_norm[0][m, 0],
                       f"{i}.mlp.2.bias": block.inner_norm[1][m, 0],
                       f"{i}.mlp.4.weight": block.outer_weight[m].T,
                       f"{i}.mlp.4.bias": block.outer_bias[m, 0]})
        body.load_state_dict(sd)
        torch.testing.assert_close(q[m], body(torch.cat([obs, action], -1)).squeeze(-1))
    torch.testing.assert_close(critic(obs, action, members=1), q[:1])
    action.requires_grad_(True)
    critic(obs, action, detach=True).sum().backward()
    assert action.grad is not None and all(p.grad is None for p in critic.parameters())


# -- bad inputs: one sentence each ----------------------------------------------------------------
@pytest.mark.parametrize(
    "algo, fields, message",
    [
        ("sac", {"actor_hidden": (0,)}, "actor_hidden widths must be positive"),
        ("ppo", {"critic_hidden": (64, -1)}, "critic_hidden widths must be positive"),
        ("sac", {"activation": "swish"}, "activation must be one of 'relu', 'tanh'"),
        ("td3", {"residual": True, "hidden": ()}, "residual needs at least one actor width"),
        ("ppo", {"residual": True, "hidden": (64, 32)}, "residual blocks need one width"),
        ("crossq", {"residual": True}, "batch renormalization"),
        ("sac", {"residual": True, "critic_dropout": 0.01}, "take no dropout"),
        ("dqn-grid", {"actor_hidden": (8,)}, "has no actor network"),
        ("sac", {"encoder": "not a path"}, "encoder must be package.module:function"),
    ],
)
def test_bad_network_choices_are_refused_in_one_sentence(algo, fields, message):
    with pytest.raises(HelmsmanError, match=message) as err:
        ALGORITHMS[algo].make_config("Pendulum-v1", None, **fields)
    text = str(err.value)
    assert text.replace("e.g. ", "").count(". ") == 0 and text.endswith(".")


def test_bad_flags_exit_non_zero_with_the_sentence(tmp_path, capsys):
    for argv, message in [(["--actor-hidden", "0"], "actor_hidden widths must be positive"),
                          (["--activation", "swish"], "invalid choice 'swish'")]:
        try:
            code = main(["train", "sac", "--env", "Pendulum-v1", "--steps", "10",
                         "--run-dir", str(tmp_path / "x"), *argv])
        except SystemExit as exc:  # the CLI parser's own refusal of an unknown choice
            code = exc.code
        assert code != 0 and message in " ".join(capsys.readouterr().err.split())
        assert not (tmp_path / "x").exists()  # nothing written


def test_widths_flags_take_commas_or_spaces(tmp_path):
    from helmsman.tools.cli import _comma_lists

    argv = ["--actor-hidden", "256,128", "--critic-hidden=64,64,64", "--hidden", "32", "32",
            "--env-kwargs", "a=1,2"]
    assert _comma_lists(argv, sac.SACConfig) == [
        "--actor-hidden", "256", "128", "--critic-hidden", "64", "64", "64", "--hidden", "32",
        "32", "--env-kwargs", "a=1,2"]
    run = tmp_path / "r"
    assert main(["train", "ppo", "--env", "Pendulum-v1", "--steps", "64", "--n-steps", "64",
                 "--batch-size", "64", "--no-progress", "--no-tensorboard", "--actor-hidden",
                 "8,8", "--critic-hidden", "12,12,12", "--activation", "elu", "--layer-norm",
                 "--run-dir", str(run)]) == 0
    stored = json.loads(RunDir(run).config.read_text())["config"]
    assert stored["actor_hidden"] == [8, 8] and stored["critic_hidden"] == [12, 12, 12]
    assert stored["activation"] == "elu" and stored["layer_norm"] is True


def test_the_flags_are_in_help(capsys):
    for algo in ("sac", "ppo"):
        with pytest.raises(SystemExit):
            main(["train", algo, "--help"])
        text = capsys.readouterr().out
        for flag in ("--actor-hidden", "--critic-hidden", "--activation", "--layer-norm",
                     "--residual", "--encoder"):
            assert flag in text, (algo, flag)


# -- resume, load and export ----------------------------------------------------------------------
CHOICES = dict(actor_hidden=(16, 16), critic_hidden=(24, 24, 24), activation="gelu",
               layer_norm=True, residual=True)
ON_POLICY = dict(num_envs=2, n_steps=64, batch_size=64, eval_every=256, eval_episodes=1,
                 log_every=128, progress=False, tensorboard=False, steps=512)


def small(algo: str, run_dir: Path, **over):
    spec = ALGORITHMS[algo]
    base = dict(SMALL, steps=500) if spec.loop == "off-policy" else dict(ON_POLICY)
    base.pop("hidden", None)
    return spec.make_config("Pendulum-v1", None, run_dir=str(run_dir),
                            **{**base, **CHOICES, **over})


@pytest.mark.parametrize("algo, cut", [("sac", 250), ("ppo", 200)])
def test_non_default_networks_resume_bit_exactly(algo, cut, tmp_path):
    spec = ALGORITHMS[algo]
    a, b = tmp_path / "a", tmp_path / "b"
    spec.train(small(algo, a))
    assert spec.train(small(algo, b), stop_at=cut).interrupted
    stored = json.loads(RunDir(b).config.read_text())["config"]
    assert {k: stored[k] for k in CHOICES} == {
        k: list(v) if isinstance(v, tuple) else v for k, v in CHOICES.items()}
    spec.train(spec.config_from_run(b), resume=True)
    strip = lambda m: {k: v for k, v in m.items() if not k.startswith("time/")}  # noqa: E731
    assert strip(read_metrics(a)) == strip(read_metrics(b))
    la, lb = load_checkpoint(RunDir(a).last), load_checkpoint(RunDir(b).last)
    assert any("blocks" in k for k in la["agent"]) or any(".mlp." in k for k in la["agent"])
    for k, v in la["agent"].items():
        assert torch.equal(v, lb["agent"][k]), k
    policy = helmsman.load(a, "last").policy
    assert sum(isinstance(m, ResidualBlock) for m in policy.modules()) == 2
    assert any(isinstance(m, nn.GELU) for m in policy.modules())


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_a_residual_layer_norm_gelu_actor_exports_equal_to_torch(fmt, tmp_path):
    if fmt == "onnx":
        pytest.importorskip("onnxruntime")
    run_dir = tmp_path / "run"
    ALGORITHMS["sac"].train(small("sac", run_dir, steps=250))
    result = export_policy(run_dir, fmt, tmp_path / f"policy.{fmt}", "last")
    assert result.ok and result.max_abs_diff <= 1e-5
    policy = helmsman.load(run_dir, "last").policy
    space = gym_box(run_dir)
    obs = sample_observations(space, policy, 512, seed=3)
    exported = load_exported(result.path, fmt)(obs)
    with torch.no_grad():
        reference = policy.deterministic_action(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(exported, reference, rtol=0, atol=1e-5)


def gym_box(run_dir: Path):
    import gymnasium as gym

    spaces = helmsman.api.spaces_of(load_checkpoint(RunDir(run_dir).last))
    return gym.spaces.Box(spaces["obs_low"].astype(np.float32),
                          spaces["obs_high"].astype(np.float32))


# -- an encoder from Python -----------------------------------------------------------------------
class TanhEncoder(nn.Module):
    """A user's encoder: a linear map to 6 features and a tanh, with the ``out_dim`` the factory
    reads."""

    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        self.proj = nn.Linear(obs_dim, 6)
        self.out_dim = 6

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.proj(obs))


def test_an_encoder_from_python_is_stored_and_loads_only_when_trusted(tmp_path, monkeypatch):
    run_dir = tmp_path / "enc"
    cfg = dict(SMALL, steps=300)
    run = helmsman.train("sac", "Pendulum-v1", preset=None, encoder=TanhEncoder,
                         run_dir=str(run_dir), **cfg)
    stored = json.loads(RunDir(run_dir).config.read_text())["config"]
    assert stored["encoder"] == f"{TanhEncoder.__module__}:TanhEncoder"
    assert isinstance(run.policy.trunk.encoder, TanhEncoder)
    obs = np.zeros(3, dtype=np.float32)

    monkeypatch.setattr(networks, "_TRUSTED", {})  # a fresh process: nothing named yet
    with pytest.raises(HelmsmanError, match="names the encoder .*pass --trust-env-code"):
        helmsman.load(run_dir)
    with pytest.raises(HelmsmanError, match="--trust-env-code"):
        export_policy(run_dir, "torchscript", tmp_path / "p.pt")
    with pytest.raises(HelmsmanError, match="--trust-env-code"):
        helmsman.train("sac", run_dir=str(run_dir), resume=True, steps=400)
    loaded = helmsman.load(run_dir, trust_env_code=True)
    assert isinstance(loaded.policy.trunk.encoder, TanhEncoder)
    np.testing.assert_array_equal(loaded.act(obs), run.act(obs))
    assert export_policy(run_dir, "torchscript", tmp_path / "p.pt", trust_env_code=True).ok


def test_an_encoder_that_cannot_be_found_again_is_refused():
    with pytest.raises(HelmsmanError, match="top level of an importable module"):
        helmsman.train("sac", "Pendulum-v1", steps=10, encoder=lambda obs_dim: None)
