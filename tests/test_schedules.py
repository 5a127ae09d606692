"""Schedules (``--lr-schedule``, PPO's ``--clip-schedule`` and ``--ent-coef-schedule``): the
factors, the rates they set, PPO's old ``--anneal-lr``, exact resume, and what extending a run
says."""

from __future__ import annotations

import json
import math
import typing

import numpy as np
import pytest
import torch
from conftest import SMALL, assert_same_run

from helmsman.algos import ALGORITHMS
from helmsman.core.optim import Optimizers, make_adam
from helmsman.core.schedules import SCHEDULES, LearningRates, factor, remaining
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import _alias_flags, main
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import RunDir

ON_POLICY = dict(num_envs=2, n_steps=32, hidden=(8,), eval_every=10**6, eval_episodes=1,
                 log_every=1, progress=False, tensorboard=False)


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def test_the_factors_start_at_one_and_fall_to_zero():
    for p in np.linspace(0.0, 1.0, 41):
        rem = 1.0 - p
        assert factor("constant", rem) == 1.0
        assert factor("linear", rem) == rem
        assert factor("cosine", rem) == pytest.approx(0.5 * (1 + math.cos(math.pi * p)), abs=1e-15)
    assert factor("cosine", 1.0) == 1.0 and factor("cosine", 0.0) == 0.0
    assert factor("cosine", 1e-12) > 0.0  # no cancellation to 0 before the end
    assert remaining(250, 1000) == 0.75
    with pytest.raises(ValueError, match="unknown schedule 'step'"):
        factor("step", 0.5)


def test_learning_rates_scale_every_group_from_its_built_rate():
    nets = [torch.nn.Linear(2, 2) for _ in range(3)]
    opts = Optimizers(actor=make_adam(nets[0].parameters(), 1e-3),
                      critic=make_adam(nets[1].parameters(), 3e-4))
    opts["critic"].add_param_group({"params": list(nets[2].parameters()), "lr": 5e-4})
    rates = LearningRates(opts, "cosine")
    opts["actor"].param_groups[0]["lr"] = 123.0  # a scheduled value a checkpoint would load
    rates.apply(0.25)
    f = factor("cosine", 0.25)
    expected = [1e-3 * f, 3e-4 * f, 5e-4 * f]
    assert [g["lr"] for o in opts.values() for g in o.param_groups] == expected
    LearningRates(opts, "constant").apply(0.1)  # constant touches nothing
    assert [g["lr"] for o in opts.values() for g in o.param_groups] == expected


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_every_algorithm_takes_an_lr_schedule(name, capsys):
    spec = ALGORITHMS[name]
    assert typing.get_args(typing.get_type_hints(spec.config)["lr_schedule"]) == SCHEDULES
    default = "linear" if name == "ppo" else "constant"  # PPO anneals, as it always did
    assert spec.make_config("Pendulum-v1").lr_schedule == default
    assert spec.make_config("Pendulum-v1", lr_schedule="cosine").lr_schedule == "cosine"
    with pytest.raises(HelmsmanError, match="lr_schedule must be one of 'constant', 'linear'"):
        spec.make_config("Pendulum-v1", lr_schedule="exp")
    with pytest.raises(SystemExit):
        main(["train", name, "--help"])
    assert "--lr-schedule" in capsys.readouterr().out


def test_a_compiled_update_refuses_a_moving_rate():
    with pytest.raises(HelmsmanError, match="drop --compile or use --lr-schedule constant"):
        ALGORITHMS["sac"].make_config("Pendulum-v1", compile=True, lr_schedule="linear")


def test_ppos_anneal_lr_is_the_linear_schedule():
    ppo = ALGORITHMS["ppo"]
    assert ppo.make_config("Pendulum-v1", anneal_lr=True).lr_schedule == "linear"
    assert ppo.make_config("Pendulum-v1", anneal_lr=False).lr_schedule == "constant"
    assert not ppo.make_config("Pendulum-v1", anneal_lr=False).anneal_lr
    assert _alias_flags(["--no-anneal-lr", "--seed", "1"], dict(ppo.config.aliases)) == [
        "--lr-schedule", "constant", "--seed", "1"]
    assert _alias_flags(["--anneal-lr"], dict(ppo.config.aliases)) == ["--lr-schedule", "linear"]


def test_ppo_schedules_its_clip_range_and_entropy_weight():
    cfg = ALGORITHMS["ppo"].make_config("Pendulum-v1", clip_schedule="linear", ent_coef=0.01,
                                        ent_coef_schedule="cosine")
    at = cfg.scheduled(0.5)
    assert at.clip_coef == pytest.approx(0.1) and at.ent_coef == pytest.approx(0.005)
    assert cfg.scheduled(1.0).clip_coef == cfg.clip_coef
    plain = ALGORITHMS["ppo"].make_config("Pendulum-v1")
    assert plain.scheduled(0.3) is plain  # constant: the very config


def test_the_logged_rate_follows_the_schedule_by_env_steps(tmp_path):
    ppo = ALGORITHMS["ppo"]
    cfg = ppo.make_config("Pendulum-v1", None, run_dir=str(tmp_path / "r"), steps=256,
                          n_epochs=1, lr_schedule="cosine", **ON_POLICY)
    lrs = [v for _, v in read_metrics(ppo.train(cfg).run_dir)["train/learning_rate"]]
    # four rollouts of 64 steps: the rate at each rollout's start
    np.testing.assert_allclose(lrs, [3e-4 * factor("cosine", 1 - i / 4) for i in range(4)],
                               rtol=1e-6)


def cut_and_resumed_equals_uncut(name, tmp_path, **settings):
    spec = ALGORITHMS[name]
    base = dict(SMALL, steps=500) if spec.loop == "off-policy" else dict(ON_POLICY, steps=256)

    def config(run_dir):
        return spec.make_config("Pendulum-v1", None, run_dir=str(run_dir), **{**base, **settings})

    spec.train(config(tmp_path / "a"))
    spec.train(config(tmp_path / "b"), stop_at=250 if spec.loop == "off-policy" else 100)
    spec.train(spec.config_from_run(tmp_path / "b"), resume=True)
    return assert_same_run(tmp_path / "a", tmp_path / "b")[1]


def test_an_off_policy_schedule_resumes_exactly(tmp_path):
    ckpt = cut_and_resumed_equals_uncut("sac", tmp_path, lr_schedule="cosine", num_envs=2)
    # the last updates ran at the rate of the steps before the last env step
    lr = ckpt["optimizers"]["actor"]["param_groups"][0]["lr"]
    assert lr == pytest.approx(3e-4 * factor("cosine", remaining(498, 500)), rel=1e-9)


def test_an_on_policy_schedule_resumes_exactly(tmp_path):
    cut_and_resumed_equals_uncut("ppo", tmp_path, n_epochs=2, lr_schedule="cosine",
                                 clip_schedule="linear", ent_coef=0.01, ent_coef_schedule="cosine")


def test_an_old_ppo_run_with_anneal_lr_resumes_as_it_trained(tmp_path):
    """A config.json written before schedules (anneal_lr, no lr_schedule) reads as the linear
    schedule, and the run resumes exactly as its uncut twin."""
    ppo = ALGORITHMS["ppo"]

    def config(run_dir):
        return ppo.make_config("Pendulum-v1", None, run_dir=str(run_dir), **dict(ON_POLICY,
                               steps=256, n_epochs=1))

    ppo.train(config(tmp_path / "a"))
    ppo.train(config(tmp_path / "b"), stop_at=100)
    stored = json.loads(RunDir(tmp_path / "b").config.read_text())
    for key in ("lr_schedule", "clip_schedule", "ent_coef_schedule"):
        stored["config"].pop(key)
    stored["config"]["anneal_lr"] = True
    RunDir(tmp_path / "b").config.write_text(json.dumps(stored))
    assert ppo.config_from_run(tmp_path / "b").lr_schedule == "linear"
    ppo.train(ppo.config_from_run(tmp_path / "b"), resume=True)
    ma, mb = ({k: v for k, v in read_metrics(p).items() if not k.startswith("time/")}
              for p in (tmp_path / "a", tmp_path / "b"))
    assert ma == mb


def test_extending_a_run_says_what_its_schedule_does(tmp_path, capsys):
    sac = ALGORITHMS["sac"]
    cfg = sac.make_config("Pendulum-v1", None, run_dir=str(tmp_path / "r"),
                          **dict(SMALL, steps=300), lr_schedule="linear")
    sac.train(cfg)
    capsys.readouterr()
    sac.train(sac.config_from_run(tmp_path / "r", steps=600), resume=True)
    err = capsys.readouterr().err
    assert "the learning rate anneals (linear schedule) over the run's total steps" in err
    assert "moves its factor at step 300 from 0 to 0.5" in err
    plain = sac.make_config("Pendulum-v1", None, lr_schedule="constant", steps=600)
    assert plain.extension_notes(300, 300) == []
