"""Tests for TRPO (:mod:`helmsman.algos.trpo`): conjugate gradient, line search, the KL bound."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn.utils import parameters_to_vector

from helmsman.algos import trpo
from helmsman.core.distributions import DiagGaussian
from helmsman.training.onpolicy import ActorCritic, RolloutBatch

OBS_DIM, ACT_DIM = 4, 2
LOW, HIGH = -np.ones(ACT_DIM), np.ones(ACT_DIM)


@pytest.mark.parametrize("n", [5, 20])
def test_conjugate_gradient_solves_a_random_spd_system(n):
    g = torch.Generator().manual_seed(n)
    m = torch.randn(n, n, generator=g, dtype=torch.float64)
    a = m @ m.T + 0.5 * torch.eye(n, dtype=torch.float64)
    b = torch.randn(n, generator=g, dtype=torch.float64)
    x = trpo.conjugate_gradient(lambda v: a @ v, b, iters=3 * n, tol=1e-20)
    torch.testing.assert_close(x, torch.linalg.solve(a, b), rtol=1e-8, atol=1e-8)


def test_line_search_keeps_old_params_when_no_step_improves():
    old, step = torch.tensor([1.0, 2.0]), torch.tensor([0.5, -0.5])
    tried = []

    def evaluate(p):  # every candidate is worse than the old surrogate 0.0
        tried.append(p.clone())
        return -1.0, 0.0

    params, accepted, frac = trpo.line_search(
        evaluate, old, step, 0.0, max_kl=0.01, backtrack_iters=5
    )
    assert not accepted and frac == 0.0 and torch.equal(params, old)
    assert len(tried) == 5


def test_line_search_rejects_improving_steps_outside_the_kl_bound():
    old, step = torch.zeros(1), torch.ones(1)

    def evaluate(p):  # improvement grows with the step, KL = step^2
        return float(p), float(p) ** 2

    params, accepted, frac = trpo.line_search(
        evaluate, old, step, 0.0, max_kl=0.25, backtrack_coef=0.5
    )
    assert accepted and frac == 0.5 and torch.equal(params, torch.tensor([0.5]))


def random_setup(
    seed: int, state_dependent_std: bool = False, squash: bool = False, dist: str = "gaussian"
):
    cfg = trpo.SPEC.make_config("Pendulum-v1", None, hidden=(16, 16),
                                state_dependent_std=state_dependent_std, squash=squash, dist=dist)
    torch.manual_seed(seed)
    agent = ActorCritic(OBS_DIM, ACT_DIM, LOW, HIGH, cfg)
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(256, OBS_DIM, generator=g)
    with torch.no_grad():
        dist = agent.actor.dist(obs)
        sample, log_prob = agent.actor.sample(dist)
    adv = (
        torch.randn(256, generator=g) + sample[:, 0]
    )  # correlated with the action: a real gradient
    batch = RolloutBatch(obs, sample, log_prob, torch.zeros(256), adv, torch.zeros(256))
    return agent, batch, cfg


@pytest.mark.parametrize(
    "seed,sds,squash,dist",
    [
        (0, False, False, "gaussian"),
        (1, True, False, "gaussian"),
        (2, False, True, "gaussian"),
        (3, False, False, "beta"),
    ],
)
def test_trpo_step_never_exceeds_max_kl(seed, sds, squash, dist):
    agent, batch, cfg = random_setup(seed, sds, squash, dist)
    before = parameters_to_vector(agent.actor.parameters()).clone()
    with torch.no_grad():
        old = agent.actor.base_dist(agent.actor.dist(batch.obs))
        if dist == "beta":  # an independent KL: torch.distributions' closed form, in float64
            old_ref = torch.distributions.Beta(old.alpha.double(), old.beta.double())
        else:
            old = DiagGaussian(old.mean.clone(), old.log_std.clone())
    info = trpo.policy_step(agent, batch, cfg)
    with torch.no_grad():
        new = agent.actor.base_dist(agent.actor.dist(batch.obs))
        if dist == "beta":
            new_ref = torch.distributions.Beta(new.alpha.double(), new.beta.double())
            measured = torch.distributions.kl_divergence(old_ref, new_ref).sum(-1).mean().float()
        else:
            measured = old.kl(new).mean()
    assert info["train/step_accepted"] == 1.0  # a real step was taken ...
    assert not torch.equal(before, parameters_to_vector(agent.actor.parameters()))
    assert 0 < measured <= cfg.max_kl  # ... and it stays inside the trust region
    torch.testing.assert_close(measured, info["train/kl"])
    if dist == "beta":  # the quadratic model aims at the bound: the step is not a tiny one
        assert measured > 0.1 * cfg.max_kl


def test_trpo_update_keeps_the_policy_when_no_step_improves(monkeypatch):
    agent, batch, cfg = random_setup(0)
    before = {k: v.clone() for k, v in agent.actor.state_dict().items()}
    monkeypatch.setattr(trpo, "line_search", lambda evaluate, old, *a, **k: (old, False, 0.0))
    info = trpo.policy_step(agent, batch, cfg)
    assert info["train/step_accepted"] == 0.0
    for k, v in agent.actor.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_trpo_keeps_the_policy_when_the_advantages_are_zero():
    agent, batch, cfg = random_setup(3)
    batch = batch._replace(advantage=torch.zeros(256))  # nothing to gain: no step improves
    before = {k: v.clone() for k, v in agent.actor.state_dict().items()}
    info = trpo.policy_step(agent, batch, cfg)
    assert info["train/step_accepted"] == 0.0
    for k, v in agent.actor.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_assign_copies_the_vector_into_each_parameter_s_own_storage():
    """The policy step writes its parameters in place: each keeps its own aligned storage (a view
    into the flat vector, as vector_to_parameters makes, sits at an unaligned offset, and MKL's
    products then differ in the last bit from a resumed run's, whose parameters were loaded)."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.Tanh(), torch.nn.Linear(5, 2))
    params = list(net.parameters())
    before = [p.data_ptr() for p in params]
    vector = torch.randn(sum(p.numel() for p in params))
    trpo.assign_(params, vector)
    assert [p.data_ptr() for p in params] == before and all(p.data_ptr() % 64 == 0 for p in params)
    assert torch.equal(parameters_to_vector(params), vector)
