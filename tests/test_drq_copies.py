"""DrQ's K and M (issue 43): the Bellman target averaged over K shifted copies of each next
observation, the critic loss over M shifted copies of each observation (Kostrikov, Yarats and
Fergus 2020), SAC's ``--augment-k`` and ``--augment-m``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import SMALL
from test_pixels import PIXELS

from helmsman.algos import ALGORITHMS
from helmsman.algos import sac as sac_module
from helmsman.errors import HelmsmanError
from helmsman.training.metrics import read_metrics
from helmsman.training.pixels import augment_batch, copies, random_shift

OBS_DIM = 32 * 32 * 6
SHAPE = (32, 32, 6)


def config(run_dir="unused", **overrides):
    return ALGORITHMS["sac"].make_config(
        "Pendulum-v1", None, run_dir=str(run_dir),
        **{**SMALL, **PIXELS, "hidden": (16, 16), "augment_k": 2, "augment_m": 3, **overrides})


def raw_batch(b=8):
    obs = torch.randint(0, 256, (b, OBS_DIM), dtype=torch.uint8)
    return sac_module.Batch(obs, torch.rand(b, 1) * 2 - 1, torch.randn(b), obs.flip(0),
                            (torch.arange(b) % 3 == 0).float(), torch.zeros(b))


def test_the_copies_are_independent_shifts_stacked_in_order():
    cfg, batch = config(), raw_batch()
    torch.manual_seed(5)
    out = augment_batch(batch, cfg)
    assert out.obs.shape == (3 * 8, OBS_DIM) and out.next_obs.shape == (2 * 8, OBS_DIM)
    assert copies(out) == (3, 2) and copies(batch) == (1, 1)
    torch.manual_seed(5)
    expected_obs = [random_shift(batch.obs, SHAPE) for _ in range(3)]
    expected_next = [random_shift(batch.next_obs, SHAPE) for _ in range(2)]
    assert torch.equal(out.obs, torch.cat(expected_obs))
    assert torch.equal(out.next_obs, torch.cat(expected_next))
    assert not torch.equal(expected_obs[0], expected_obs[1])
    assert torch.equal(out.action, batch.action) and torch.equal(out.reward, batch.reward)


def test_one_copy_draws_the_same_shifts_as_before():
    cfg, batch = config(augment_k=1, augment_m=1), raw_batch()
    torch.manual_seed(1)
    out = augment_batch(batch, cfg)
    torch.manual_seed(1)
    assert torch.equal(out.obs, random_shift(batch.obs, SHAPE))
    assert torch.equal(out.next_obs, random_shift(batch.next_obs, SHAPE))


def test_the_critic_loss_averages_the_target_over_k_and_the_error_over_m():
    torch.manual_seed(0)
    cfg = config()
    agent = sac_module.SACAgent(OBS_DIM, 1, np.array([-2.0]), np.array([2.0]), cfg)
    batch = augment_batch(raw_batch(), cfg)
    alpha, gamma, b = torch.tensor(0.2), 0.99, 8
    torch.manual_seed(7)
    result = sac_module.critic_loss(agent, batch, gamma, alpha)
    torch.manual_seed(7)  # the same draw of the next actions, then float64 by hand
    with torch.no_grad():
        next_action, next_log_prob = agent.actor.dist(batch.next_obs).rsample()
        next_q = agent.critic_target(batch.next_obs, next_action).min(0).values.double()
        soft = (next_q - 0.2 * next_log_prob.double()).reshape(2, b)
        targets = [batch.reward.double() + gamma * (1 - batch.terminated.double()) * soft[j]
                   for j in range(2)]
        target = (targets[0] + targets[1]) / 2
        q = agent.critic(batch.obs, batch.action.repeat(3, 1)).double().reshape(-1, 3, b)
        errors = [(q[:, i] - target).square().mean(1) for i in range(3)]  # [n] per copy
        expected = 0.5 * (sum(errors) / 3).sum()
    torch.testing.assert_close(result.loss.double(), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("overrides, message", [
    (dict(augment="none"), "add --augment shift"),
    (dict(caps=True), "CAPS does not take DrQ's stacked copies"),
    (dict(augment_k=0), "augment_k and augment_m must be at least 1"),
])
def test_bad_copies_are_refused_in_one_sentence(overrides, message):
    with pytest.raises(HelmsmanError, match=message):
        ALGORITHMS["sac"].train(config("unused", **overrides))


def test_a_run_with_copies_trains_and_resumes_exactly(tmp_path):
    spec = ALGORITHMS["sac"]
    a, b = tmp_path / "a", tmp_path / "b"
    spec.train(config(a, steps=200, eval_every=200))
    spec.train(config(b, steps=200, eval_every=200), stop_at=150)
    resumed = spec.config_from_run(b)
    assert (resumed.augment_k, resumed.augment_m) == (2, 3)
    spec.train(resumed, resume=True)
    ma, mb = (read_metrics(p) for p in (a, b))
    losses = [v for _, v in ma["train/critic_loss"]]
    assert losses and all(np.isfinite(losses))
    assert ma["train/critic_loss"] == mb["train/critic_loss"]
