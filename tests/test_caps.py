"""CAPS (:mod:`helmsman.training.caps`): the two distances against hand computations, what turning
it on and off costs, where its gradient goes, and its wiring into SAC, TD3/DDPG, CrossQ, TQC and
PPO."""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch

import helmsman
from helmsman.algos import ALGORITHMS, crossq, ppo, sac, td3, tqc
from helmsman.algos.maxent import deterministic_unit
from helmsman.core.buffers import Batch
from helmsman.core.nets import to_bounds
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.training.caps import (
    ADVANTAGE_ACTOR_WEIGHT,
    DEFAULT_SIGMA,
    DETERMINISTIC_ACTOR_WEIGHT,
    MAX_ENTROPY_ACTOR_WEIGHT,
    Q_SLOPE,
    Caps,
    CapsSettings,
    caps_loss,
    caps_sigma,
    q_and_slope,
)
from helmsman.training.metrics import read_metrics
from helmsman.training.onpolicy import ActorCritic
from helmsman.training.update import q_actor_loss

OBS_DIM, ACT_DIM = 3, 2
LOW, HIGH = np.array([-1.0, 0.0]), np.array([3.0, 0.5])
OFF_POLICY = ("sac", "td3", "ddpg", "crossq", "tqc")
WITH_CAPS = (*OFF_POLICY, "ppo")
SMALL = {
    "off-policy": dict(
        learning_starts=200,
        eval_every=400,
        eval_episodes=1,
        log_every=100,
        hidden=(32, 32),
        batch_size=64,
        steps=400,
    ),
    "on-policy": dict(
        num_envs=2,
        n_steps=64,
        hidden=(16, 16),
        batch_size=64,
        n_epochs=2,
        eval_every=256,
        eval_episodes=1,
        log_every=128,
        steps=256,
    ),
}
EXTRA = {"crossq": dict(critic_hidden=(32, 32)), "tqc": dict(critic_hidden=(32, 32), n_quantiles=5)}


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def linear_tanh(seed: int = 0):
    """A policy ``tanh(W o + b)`` and its weights, for distances computed by hand."""
    g = torch.Generator().manual_seed(seed)
    w, b = torch.randn(ACT_DIM, OBS_DIM, generator=g), torch.randn(ACT_DIM, generator=g)
    return (
        (lambda o: torch.tanh(o @ w.T + b)),
        w.numpy().astype(np.float64),
        b.numpy().astype(np.float64),
    )


def caps_terms(*args, **kwargs):
    """:func:`caps_loss`'s term and its metrics."""
    terms = caps_loss(*args, **kwargs)
    return terms.loss, terms.metrics()


def random_batch(b: int = 64, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(obs=torch.randn(b, OBS_DIM, generator=g),
                 action=torch.rand(b, ACT_DIM, generator=g) * 2 - 1,
                 reward=torch.randn(b, generator=g), next_obs=torch.randn(b, OBS_DIM, generator=g),
                 terminated=torch.zeros(b), truncated=torch.zeros(b))


def build(name: str, **overrides):
    spec = ALGORITHMS[name]
    cfg = spec.make_config(
        "Pendulum-v1", None, hidden=(32, 32), batch_size=64, **{**EXTRA.get(name, {}), **overrides}
    )
    torch.manual_seed(0)
    return spec.build(cfg, OBS_DIM, ACT_DIM, LOW, HIGH, torch.device("cpu")), cfg


# -- the terms ------------------------------------------------------------------------------------
def test_the_temporal_term_is_the_mean_euclidean_distance_between_the_deterministic_actions():
    policy, w, b = linear_tanh()
    batch = random_batch()
    loss, info = caps_terms(policy, batch.obs, batch.next_obs, CapsSettings(caps_temporal=2.5))
    o, o2 = batch.obs.numpy().astype(np.float64), batch.next_obs.numpy().astype(np.float64)
    by_hand = np.sqrt(((np.tanh(o @ w.T + b) - np.tanh(o2 @ w.T + b)) ** 2).sum(1)).mean()
    assert set(info) == {"train/caps_temporal"}
    assert float(info["train/caps_temporal"]) == pytest.approx(by_hand, rel=1e-5)
    # the weight is on the loss, not the metric
    assert float(loss) == pytest.approx(2.5 * by_hand, rel=1e-5)


def test_the_spatial_term_perturbs_the_observation_by_sigma_in_its_units():
    policy, w, b = linear_tanh(1)
    obs = random_batch().obs
    cfg = CapsSettings(caps_spatial=0.5, caps_sigma=0.3)
    loss, info = caps_terms(policy, obs, obs, cfg, generator=torch.Generator().manual_seed(7))
    noise = (
        torch.randn(obs.shape, generator=torch.Generator().manual_seed(7))
        .numpy()
        .astype(np.float64)
    )
    o = obs.numpy().astype(np.float64)
    by_hand = np.sqrt(
        ((np.tanh(o @ w.T + b) - np.tanh((o + 0.3 * noise) @ w.T + b)) ** 2).sum(1)
    ).mean()
    assert set(info) == {"train/caps_spatial"}
    assert float(info["train/caps_spatial"]) == pytest.approx(by_hand, rel=1e-5)
    assert float(loss) == pytest.approx(0.5 * by_hand, rel=1e-5)
    # a per-dimension sigma (a policy on normalized observations) overrides cfg.caps_sigma
    sigma = torch.tensor([0.0, 0.0, 0.0])
    _, info = caps_terms(
        policy, obs, obs, cfg, sigma=sigma, generator=torch.Generator().manual_seed(7)
    )
    assert float(info["train/caps_spatial"]) == 0.0


def test_with_both_weights_zero_the_policy_is_never_called():
    calls = []

    def policy(obs):
        calls.append(obs.shape[0])
        return torch.tanh(obs[:, :ACT_DIM])

    batch = random_batch(32)
    rng = torch.get_rng_state()
    loss, info = caps_terms(policy, batch.obs, batch.next_obs, CapsSettings())
    assert calls == [] and info == {} and float(loss) == 0.0
    assert torch.equal(torch.get_rng_state(), rng)  # nor is noise drawn
    caps_loss(policy, batch.obs, batch.next_obs, CapsSettings(caps_temporal=1.0))
    assert torch.equal(torch.get_rng_state(), rng)  # the temporal term alone draws none either
    caps_loss(policy, batch.obs, batch.next_obs, CapsSettings(caps=True))
    assert calls == [64, 96]  # one forward each: [obs; next_obs], then [obs; next_obs; obs + noise]


def test_identical_states_give_a_zero_gradient_not_nan():
    obs = torch.randn(8, OBS_DIM)
    layer = torch.nn.Linear(OBS_DIM, ACT_DIM)
    loss, _ = caps_terms(
        lambda o: torch.tanh(layer(o)), obs, obs.clone(), CapsSettings(caps_temporal=1.0)
    )
    loss.backward()
    assert float(loss.detach()) == 0.0 and all(
        torch.equal(p.grad, torch.zeros_like(p)) for p in layer.parameters()
    )


# -- config ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", WITH_CAPS)
def test_caps_is_off_by_default_and_caps_turns_on_the_defaults_for_the_weights_not_given(name):
    spec = ALGORITHMS[name]
    cfg = spec.make_config("Pendulum-v1", None)
    assert (
        isinstance(cfg, CapsSettings) and cfg.caps_weights() == (0.0, 0.0) and not cfg.caps_active
    )
    assert cfg.caps_sigma == DEFAULT_SIGMA
    # the smoothness study's grids': relative for the Q-value actor losses, absolute for PPO
    w = spec.config.caps_default
    assert w == {
        "ppo": ADVANTAGE_ACTOR_WEIGHT,
        "td3": DETERMINISTIC_ACTOR_WEIGHT,
        "ddpg": DETERMINISTIC_ACTOR_WEIGHT,
    }.get(name, MAX_ENTROPY_ACTOR_WEIGHT)
    assert spec.make_config("Pendulum-v1", None, caps=True).caps_weights() == (w, w)
    assert spec.make_config("Pendulum-v1", None, caps=True, caps_temporal=0.0).caps_weights() == (
        0.0,
        w,
    )
    cfg = spec.make_config("Pendulum-v1", None, caps_spatial=3.0)
    assert cfg.caps_weights() == (0.0, 3.0) and cfg.caps_active
    with pytest.raises(HelmsmanError, match="caps_temporal and caps_spatial must be 0 or more"):
        spec.make_config("Pendulum-v1", None, caps_temporal=-1.0)
    with pytest.raises(HelmsmanError, match="caps_sigma must be positive"):
        spec.make_config("Pendulum-v1", None, caps_sigma=0.0)
    # a spread for a spatial term of weight 0 does nothing: a warning, not silence
    unused = [
        w
        for w in spec.make_config("Pendulum-v1", None, caps_sigma=0.2).warnings()
        if "caps_sigma" in w
    ]
    assert len(unused) == 1 and "--caps" in unused[0]
    assert any(
        "caps_sigma" in w
        for w in spec.make_config(
            "Pendulum-v1", None, caps=True, caps_spatial=0.0, caps_sigma=0.2
        ).warnings()
    )
    assert not any(
        "caps_sigma" in w
        for w in spec.make_config("Pendulum-v1", None, caps=True, caps_sigma=0.2).warnings()
    )
    assert not any(
        "caps_sigma" in w
        for w in spec.make_config("Pendulum-v1", None, caps_temporal=1.0).warnings()
    )


def test_the_caps_flags_are_in_help_of_every_algorithm_that_takes_them(capsys):
    for name in WITH_CAPS:
        with pytest.raises(SystemExit) as done:
            main(["train", name, "--help"])
        assert done.value.code == 0
        text = capsys.readouterr().out
        assert all(
            f in text for f in ("--caps,", "--caps-temporal", "--caps-spatial", "--caps-sigma")
        ), name
    for name in ("trpo", "reinforce", "dqn-grid"):
        assert not issubclass(ALGORITHMS[name].config, CapsSettings)


# -- wiring ---------------------------------------------------------------------------------------
def test_caps_regularizes_the_action_each_policy_deploys():
    obs = torch.randn(16, OBS_DIM)
    algo, _ = build("sac")
    actor = algo.agent.actor
    assert torch.allclose(
        actor.to_env(deterministic_unit(actor, obs)), actor.deterministic_action(obs)
    )
    algo, _ = build("crossq")
    actor = algo.agent.actor
    caps_action = crossq.caps_action(algo.agent, obs)
    assert not actor.training  # eval mode: the running statistics, as acting and evaluating use
    assert torch.allclose(actor.to_env(caps_action), actor.deterministic_action(obs))
    for squash in (False, True):
        cfg = ppo.SPEC.make_config(
            "Pendulum-v1", None, squash=squash, norm_obs=True, init_log_std=-1.0
        )
        agent = ActorCritic(OBS_DIM, ACT_DIM, LOW, HIGH, cfg)
        agent.actor.obs_norm.update(3.0 + 2.0 * torch.randn(100, OBS_DIM))
        with torch.no_grad():
            # means beyond the bounds: clip or tanh matters
            agent.actor.mean_head.weight.mul_(300.0)
        unit = ppo.mean_action(agent, agent.actor.obs_norm(obs))
        assert torch.allclose(
            to_bounds(agent.actor, unit), agent.actor.deterministic_action(obs), atol=1e-6
        )


def test_ppo_sigma_is_in_raw_observation_units_also_under_observation_normalization():
    cfg = ppo.SPEC.make_config("Pendulum-v1", None, norm_obs=True, caps_sigma=0.2)
    agent = ActorCritic(OBS_DIM, ACT_DIM, LOW, HIGH, cfg)
    agent.actor.obs_norm.update(torch.tensor([1.0, 10.0, 100.0]) * torch.randn(500, OBS_DIM))
    raw, noise = torch.randn(4, OBS_DIM), torch.randn(4, OBS_DIM)
    norm = agent.actor.obs_norm
    assert torch.allclose(
        norm(raw + 0.2 * noise), norm(raw) + caps_sigma(cfg, norm) * noise, atol=1e-5
    )
    assert (
        caps_sigma(
            cfg,
            ActorCritic(OBS_DIM, ACT_DIM, LOW, HIGH, replace(cfg, norm_obs=False)).actor.obs_norm,
        )
        == 0.2
    )
    # the off-policy actors' normalizer (--norm-obs) is read the same way; without one, sigma is raw
    algo, off = build("td3", caps=True, caps_sigma=0.2, norm_obs=True)
    algo.policy.obs_norm.update(torch.tensor([1.0, 10.0, 100.0]) * torch.randn(500, OBS_DIM))
    assert torch.allclose(caps_sigma(off, algo.policy.obs_norm),
                          0.2 / torch.sqrt(algo.policy.obs_norm.var.float()), rtol=1e-4)
    assert caps_sigma(off, build("td3", caps=True)[0].policy.obs_norm) == off.caps_sigma


@pytest.mark.parametrize("name", ("sac", "td3", "crossq", "tqc", "ppo"))
def test_the_caps_gradient_reaches_the_actor_and_never_the_critics(name):
    batch = random_batch()
    if name == "ppo":
        cfg = ppo.SPEC.make_config("Pendulum-v1", None, caps=True, state_dependent_std=True)
        agent = ActorCritic(OBS_DIM, ACT_DIM, LOW, HIGH, cfg)
        policy = lambda o: ppo.mean_action(agent, o)  # noqa: E731
    else:
        algo, cfg = build(name, caps=True)
        agent = algo.agent
        policy = {"td3": agent.actor, "crossq": lambda o: crossq.caps_action(agent, o)}.get(
            name, lambda o: deterministic_unit(agent.actor, o)
        )
    loss, info = caps_terms(policy, batch.obs, batch.next_obs, cfg)
    assert set(info) == {"train/caps_temporal", "train/caps_spatial"}
    loss.backward()
    assert all(p.grad is None for p in agent.critic.parameters())
    # every actor parameter that shapes the deterministic action gets gradient (not the log-std)
    shaping = [p for n, p in agent.actor.named_parameters() if "log_std" not in n]
    assert shaping and all(p.grad is not None and p.grad.abs().sum() > 0 for p in shaping)


def test_q_and_slope_is_q_with_its_gradient_and_the_mean_slope_norm_against_float64():
    g = torch.Generator().manual_seed(3)
    w = torch.randn(ACT_DIM, 5, generator=g, dtype=torch.float64)
    q_value = lambda a: (torch.tanh(a @ w) ** 2).sum(-1) - 7.0 * a[:, 0]  # noqa: E731
    for dtype in (torch.float32, torch.float64):
        action = (torch.rand(9, ACT_DIM, generator=g, dtype=torch.float64) * 2 - 1).requires_grad_(
            True
        )
        (reference,) = torch.autograd.grad(q_value(action).sum(), action)
        a = action.detach().to(dtype).requires_grad_(True)
        q, slope = q_and_slope(lambda x, dtype=dtype: q_value(x.double()).to(dtype), a)
        assert q.dtype == dtype and not slope.requires_grad
        assert torch.allclose(q.double(), q_value(action).detach(), rtol=1e-6)
        assert float(slope) == pytest.approx(float(reference.norm(dim=-1).mean()), rel=1e-5)
        (grad,) = torch.autograd.grad(q.sum(), a)  # q keeps its own gradient, as q_value(a) has it
        assert torch.allclose(grad.double(), reference, rtol=1e-5, atol=1e-6)


def actor_loss_with_caps(name: str, algo, cfg, batch: Batch):
    """The algorithm's actor loss (temperature 0: the Q term alone) with CAPS, as its update forms
    it."""
    agent = algo.agent
    torch.manual_seed(11)  # the same rsample and spatial perturbation on every call
    if name in ("td3", "ddpg"):
        made, policy = td3.actor_objective(agent, batch.obs), agent.actor
    else:
        module = {"sac": sac, "crossq": crossq, "tqc": tqc}[name]
        made = module.actor_objective(agent, batch.obs, torch.tensor(0.0))
        policy = (
            (lambda o: crossq.caps_action(agent, o))
            if name == "crossq"
            else (lambda o: deterministic_unit(agent.actor, o))
        )
    result = q_actor_loss(
        made, Caps.attach(cfg, policy, agent.actor.obs_norm), batch.obs, batch.next_obs
    )
    return result.loss, result.metrics()


@pytest.mark.parametrize("name", OFF_POLICY)
def test_a_q_actors_caps_weight_is_relative_to_q_slope_so_rescaled_rewards_rescale_its_gradient(
    name,
):
    """Q -> k Q + c (what rewards k r + (1 - gamma) c give) multiplies the Q term's gradient by k;
    with CAPS's terms scaled by E||dQ/da|| the whole actor gradient scales by k, the offset c
    changes nothing, and the same lambda keeps the same balance on every reward scale."""
    algo, cfg = build(name, caps_temporal=0.7, caps_spatial=1.3)
    assert cfg.caps_relative
    batch = random_batch()
    params = [p for p in algo.agent.actor.parameters() if p.requires_grad]
    # CrossQ's actor forward moves its renorm statistics
    state = copy.deepcopy(algo.agent.state_dict())
    grads, slopes = [], []
    for k, c in ((1.0, 0.0), (3.0, 100.0)):
        algo.agent.load_state_dict(state)
        hook = algo.agent.critic.register_forward_hook(lambda m, args, out, k=k, c=c: out * k + c)
        loss, info = actor_loss_with_caps(name, algo, cfg, batch)
        hook.remove()
        assert info["train/caps_temporal"] > 0 and info["train/caps_spatial"] > 0
        grads.append(torch.autograd.grad(loss, params))
        slopes.append(float(info[Q_SLOPE]))
    assert slopes[1] == pytest.approx(3.0 * slopes[0], rel=1e-4) and slopes[0] > 0
    for g1, g3 in zip(*grads, strict=True):
        assert torch.allclose(g3, 3.0 * g1, rtol=1e-4, atol=1e-6)
    # with the weights as they are (no slope scale), the same change would tilt the balance
    raw = replace(cfg, caps_temporal=0.7 * slopes[0], caps_spatial=1.3 * slopes[0])
    object.__setattr__(raw, "caps_relative", False)
    algo.agent.load_state_dict(state)
    hook = algo.agent.critic.register_forward_hook(lambda m, args, out: out * 3.0 + 100.0)
    loss, _ = actor_loss_with_caps(name, algo, raw, batch)
    hook.remove()
    tilted = torch.autograd.grad(loss, params)
    assert not all(
        torch.allclose(t, 3.0 * g1, rtol=1e-3, atol=1e-5)
        for t, g1 in zip(tilted, grads[0], strict=True)
    )


def test_ppos_caps_weights_are_absolute():
    assert not ppo.SPEC.config.caps_relative
    assert all(ALGORITHMS[n].config.caps_relative for n in OFF_POLICY)


@pytest.mark.parametrize("name", OFF_POLICY)
def test_an_update_costs_one_extra_actor_forward_with_caps_and_none_without(name):
    counts = {}
    for caps in (False, True):
        algo, cfg = (
            build(name, caps=caps, policy_delay=1) if name != "tqc" else build(name, caps=caps)
        )
        sizes: list[int] = []
        algo.agent.actor.register_forward_hook(
            lambda m, args, out, sizes=sizes: sizes.append(args[0].shape[0])
        )
        info = algo.update(random_batch(), 0)
        assert ("train/caps_temporal" in info) == caps and ("train/caps_spatial" in info) == caps
        assert (Q_SLOPE in info) == caps and (not caps or float(info[Q_SLOPE]) > 0)
        counts[caps] = sizes
    assert counts[True][: len(counts[False])] == counts[False]
    # [obs; next_obs; obs + noise] in one forward
    assert counts[True][len(counts[False]) :] == [3 * 64]


def test_td3_adds_caps_on_its_delayed_actor_steps_only():
    algo, cfg = build("td3", caps=True)
    assert cfg.policy_delay == 2
    assert [("train/caps_temporal" in algo.update(random_batch(seed=i), i)) for i in range(4)] == [
        True,
        False,
        True,
        False,
    ]


def test_crossq_caps_forwards_leave_the_batch_renorm_statistics_alone():
    states = {}
    for caps in (False, True):
        algo, _ = build("crossq", caps=caps, renorm_warmup_steps=0, renorm_relax_steps=10)
        algo.update(random_batch(), 0)
        states[caps] = copy.deepcopy(algo.agent.state_dict())
    buffers = [k for k in states[False] if "running_" in k or k.endswith(".steps")]
    assert any(k.startswith("actor.") for k in buffers)
    for k in buffers:  # running statistics and the renorm schedule's step counts
        assert torch.equal(states[False][k], states[True][k]), k
    assert not all(
        torch.equal(states[False][k], states[True][k])
        for k in states[False]
        if k.startswith("actor.")
    )


def test_ppo_rollout_next_obs_is_the_next_row_inside_an_episode_and_the_true_final_obs_at_its_end(
    monkeypatch,
):
    seen, spec = [], ppo.SPEC

    def build_recording(*args):
        algo = spec.build(*args)
        inner = algo.update

        def update(agent, opt, rollout, cfg, frac):
            seen.append(rollout)
            return inner(agent, opt, rollout, cfg, frac)

        algo.update = update
        return algo

    monkeypatch.setattr(ppo, "SPEC", replace(spec, build=build_recording))
    cfg = ppo.SPEC.make_config("Pendulum-v1", None, num_envs=1, n_steps=256, steps=256,
                               hidden=(16, 16), eval_every=256, eval_episodes=1, progress=False,
                               tensorboard=False, caps=True)
    ppo.SPEC.train(cfg)
    (rollout,) = seen
    obs, next_obs = rollout.obs, rollout.next_obs
    # Pendulum's time limit cuts the episode after row 199
    inside = [t for t in range(255) if t != 199]
    assert torch.equal(next_obs[inside], obs[[t + 1 for t in inside]])
    # replay the first episode: its last next_obs is its true final obs
    env = gym.make("Pendulum-v1")
    first, _ = env.reset(seed=0)
    assert np.allclose(first, obs[0].numpy())
    for t in range(200):
        final, *_ = env.step(
            (2.0 * np.clip(rollout.sample[t].numpy(), -1.0, 1.0)).astype(np.float32)
        )
    assert np.allclose(final, next_obs[199].numpy(), atol=1e-5)
    assert not np.allclose(final, obs[200].numpy(), atol=1e-2)  # the next episode's first obs


@pytest.mark.parametrize("name", (*WITH_CAPS,))
def test_a_run_with_caps_logs_both_terms(name, tmp_path):
    spec = ALGORITHMS[name]
    helmsman.train(name, "Pendulum-v1", run_dir=str(tmp_path / "r"), progress=False,
                   tensorboard=False, caps=True, **{**SMALL[spec.loop], **EXTRA.get(name, {})})
    metrics = read_metrics(tmp_path / "r")
    for key in ("train/caps_temporal", "train/caps_spatial"):
        values = [v for _, v in metrics[key]]
        assert values and all(math.isfinite(v) and v >= 0 for v in values), key
    stored = spec.config_from_run(tmp_path / "r")  # config.json keeps the flags as given
    w = spec.config.caps_default
    assert (stored.caps, stored.caps_temporal, stored.caps_weights()) == (True, None, (w, w))
