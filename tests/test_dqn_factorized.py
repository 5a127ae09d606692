"""dqn-grid --factorized (DecQN): K*m outputs, the mean joint value, its target, resume, export."""

from __future__ import annotations

import dataclasses
import itertools
import json

import numpy as np
import pytest
import torch
from conftest import SMALL, assert_clean_error, run_cli

import helmsman
from helmsman.algos import ALGORITHMS, dqn_grid
from helmsman.core.buffers import Batch
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.tools.export import export_policy, load_exported
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import RunDir

OBS_DIM, ACT_DIM = 3, 2
LOW = np.array([-1.0, 0.0], np.float32)  # asymmetric about 0, a different width per dimension
HIGH = np.array([3.0, 0.5], np.float32)
SPEC = ALGORITHMS["dqn-grid"]

# TorchScript is deprecated in recent torch, but it is what LibTorch loads.
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory


def policy(bins: int = 5, hidden: tuple[int, ...] = (16,), seed: int = 0):
    torch.manual_seed(seed)
    cfg = dqn_grid.DQNGridConfig(hidden=hidden, bins=bins, factorized=True)
    return dqn_grid.make_policy(OBS_DIM, ACT_DIM, LOW, HIGH, cfg)


def batch(b: int = 64, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(b, OBS_DIM, generator=g),
        action=torch.rand(b, ACT_DIM, generator=g) * 2 - 1,
        reward=torch.randn(b, generator=g),
        next_obs=torch.randn(b, OBS_DIM, generator=g),
        terminated=(torch.rand(b, generator=g) < 0.3).float(),
        truncated=(torch.rand(b, generator=g) < 0.3).float(),
    )


def utilities64(net: torch.nn.Module, obs: torch.Tensor) -> np.ndarray:
    """The per-dimension utilities ``[B, m, K]`` of a ``Linear-ReLU-...-Linear`` MLP in float64,
    by hand from its weights."""
    h = obs.double().numpy()
    for layer in net.q:
        if isinstance(layer, torch.nn.Linear):
            h = h @ layer.weight.detach().double().numpy().T + layer.bias.detach().double().numpy()
        else:
            assert isinstance(layer, torch.nn.ReLU)
            h = np.maximum(h, 0.0)
    return h.reshape(len(h), net.action_dim, net.bins)


# -- the head -------------------------------------------------------------------------------------
def test_the_head_has_k_times_m_outputs_and_no_joint_grid():
    p = policy(bins=5)
    assert isinstance(p, dqn_grid.FactorizedQPolicy)
    assert p.q[-1].out_features == 5 * ACT_DIM
    assert p(torch.zeros(7, OBS_DIM)).shape == (7, ACT_DIM, 5)
    assert "grid" not in p.state_dict() and p.values.tolist() == pytest.approx(
        np.linspace(-1, 1, 5).tolist()
    )
    # the joint head keeps its K^m outputs and its state_dict keys
    joint = dqn_grid.make_policy(OBS_DIM, ACT_DIM, LOW, HIGH, dqn_grid.DQNGridConfig(hidden=(16,)))
    assert joint.q[-1].out_features == 3**ACT_DIM and {"grid", "place"} <= set(joint.state_dict())


def test_halfcheetah_at_three_bins_builds_18_outputs_and_trains_a_few_steps(tmp_path):
    run = helmsman.train("dqn-grid", "HalfCheetah-v5", preset=None, bins=3, factorized=True,
                         steps=40, learning_starts=20, batch_size=8, hidden=(16,), eval_every=40,
                         eval_episodes=1, log_every=20, buffer_size=100, progress=False,
                         run_dir=str(tmp_path / "r"), tensorboard=False)
    assert run.step == 40 and np.isfinite(read_metrics(tmp_path / "r")["train/q_loss"]).all()
    q = helmsman.load(tmp_path / "r").policy.q
    assert q[-1].out_features == 18  # 3 * 6, where the joint head would have 3^6 = 729


def test_greedy_is_the_per_dimension_argmax_and_the_joint_argmax_of_the_mean():
    p = policy(bins=5)
    obs = torch.randn(200, OBS_DIM) * 3
    with torch.no_grad():
        u = utilities64(p, obs)  # [B, m, K]
        greedy = p.greedy(obs).numpy()
    np.testing.assert_array_equal(greedy, np.linspace(-1, 1, 5)[u.argmax(-1)].astype(np.float32))
    # the brute force over all K^m joint actions of the mean of utilities picks the same action
    joint = np.array(list(itertools.product(range(5), repeat=ACT_DIM)))  # [K^m, m]
    mean = u[:, np.arange(ACT_DIM), joint].mean(-1)  # [B, K^m]
    np.testing.assert_array_equal(joint[mean.argmax(-1)], u.argmax(-1))
    # in env units, in bounds
    act = p.act(obs.numpy())
    assert act.shape == (200, ACT_DIM) and ((act >= LOW) & (act <= HIGH)).all()


def test_q_of_an_action_is_the_mean_of_its_utilities_in_float64():
    p = policy(bins=4)
    obs = torch.randn(32, OBS_DIM)
    idx = torch.randint(4, (32, ACT_DIM))
    with torch.no_grad():
        q = dqn_grid.value_at(p(obs), idx).numpy()
    u = utilities64(p, obs)
    expected = np.array([np.mean([u[b, d, idx[b, d]] for d in range(ACT_DIM)]) for b in range(32)])
    np.testing.assert_allclose(q, expected, rtol=1e-6, atol=1e-6)
    assert not np.allclose(q, u[np.arange(32), :, idx[:, 0]].sum(-1))  # the mean, not a sum


@pytest.mark.parametrize("double_q", [True, False])
def test_the_target_picks_per_dimension_and_averages_on_a_tiny_net(double_q):
    cfg = dqn_grid.DQNGridConfig(hidden=(4,), bins=3, gamma=0.5, factorized=True, double_q=double_q)
    torch.manual_seed(0)
    agent = dqn_grid.DQNAgent(OBS_DIM, ACT_DIM, LOW, HIGH, cfg)
    with torch.no_grad():
        for w in agent.target.parameters():
            w.add_(0.5 * torch.randn_like(w))  # so that online and target disagree
    b = batch(16)
    digits = torch.randint(3, (16, ACT_DIM))
    b = b._replace(action=agent.policy.values[digits])
    loss, q_mean = dqn_grid.q_loss(agent, b, cfg)

    online, target = utilities64(agent.policy, b.next_obs), utilities64(agent.target, b.next_obs)
    now = utilities64(agent.policy, b.obs)
    errors = []
    for i in range(16):
        pick = [int(np.argmax((online if double_q else target)[i, d])) for d in range(ACT_DIM)]
        next_q = np.mean([target[i, d, pick[d]] for d in range(ACT_DIM)])
        y = float(b.reward[i]) + 0.5 * (1.0 - float(b.terminated[i])) * next_q
        q = np.mean([now[i, d, int(digits[i, d])] for d in range(ACT_DIM)])
        errors.append(q - y)
    e = np.abs(np.array(errors))
    huber = np.where(e < 1.0, 0.5 * e**2, e - 0.5).mean()
    assert float(loss.detach()) == pytest.approx(huber, rel=1e-5, abs=1e-6)
    q64 = [np.mean(now[i, np.arange(ACT_DIM), digits[i].numpy()]) for i in range(16)]
    assert float(q_mean) == pytest.approx(np.mean(q64), rel=1e-5, abs=1e-6)
    # the online and target picks differ somewhere, so the two targets really differ
    assert (online.argmax(-1) != target.argmax(-1)).any()


@pytest.mark.parametrize("bins", [3, 4, 11])
def test_indices_round_trip_through_the_stored_action_at_asymmetric_bounds(bins):
    p = policy(bins=bins)
    digits = torch.tensor(list(itertools.product(range(bins), repeat=ACT_DIM)))  # every action
    unit = p.unit_of(digits)  # what the buffer stores, on [-1, 1]
    for stored in (unit, unit.half().float(), unit.bfloat16().float()):
        assert torch.equal(p.index_of(stored), digits)
    env = p.to_env(unit)
    assert ((env >= torch.from_numpy(LOW)) & (env <= torch.from_numpy(HIGH))).all()
    torch.testing.assert_close(env[:, 0].unique(), torch.linspace(-1.0, 3.0, bins))
    torch.testing.assert_close(env[:, 1].unique(), torch.linspace(0.0, 0.5, bins))
    back = (env - p.action_loc) / p.action_scale  # from env units, in float32
    assert torch.equal(p.index_of(back), digits)


def test_exploration_draws_each_dimension_uniformly_and_independently():
    p = policy(bins=3)
    torch.manual_seed(1)
    draws = p.index_of(p.random_units(30_000, torch.device("cpu"))).numpy()  # [N, m]
    joint = np.bincount(draws[:, 0] * 3 + draws[:, 1], minlength=9) / len(draws)
    np.testing.assert_allclose(joint, 1 / 9, atol=0.01)  # uniform on all K^m joint actions
    one = p.random_action()
    assert one.shape == (ACT_DIM,) and set(one.tolist()) <= {-1.0, 0.0, 1.0}
    acted = p.act(np.zeros((500, OBS_DIM), np.float32), deterministic=False, epsilon=1.0)
    assert len(np.unique(acted, axis=0)) == 9


# -- the refusal ----------------------------------------------------------------------------------
def test_factorized_takes_a_grid_the_joint_head_refuses_and_checks_k_times_m(tmp_path):
    with pytest.raises(HelmsmanError, match="10\\^7 = 10,000,000"):
        dqn_grid.check_grid(10, 7, 256, 256, 65_536, "Pusher-v5")
    assert dqn_grid.check_factorized(10, 7, 65_536, "Pusher-v5") == 70
    with pytest.raises(HelmsmanError) as err:
        dqn_grid.check_factorized(10, 7, 69, "Pusher-v5")
    message = str(err.value)
    assert "10x7 = 70 Q outputs, more than --max-actions 69" in message and "--bins" in message
    # refused before anything is written, in one line on the command line
    with pytest.raises(HelmsmanError, match="70 Q outputs"):
        helmsman.train("dqn-grid", "Pusher-v5", steps=10, bins=10, factorized=True,
                       max_actions=69, run_dir=str(tmp_path / "r"))
    assert not (tmp_path / "r").exists()
    result = run_cli("train", "dqn-grid", "--env", "Pusher-v5", "--bins", "10", "--factorized",
                     "--max-actions", "69", "--steps", "10", cwd=tmp_path)
    assert_clean_error(result, "70 Q outputs")


def test_the_discretization_count_table_gives_the_factorized_outputs():
    from helmsman.studies import discretization as dz

    lines = [line for line in dz.count_table().splitlines() if line.startswith("| ")]
    assert "K·m (--factorized), K = 3 / 5 / 11" in lines[0]
    for env, m in dz.SUITE.items():
        row = next(line for line in lines if line.startswith(f"| {env} "))
        last = row.strip().strip("|").split("|")[-1].strip()
        counts = [dqn_grid.check_factorized(k, m, dz.MAX_ACTIONS, env) for k in dz.GRID_BINS]
        assert last == " / ".join(f"{n:,}" for n in counts)
    humanoid = next(line for line in lines if line.startswith("| Humanoid"))
    # every joint grid of Humanoid's 17 dimensions is refused; the factorized heads are small
    assert humanoid.count("refused") == 3 and "| 51 / 85 / 187 " in humanoid


def test_the_flag_is_in_help(capsys):
    with pytest.raises(SystemExit):
        main(["train", "dqn-grid", "--help"])
    text = capsys.readouterr().out
    assert "--factorized" in text and "DecQN" in text


# -- a run: resume, config.json, load, evaluate, export -------------------------------------------
def config(run_dir, env: str = "Pendulum-v1", **overrides):
    return SPEC.make_config(env, None, run_dir=str(run_dir),
                            **{**SMALL, "steps": 500, "bins": 5, "factorized": True, **overrides})


def without_time(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if not k.startswith("time/")}


def test_a_cut_and_resumed_run_equals_the_uninterrupted_one(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    full = SPEC.train(config(a))
    first = SPEC.train(config(b), stop_at=250)
    assert first.interrupted and first.step == 250
    second = SPEC.train(SPEC.config_from_run(b), resume=True)
    assert second.step == full.step == 500 and not second.interrupted
    ma, mb = (without_time(read_metrics(p)) for p in (a, b))
    assert {"eval/return", "train/q_loss", "train/q_mean"} <= set(ma)
    assert ma == mb
    assert all(np.isfinite(np.asarray(v, dtype=float)).all() for v in ma.values())
    la, lb = load_checkpoint(RunDir(a).last), load_checkpoint(RunDir(b).last)
    for k, v in la["agent"].items():
        assert torch.equal(v, lb["agent"][k]), k
    assert la["agent"]["policy.q.4.weight"].shape == (5, 32)  # K*m = 5*1 outputs (Pendulum)
    stored = json.loads(RunDir(a).config.read_text())["config"]
    assert stored["factorized"] is True and SPEC.config_from_run(a).factorized is True

    # On one action dimension the mean over dimensions is the joint value and K*m = K^m: the
    # factorized run is the joint run bit for bit (the same draws, losses and weights).
    joint = tmp_path / "joint"
    SPEC.train(config(joint, factorized=False))
    assert without_time(read_metrics(joint)) == ma
    lj = load_checkpoint(RunDir(joint).last)["agent"]
    assert {k for k in lj if ".q." in k} == {k for k in la["agent"] if ".q." in k}
    for k, v in lj.items():
        if ".q." in k:
            assert torch.equal(v, la["agent"][k]), k


def test_an_old_config_json_without_the_field_reads_as_the_joint_head(tmp_path):
    run = RunDir(tmp_path / "old").create()
    values = dataclasses.asdict(SPEC.make_config("Pendulum-v1", None))
    del values["factorized"]
    run.config.write_text(json.dumps({"algo": "dqn-grid", "config": values}))
    assert SPEC.config_from_run(run.path).factorized is False


@pytest.fixture(scope="module")
def reacher(tmp_path_factory):
    """A short factorized run on Reacher-v5 (2 action dimensions, 5 bins each)."""
    root = tmp_path_factory.mktemp("factorized")
    SPEC.train(config(root / "r", "Reacher-v5", steps=400, eval_every=400))
    return root / "r"


def test_a_reacher_run_loads_evaluates_and_exports(reacher, tmp_path):
    metrics = read_metrics(reacher)
    assert np.isfinite(metrics["train/q_loss"]).all() and np.isfinite(metrics["eval/return"]).all()
    run = helmsman.load(reacher, "last")
    assert isinstance(run.policy, dqn_grid.FactorizedQPolicy)
    assert run.policy.q[-1].out_features == 10  # 5 bins on each of Reacher's 2 dimensions
    result = run.evaluate(episodes=2, seed=5)
    assert np.isfinite(result["mean_return"]) and result["episodes"] == 2
    obs = np.random.default_rng(0).normal(size=(64, 10)).astype(np.float32) * 3
    with torch.no_grad():
        reference = run.policy.deterministic_action(torch.from_numpy(obs)).numpy()
    assert np.isin(reference, np.linspace(-1, 1, 5).astype(np.float32)).all()  # Reacher's [-1, 1]
    for fmt in ("onnx", "torchscript"):
        out = tmp_path / f"policy.{fmt}"
        exported = export_policy(reacher, fmt, out=out, checkpoint="last")
        assert exported.ok and exported.in_bounds and exported.max_abs_diff <= 1e-5
        np.testing.assert_array_equal(load_exported(out, fmt)(obs), reference)


@pytest.mark.slow  # a few minutes on 2 cores: 15k steps of Pendulum-v1 (pendulum preset)
def test_factorized_k11_learns_pendulum(tmp_path):
    helmsman.train("dqn-grid", "Pendulum-v1", bins=11, factorized=True, steps=15_000,
                   eval_every=5_000, eval_episodes=10, run_dir=str(tmp_path / "r"),
                   progress=False, tensorboard=False, seed=0)
    (step, mean_return), *_ = read_metrics(tmp_path / "r")["eval/return"][::-1]
    assert step == 15_000 and mean_return > -400  # a random policy scores about -1,200
