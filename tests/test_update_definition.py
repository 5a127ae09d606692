"""Each off-policy algorithm states its update once: the eager update and the traceable one that
--compile compiles are made from the same definition, and give the same weights and metrics.

Every registered off-policy algorithm is checked twice: with the functional steps run eagerly (the
update --compile traces, without inductor: fast, also with the options), and compiled by inductor
(marked slow: it compiles each algorithm's update once).
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from helmsman.algos import ALGORITHMS
from helmsman.core.buffers import Batch
from helmsman.training.offpolicy import compiled_update

CPU = torch.device("cpu")
OFF_POLICY = [name for name, spec in ALGORITHMS.items() if spec.loop == "off-policy"]
# Biases right before a batch renormalization have a gradient of float noise (the norm removes
# them); Adam divides it by its own size, so they drift apart by up to lr per step between any
# two orders of summation. Everything downstream of them is unaffected.
PRE_NORM_BIASES = ("critic.biases.0", "critic.biases.1")
UPDATES = 6


def batches(n: int, obs_dim: int = 3) -> list[Batch]:
    g = torch.Generator().manual_seed(3)
    return [Batch(torch.randn(32, obs_dim, generator=g), torch.rand(32, 1, generator=g) * 2 - 1,
                  torch.randn(32, generator=g), torch.randn(32, obs_dim, generator=g),
                  (torch.rand(32, generator=g) < 0.1).float(), torch.zeros(32))
            for _ in range(n)]


def trained(name: str, how: str, **settings) -> tuple[torch.nn.Module, list[dict]]:
    """``UPDATES`` updates from the same start and random draws: ``eager`` (the algorithm's
    update), ``functional`` (its traceable update, run eagerly) or ``compiled`` (--compile's)."""
    spec = ALGORITHMS[name]
    fields = spec.config.__dataclass_fields__
    widths = {"critic_hidden": (32, 32)} if "critic_hidden" in fields else {}
    cfg = spec.make_config("Pendulum-v1", None, hidden=(32, 32), batch_size=32, **widths,
                           **settings)
    torch.manual_seed(0)
    algo = spec.build(cfg, 3, 1, np.array([-2.0]), np.array([2.0]), CPU)
    update = {"eager": lambda: algo.update, "functional": lambda: algo.traceable_update,
              "compiled": lambda: compiled_update(algo, cfg, CPU)}[how]()
    torch.manual_seed(1)  # the same draws (next actions, target noise, CAPS's perturbation)
    infos = [update(batch, i) for i, batch in enumerate(batches(UPDATES))]
    return algo.agent, infos


def assert_same(a, a_infos, b, b_infos, tol: float) -> None:  # noqa: ANN001
    for x, y in zip(a_infos, b_infos, strict=True):
        assert list(x) == list(y)  # the same metrics, in the same order
        for k in x:
            assert torch.allclose(x[k], y[k], rtol=tol, atol=tol), k
    for (name, p), q in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        if p.is_floating_point() and not name.startswith(PRE_NORM_BIASES):
            assert torch.allclose(p, q, rtol=tol, atol=tol), name


def test_every_off_policy_algorithm_offers_the_traceable_update():
    assert {"sac", "td3", "ddpg", "crossq", "tqc", "dqn-grid"} <= set(OFF_POLICY)
    for name in OFF_POLICY:
        spec = ALGORITHMS[name]
        cfg = spec.make_config("Pendulum-v1", None, hidden=(8,), batch_size=4)
        assert spec.build(cfg, 3, 1, np.array([-2.0]), np.array([2.0]), CPU).traceable_update


@pytest.mark.parametrize("name", OFF_POLICY)
def test_the_functional_steps_give_the_eager_update(name):
    eager, eager_infos = trained(name, "eager")
    functional, functional_infos = trained(name, "functional")
    tol = 1e-5 if name != "crossq" else 1e-4
    assert_same(eager, eager_infos, functional, functional_infos, tol=tol)


@pytest.mark.parametrize("name, settings", [
    ("sac", {"caps": True, "policy_delay": 2}), ("sac", {"alpha": 0.2}), ("sac", {"dist": "beta"}),
    ("td3", {"caps": True}), ("crossq", {"caps": True}), ("tqc", {"caps": True}),
    ("dqn-grid", {"factorized": True})])
def test_the_functional_steps_give_the_eager_update_with_the_options(name, settings):
    eager, eager_infos = trained(name, "eager", **settings)
    functional, functional_infos = trained(name, "functional", **settings)
    tol = 1e-5 if name != "crossq" else 1e-4
    assert_same(eager, eager_infos, functional, functional_infos, tol=tol)
    if settings.get("caps"):
        assert "train/caps_temporal" in eager_infos[0] and "train/caps_q_slope" in eager_infos[0]


@pytest.mark.slow  # inductor compiles each algorithm's update
@pytest.mark.skipif(not shutil.which("g++") and not shutil.which("c++"),
                    reason="inductor needs a C++ compiler")
@pytest.mark.parametrize("name", OFF_POLICY)
def test_the_compiled_update_gives_the_eager_update(name):
    import torch._inductor.config as inductor_config

    eager, eager_infos = trained(name, "eager")
    # eager's random streams (inductor has its own)
    with inductor_config.patch(fallback_random=True):
        compiled, compiled_infos = trained(name, "compiled")
    assert_same(eager, eager_infos, compiled, compiled_infos, tol=1e-4)
