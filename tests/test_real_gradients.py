"""The gradient estimators at a real SAC snapshot (helmsman.studies.real_gradients): unbiased,
1/B, the SAC actor loss's own gradient, a float64 per-repetition reference, and the refusals."""

from __future__ import annotations

import copy
import json
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

import helmsman
from helmsman.algos import sac
from helmsman.core.distributions import SquashedGaussian
from helmsman.errors import HelmsmanError
from helmsman.studies import real_gradients as rg
from helmsman.training.checkpoints import load_checkpoint, save_checkpoint

TINY = dict(eval_every=10_000, eval_episodes=1, progress=False, tensorboard=False,
            hidden=(64, 64))


def tiny_run(root: Path, env: str, steps: int) -> tuple[Path, Path]:
    """A short SAC run and a snapshot of its last.pt (what the training side writes)."""
    run = root / env
    helmsman.train("sac", env, steps=steps, learning_starts=steps // 2, run_dir=str(run),
                   checkpoint_every=steps, **TINY)
    snap = run / "snapshots" / f"step-{steps:09d}.pt"
    snap.parent.mkdir()
    shutil.copy(run / "checkpoints" / "last.pt", snap)
    return run, snap


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory):
    return tiny_run(tmp_path_factory.mktemp("rg"), "Pendulum-v1", 300)


@pytest.fixture(scope="module")
def reacher(tmp_path_factory):  # two action dimensions
    return tiny_run(tmp_path_factory.mktemp("rg"), "Reacher-v5", 200)


@pytest.fixture(scope="module")
def result(pendulum):
    run, snap = pendulum
    return rg.measure_snapshot(run, snap, batches=(8, 32), reps=200, true_states=300,
                               true_actions=64, baseline_actions=8)


def test_result_is_compact_json_with_its_keys(result):
    line = json.dumps(result)
    assert "\n" not in line and len(line) < 10_000
    assert result["env"] == "Pendulum-v1" and result["step"] == 300
    assert result["true_states"] == 300  # the whole buffer: it holds fewer than asked for
    assert result["params"] == 3 * 64 + 64 + 64 * 64 + 64 + 64 * 2 + 2
    assert [r["batch"] for r in result["rows"]] == [8, 32]
    for row in result["rows"]:
        assert set(row["estimators"]) == set(rg.ESTIMATORS)


def test_every_estimator_is_unbiased_for_the_true_gradient(result):
    assert result["true_rel_se"] < 0.2  # the true gradient is known well enough to test against
    for row in result["rows"]:
        for name, stats in row["estimators"].items():
            assert abs(stats["z"]) < 4.5, (row["batch"], name, stats)
            assert stats["err_ratio"] < 2.5, (row["batch"], name, stats)


def test_variance_falls_as_one_over_the_batch(result):
    small, large = result["rows"]
    for name in ("score-baseline", "score-loo", "pathwise"):
        # variance of one batch's estimate, times B: the same per-sample variance at both sizes
        per_sample = [r["estimators"][name]["variance"] * r["batch"] for r in (small, large)]
        assert 0.5 < per_sample[0] / per_sample[1] < 2.0, (name, per_sample)


def test_cosines_are_cosines_and_the_mean_points_at_the_true_gradient(result):
    for row in result["rows"]:
        for stats in row["estimators"].values():
            assert -1.0 <= stats["cos_mean"] <= 1.0 and -1.0 <= stats["cos_of_mean"] <= 1.0
        # 200 repetitions of the unbiased low-variance estimators average onto the true gradient
        assert row["estimators"]["pathwise"]["cos_of_mean"] > 0.9
        assert row["estimators"]["score-loo"]["cos_of_mean"] > 0.9


def test_table_has_a_line_per_snapshot_and_batch(result):
    text = rg.table([result, result])
    lines = text.splitlines()
    assert len(lines) == 2 + 4 and "score/path" in lines[0]
    assert "Pendulum-v1" in lines[2]


def test_pathwise_is_the_gradient_of_the_sac_actor_losss_q_term(pendulum):
    run, snap = pendulum
    probe, _ = rg.load_probe(run, snap)
    batch = 16
    states = probe.states[:batch]
    torch.manual_seed(3)
    eps = torch.randn(batch, probe.actor.action_dim)  # what rsample_latent draws after the seed
    draws = rg.Draws(states[None], eps[None], torch.randn(1, batch, 4, probe.actor.action_dim))
    ours = rg.estimates(probe, draws)[0, rg.ESTIMATORS.index("pathwise")]

    agent = SimpleNamespace(actor=copy.deepcopy(probe.actor).requires_grad_(True),
                            critic=probe.critic)
    torch.manual_seed(3)
    objective = sac.actor_objective(agent, states, torch.tensor(0.5))
    q_term = objective.q_value(objective.action).mean()  # -(the loss's Q term)
    theirs = torch.cat([g.flatten() for g in torch.autograd.grad(
        q_term, list(agent.actor.parameters()))])
    torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-5 * float(theirs.abs().max()))


def reference(probe: rg.Probe, d: rg.Draws) -> torch.Tensor:
    """``[r, E, P]`` in float64, one repetition at a time, by plain autograd of each estimator's
    surrogate loss (the actor's trunk and head called directly: its forward returns float32)."""
    actor = copy.deepcopy(probe.actor).double().requires_grad_(True)
    critic = copy.deepcopy(probe.critic).double()
    params = list(actor.parameters())
    bounds = (actor.log_std_min, actor.log_std_max)
    out = []
    for r in range(d.states.shape[0]):
        s, eps, eps_b = d.states[r].double(), d.eps[r].double(), d.eps_base[r].double()
        mean, log_std = actor.head(actor.trunk(s)).chunk(2, -1)
        dist = SquashedGaussian(mean, log_std, -1.0, 1.0, actor.jacobian, *bounds)
        u = dist.base.mean + dist.base.std * eps  # [B, A]
        q = critic(s, torch.tanh(u)).min(0).values.double()  # [B]
        ub = (dist.base.mean[:, None] + dist.base.std[:, None] * eps_b).detach()  # [B, K, A]
        k = ub.shape[1]
        qb = critic(s.repeat_interleave(k, 0), torch.tanh(ub).reshape(-1, ub.shape[-1]))
        qb = qb.min(0).values.double().reshape(-1, k)  # [B, K]
        lp = dist.log_prob_latent(u.detach())
        q_all = torch.cat([q.detach()[:, None], qb], 1)  # [B, K + 1]
        lp_all = torch.cat([lp[:, None], SquashedGaussian(
            mean[:, None], log_std[:, None], -1.0, 1.0, actor.jacobian, *bounds
        ).log_prob_latent(ub)], 1)
        loo = q_all - (q_all.sum(1, keepdim=True) - q_all) / k
        losses = {"score": (q.detach() * lp).mean(),
                  "score-baseline": ((q.detach() - qb.mean(1)) * lp).mean(),
                  "score-loo": (loo * lp_all).mean(), "pathwise": q.mean()}
        out.append(torch.stack([torch.cat([g.flatten() for g in torch.autograd.grad(
            losses[n], params, retain_graph=True)]) for n in rg.ESTIMATORS]))
    return torch.stack(out)


@pytest.mark.parametrize("batch", [1, 5])
def test_every_estimator_matches_a_float64_reference_on_the_same_draws(reacher, batch):
    probe, _ = rg.load_probe(*reacher)
    assert probe.actor.action_dim == 2
    draws = rg.draw(probe, 3, batch, 4, torch.Generator().manual_seed(batch))
    ours = rg.estimates(probe, draws).double()
    ref = reference(probe, draws)
    for e, name in enumerate(rg.ESTIMATORS):
        err = (ours[:, e] - ref[:, e]).norm(dim=1) / ref[:, e].norm(dim=1)
        assert float(err.max()) < 1e-4, (name, err)


def test_the_true_gradient_is_the_pathwise_estimate_on_all_its_draws(pendulum):
    probe, _ = rg.load_probe(*pendulum)
    true = rg.true_gradient(probe, 64, 8, torch.Generator().manual_seed(0))
    assert int(true.sizes.sum()) == 64 and true.groups.shape == (16, probe.size)
    # the weighted mean of the groups is the mean over every state; the halves bracket it
    torch.testing.assert_close(true.mean(), 0.5 * (true.mean(slice(0, 8)) + true.mean(slice(8,
                                                                                          None))))
    assert float(true.var_of_mean().sum()) > 0.0


def test_a_run_that_is_not_sac_is_refused(pendulum, tmp_path):
    run, snap = pendulum
    other = tmp_path / "other"
    shutil.copytree(run, other)
    payload = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**payload, "algo": "td3"}))
    with pytest.raises(HelmsmanError, match="reads SAC runs only"):
        rg.measure_snapshot(other, snap, batches=(4,), reps=2, true_states=8, true_actions=1)


def test_a_policy_checkpoint_without_a_buffer_is_refused(pendulum, tmp_path):
    run, snap = pendulum
    payload = load_checkpoint(snap)
    payload.pop("buffer")
    save_checkpoint(tmp_path / "policy.pt", payload)
    with pytest.raises(HelmsmanError, match="holds no replay buffer"):
        rg.measure_snapshot(run, tmp_path / "policy.pt", batches=(4,), reps=2, true_states=8,
                            true_actions=1)


@pytest.mark.parametrize("sizes, message", [
    (dict(reps=1), "at least 2 repetitions"),
    (dict(batches=(0,)), "positive batch sizes"),
    (dict(true_states=2), "at least 4 states"),
    (dict(baseline_actions=0), "at least 1 separate action"),
])
def test_sizes_that_cannot_work_are_refused_in_one_sentence(pendulum, sizes, message):
    with pytest.raises(HelmsmanError, match=message):
        rg.measure_snapshot(*pendulum, **sizes)


def test_small_chunks_give_the_same_measurement_up_to_its_draws(pendulum, monkeypatch):
    kw = dict(batches=(4, 16), reps=12, true_states=64, true_actions=16, baseline_actions=4)
    whole = rg.measure_snapshot(*pendulum, **kw)
    # a few actions per chunk of the true gradient, a few repetitions per chunk of estimates
    monkeypatch.setattr(rg, "CHUNK_SAMPLES", 40)
    monkeypatch.setattr(rg, "GRAD_ELEMENTS", 3 * len(rg.ESTIMATORS) * whole["params"])
    chunked = rg.measure_snapshot(*pendulum, **kw)
    assert chunked["true_states"] == whole["true_states"]
    spread = 4 * max(whole["true_rel_se"], chunked["true_rel_se"]) * whole["true_norm"]
    assert abs(chunked["true_norm"] - whole["true_norm"]) < spread
    for a, b in zip(whole["rows"], chunked["rows"], strict=True):
        assert all(math.isfinite(b["estimators"][n]["variance"]) for n in rg.ESTIMATORS)
        for name in ("score-baseline", "score-loo", "pathwise"):  # score: too heavy-tailed
            ratio = b["estimators"][name]["variance"] / a["estimators"][name]["variance"]
            assert 0.2 < ratio < 5.0, (name, ratio)  # 12 repetitions: the same order only
