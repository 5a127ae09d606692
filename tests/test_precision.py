"""--precision bf16|auto: bfloat16 products with float32 masters, outputs, losses and optimizer
state."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import SMALL

from helmsman.algos import ALGORITHMS
from helmsman.core.buffers import Batch
from helmsman.core.nets import CriticEnsemble, SquashedGaussianActor
from helmsman.errors import HelmsmanError
from helmsman.training.metrics import read_metrics
from helmsman.training.precision import autocast, has_bf16_units, resolve_precision

CPU = torch.device("cpu")
OBS_DIM, ACT_DIM = 17, 6


def test_auto_is_bf16_only_for_wide_layers_on_hardware_with_bf16_units():
    assert resolve_precision("float32", CPU, [2048]) == "float32"
    assert resolve_precision("bf16", CPU, [64]) == "bf16"
    assert resolve_precision("auto", CPU, [256, 256]) == "float32"
    assert resolve_precision("auto", CPU, [256, 1024]) == (
        "bf16" if has_bf16_units(CPU) else "float32"
    )


def test_bf16_q_values_stay_close_to_float32_on_the_same_batch():
    """The error a bf16 product brings, measured against float64 beside float32's."""
    torch.manual_seed(0)
    critic = CriticEnsemble(OBS_DIM, ACT_DIM, (512, 512), 2)
    obs, action = torch.randn(256, OBS_DIM), torch.rand(256, ACT_DIM) * 2 - 1
    reference = critic.double()(obs.double(), action.double())
    critic.float()
    q32 = critic(obs, action)
    with autocast("bf16", CPU):
        q16 = critic(obs, action)
    # outputs are float32 either way
    assert q16.dtype == torch.float32 and q32.dtype == torch.float32
    scale = reference.abs().mean()
    err16, err32 = (
        ((q16 - reference).abs().max() / scale).item(),
        ((q32 - reference).abs().max() / scale).item(),
    )
    assert err32 < 1e-5 and 1e-5 < err16 < 5e-2  # bf16 really ran, and stays within a few percent


def test_actor_outputs_and_log_probs_are_float32_under_bf16():
    actor = SquashedGaussianActor(OBS_DIM, ACT_DIM, -np.ones(ACT_DIM), np.ones(ACT_DIM), (512, 512))
    with autocast("bf16", CPU):
        mean, log_std = actor(torch.randn(8, OBS_DIM))
        action, log_prob = actor.dist(torch.randn(8, OBS_DIM)).rsample()
    assert mean.dtype == log_std.dtype == action.dtype == log_prob.dtype == torch.float32


@pytest.mark.parametrize("name", ["sac", "td3", "crossq", "tqc"])
def test_a_bf16_update_keeps_float32_weights_and_optimizer_state(name):
    spec = ALGORITHMS[name]
    cfg = spec.make_config("Pendulum-v1", None, hidden=(64, 64), batch_size=32, precision="bf16")
    algo = spec.build(cfg, 3, 1, np.array([-2.0]), np.array([2.0]), CPU)
    batch = Batch(torch.randn(32, 3), torch.rand(32, 1) * 2 - 1, torch.randn(32),
                  torch.randn(32, 3), torch.zeros(32), torch.zeros(32))
    for index in range(3):
        with autocast("bf16", CPU):
            info = algo.update(batch, index)
    assert all(torch.isfinite(v).all() for v in info.values())
    assert all(p.dtype == torch.float32 for p in algo.agent.parameters())
    for opt in algo.optimizers.values():
        for state in opt.state.values():
            assert all(
                t.dtype == torch.float32
                for t in state.values()
                if torch.is_tensor(t) and t.ndim > 0
            )


def test_a_bf16_run_trains_and_a_bad_precision_is_one_sentence(tmp_path):
    result = ALGORITHMS["sac"].train(
        ALGORITHMS["sac"].make_config(
            "Pendulum-v1",
            None,
            run_dir=str(tmp_path / "bf16"),
            steps=400,
            precision="bf16",
            **SMALL,
        )
    )
    assert result.step == 400 and np.isfinite(
        read_metrics(result.run_dir)["train/critic_loss"][-1][1]
    )
    with pytest.raises(HelmsmanError, match="precision must be one of float32, bf16, auto"):
        ALGORITHMS["td3"].make_config("Pendulum-v1", None, precision="fp16")


def test_auto_is_the_default_and_a_resume_keeps_the_precision_the_run_began_with(
        tmp_path, monkeypatch, capsys):
    """The CPU a resumed run lands on must not change its arithmetic: the precision auto chose
    is kept in last.pt and wins over what auto would choose now."""
    from helmsman.training import offpolicy
    from helmsman.training.checkpoints import load_checkpoint
    from helmsman.training.runs import RunDir

    spec = ALGORITHMS["sac"]
    assert spec.make_config("Pendulum-v1", None).precision == "auto"
    monkeypatch.setattr(offpolicy, "resolve_precision", lambda *_: "bf16")  # bf16 hardware
    cfg = spec.make_config("Pendulum-v1", None, run_dir=str(tmp_path / "run"), steps=300, **SMALL)
    spec.train(cfg)
    assert "note: precision auto: bfloat16 products" in capsys.readouterr().err
    assert load_checkpoint(RunDir(tmp_path / "run").last)["precision"] == "bf16"
    seen = []
    real = offpolicy.autocast
    monkeypatch.setattr(offpolicy, "resolve_precision", lambda *_: "float32")  # now not
    monkeypatch.setattr(offpolicy, "autocast", lambda p, d: seen.append(p) or real(p, d))
    spec.train(spec.make_config("Pendulum-v1", None, run_dir=str(tmp_path / "run"), steps=400,
                                **SMALL), resume=True)
    assert seen and set(seen) == {"bf16"}
    assert "note: precision auto" not in capsys.readouterr().err  # said once, at the start
