"""Every registered algorithm through the same calls: config, train, resume, load, evaluate, export.

The one resume-equals-uninterrupted test, parametrized over :data:`helmsman.algos.ALGORITHMS`.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from conftest import SMALL

import helmsman
import helmsman.training.envs
from helmsman.algos import ALGORITHMS
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.tools.export import export_policy
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.registry import AlgorithmSpec
from helmsman.training.runs import RunDir

OFF_POLICY = dict(SMALL, steps=500)
ON_POLICY = dict(num_envs=2, n_steps=64, hidden=(16, 16), batch_size=64, eval_every=256,
                 eval_episodes=1, log_every=128, progress=False, tensorboard=False, steps=512)
# What makes each one small, and the paths worth running (DroQ's critics for SAC, a short warm-up
# of CrossQ's Batch Renormalization, a 5-bin grid).
EXTRA = {
    "sac": dict(utd_ratio=2, policy_delay=2, critic_dropout=0.01, critic_layer_norm=True),
    "td3": {},
    "ddpg": {},
    "crossq": dict(critic_hidden=(32, 32), renorm_warmup_steps=100, renorm_relax_steps=100),
    "tqc": dict(critic_hidden=(32, 32), n_critics=3, n_quantiles=5),
    "dqn-grid": dict(bins=5),
    "ppo": dict(n_epochs=2, norm_obs=True, norm_reward=True),
    "trpo": dict(norm_obs=True),
    "reinforce": {},
    "a2c": dict(n_steps=16),
}
# Cases of the resume test beyond one per algorithm, as "ALGO+VARIANT": CAPS draws its spatial
# noise from the RNG the checkpoint restores, on SAC's delayed actor steps and PPO's minibatches;
# pink and OU exploration noise keep their own generator and sequence, which the cut at 250 leaves
# 50 steps into an episode (exploring from 200).
# The Beta policy (Chou et al. 2017) changes what is sampled and stored (PPO) and is trained through
# its implicit reparameterization (SAC).
VARIANTS = {
    "caps": dict(caps=True),
    "pink": dict(noise="pink"),
    "ou": dict(noise="ou"),
    "beta": dict(dist="beta"),
    "gsde": dict(gsde=True, gsde_sample_freq=8),
    "factorized": dict(factorized=True),  # dqn-grid's one head per dimension (DecQN)
}
# Off-policy sessions are cut between log rows with updates under way (the metric sums are mid-way);
# on-policy ones mid-rollout (2 envs x 64 steps: the cut at 200 is row 36 of the second rollout).
CUT = {"off-policy": 250, "on-policy": 200}


def config(spec: AlgorithmSpec, run_dir, extra: dict | None = None, **overrides):
    base = OFF_POLICY if spec.loop == "off-policy" else ON_POLICY
    names = {f.name for f in dataclasses.fields(spec.config)}
    base = {k: v for k, v in base.items() if k in names}  # A2C has no minibatches
    extra = EXTRA[spec.name] if extra is None else extra
    return spec.make_config(
        "Pendulum-v1", None, run_dir=str(run_dir), **{**base, **extra, **overrides}
    )


def without_time(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if not k.startswith("time/")}


def test_every_algorithm_is_registered_once_with_a_typed_spec():
    assert set(ALGORITHMS) == set(EXTRA)
    for name, spec in ALGORITHMS.items():
        assert isinstance(spec, AlgorithmSpec) and spec.name == name and spec.summary
        assert dataclasses.is_dataclass(spec.config) and spec.config.__dataclass_params__.frozen
        assert spec.loop in ("off-policy", "on-policy")
        for preset in spec.presets:  # every preset builds a valid config on some env
            assert isinstance(spec.make_config("Hopper-v5", preset), spec.config)
    # DDPG is TD3's code with its own config, not a copy of TD3's module
    assert ALGORITHMS["ddpg"].build is ALGORITHMS["td3"].build
    assert ALGORITHMS["ddpg"].make_config("Pendulum-v1", None).n_critics == 1


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory


@pytest.mark.parametrize(
    "case",
    [
        *EXTRA,
        "sac+caps",
        "ppo+caps",
        "td3+pink",
        "sac+ou",
        "ppo+beta",
        "sac+beta",
        "ppo+gsde",
        "sac+gsde",
        "dqn-grid+factorized",
    ],
)
def test_train_resume_load_evaluate_export(case, tmp_path, monkeypatch):
    name, _, variant = case.partition("+")
    spec, variant = ALGORITHMS[name], VARIANTS.get(variant, {})
    a, b = tmp_path / "a", tmp_path / "b"
    full = spec.train(config(spec, a, **variant))
    assert full.step == config(spec, a).steps
    assert not full.interrupted and full.last_eval is not None

    # RESUME: a session cut at CUT, then resumed, logs and ends exactly as the uninterrupted run
    first = spec.train(config(spec, b, **variant), stop_at=CUT[spec.loop])
    assert first.interrupted and first.step == CUT[spec.loop]
    ckpt = load_checkpoint(RunDir(b).last)
    assert (
        ckpt["loop"]["step"] == CUT[spec.loop] and (ckpt.get("env") or ckpt.get("envs")) is not None
    )
    if "noise" in variant:
        assert ckpt["noise"]["kind"] == variant["noise"]
        assert (
            variant["noise"] != "pink" or ckpt["noise"]["position"] == 50
        )  # mid-episode, mid-sequence
    second = spec.train(spec.config_from_run(b), resume=True)
    assert second.step == full.step and not second.interrupted
    ma, mb = without_time(read_metrics(a)), without_time(read_metrics(b))
    assert {"eval/return", "eval/action_jerk", "rollout/ep_return"} <= set(ma)
    assert ("train/caps_spatial" in ma) == ("caps" in variant)
    assert any(k.startswith("train/") for k in ma)
    assert ma == mb
    la, lb = load_checkpoint(RunDir(a).last), load_checkpoint(RunDir(b).last)
    for k, v in la["agent"].items():
        assert torch.equal(v, lb["agent"][k]), k
    stored_a, stored_b = (json.loads(RunDir(p).config.read_text())["config"] for p in (a, b))
    assert {**stored_a, "run_dir": str(b)} == stored_b

    # LOAD and EXPORT need no env: the checkpoint carries the sizes, bounds and spaces
    def no_env(*args, **kwargs):
        raise AssertionError("loading or exporting a policy made an env")

    with monkeypatch.context() as m:
        m.setattr(helmsman.training.envs.gym, "make", no_env)
        run = helmsman.load(a, "last")
        for k, v in run.policy.state_dict().items():  # the policy carries any running statistics
            assert torch.equal(v, la["actor"][k]), k
        exported = export_policy(a, "torchscript", tmp_path / "policy.pt", "last")
    assert exported.ok and exported.in_bounds and exported.max_abs_diff <= 1e-5

    # EVALUATE through the API and the CLI: the same deterministic episodes
    result = run.evaluate(episodes=2, seed=5)
    assert np.isfinite(result["mean_return"]) and result["episodes"] == 2
    action = run.act(np.zeros(3, np.float32))
    assert action.shape == (1,) and -2.0 <= float(action[0]) <= 2.0


def test_cli_evaluate_prints_the_same_as_the_api(tmp_path, capsys):
    spec = ALGORITHMS["td3"]
    spec.train(config(spec, tmp_path / "r", steps=300))
    expected = helmsman.load(tmp_path / "r").evaluate(episodes=2, seed=3)
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "r"), "--episodes", "2", "--seed", "3", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["mean_return"] == pytest.approx(expected["mean_return"])


@pytest.mark.parametrize("name", list(EXTRA))
def test_a_config_is_checked_when_it_is_built(name):
    spec = ALGORITHMS[name]
    with pytest.raises(
        HelmsmanError,
        match=f"invalid {spec.config.label} config: steps must be an integer, got '100'",
    ):
        spec.make_config("Pendulum-v1", steps="100")
    with pytest.raises(HelmsmanError, match="steps must be an integer, got 150.5"):
        spec.make_config("Pendulum-v1", steps=150.5)
    with pytest.raises(HelmsmanError, match="hidden must be a list of integers"):
        spec.make_config("Pendulum-v1", hidden=64)
    with pytest.raises(HelmsmanError, match="seed must be 0 or more"):
        spec.make_config("Pendulum-v1", seed=-1)
    with pytest.raises(HelmsmanError, match=f"unknown {spec.config.label} setting"):
        spec.make_config("Pendulum-v1", stpes=3)
    cfg = spec.make_config(
        "Pendulum-v1", steps=1e4, hidden=[8, 8]
    )  # integral floats and lists are read
    assert cfg.steps == 10_000 and isinstance(cfg.steps, int) and cfg.hidden == (8, 8)


def test_old_names_of_learning_rates_still_read(tmp_path):
    assert ALGORITHMS["ppo"].make_config("Pendulum-v1", learning_rate=1e-3).lr == 1e-3
    cfg = ALGORITHMS["reinforce"].make_config("Pendulum-v1", policy_lr=2e-3, value_lr=3e-3)
    assert (cfg.actor_lr, cfg.critic_lr) == (2e-3, 3e-3)
    assert ALGORITHMS["trpo"].make_config("Pendulum-v1", value_lr=4e-3).critic_lr == 4e-3
    with pytest.raises(HelmsmanError, match="sets 'lr' twice"):
        ALGORITHMS["ppo"].make_config("Pendulum-v1", lr=1e-3, learning_rate=1e-3)
    # a run folder written before the rename resumes under the new names
    run = RunDir(tmp_path / "old").create()
    values = dataclasses.asdict(ALGORITHMS["ppo"].make_config("Pendulum-v1", None))
    values["learning_rate"] = values.pop("lr")
    run.config.write_text(json.dumps({"algo": "ppo", "config": values}))
    assert ALGORITHMS["ppo"].config_from_run(run.path).lr == values["learning_rate"]


def test_crossq_runs_that_stored_tau_still_read_but_tau_is_refused(tmp_path):
    spec = ALGORITHMS["crossq"]
    run = RunDir(tmp_path / "old").create()
    run.config.write_text(
        json.dumps({"algo": "crossq", "config": {"env": "Pendulum-v1", "tau": 0.005}})
    )
    assert spec.config_from_run(run.path).env == "Pendulum-v1"
    with pytest.raises(
        HelmsmanError, match="tau does nothing in CrossQ: it has no target networks"
    ):
        spec.make_config("Pendulum-v1", tau=0.01)


def test_a_damaged_config_json_is_named_on_resume(tmp_path):
    spec = ALGORITHMS["sac"]
    run = RunDir(tmp_path / "r").create()
    for bad, words in (
        ({"steps": "lots"}, "steps must be an integer"),
        ({"hidden": 64}, "hidden must be a list"),
        ({"colour": 1}, "unknown SAC setting(s) colour"),
    ):
        run.config.write_text(json.dumps({"algo": "sac", "config": bad}))
        with pytest.raises(HelmsmanError, match="config.json") as info:
            spec.config_from_run(run.path)
        assert words in str(info.value)
