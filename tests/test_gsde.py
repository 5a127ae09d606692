"""gSDE (Raffin et al. 2022) for the on-policy Gaussian policy: the noise z(s) @ theta, its
state-dependent Gaussian and log-probability, noise matrices held for gsde_sample_freq steps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from helmsman.algos import ALGORITHMS
from helmsman.core.distributions import LOG_STD_MAX, SquashedGaussian
from helmsman.core.nets import GSDE_EPS, GaussianActor, GaussianHead, gsde_log_std
from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.runs import RunDir

LOW, HIGH = np.array([-1.0, -2.0]), np.array([1.0, 3.0])


def actor(**kwargs) -> GaussianActor:
    torch.manual_seed(0)
    head = GaussianHead(gsde=True, init_log_std=-0.5, **kwargs)
    a = GaussianActor(3, 2, LOW, HIGH, (16, 16), head)
    with torch.no_grad():
        a.log_std.add_(0.3 * torch.randn_like(a.log_std))  # stds that differ per feature and action
    return a


def test_the_policy_is_the_gaussian_of_the_noise_it_draws():
    a, obs = actor(), torch.randn(5, 3)
    with torch.no_grad():
        dist = a.dist(obs)
        z = a.trunk(obs)
        variance = (z.double().square() @ a.log_std.double().exp().square()).float()
        torch.testing.assert_close(dist.std.square(), variance + GSDE_EPS, rtol=1e-5, atol=1e-7)
        # many noise matrices at the same states: mean mu(s), variance sigma_a(s)^2
        draws = torch.stack([a.gsde_sample(obs, dist, a.gsde_matrix(5))[0] for _ in range(4000)])
        torch.testing.assert_close(
            draws.mean(0), dist.mean, atol=4 * float(dist.std.max()) / 60, rtol=0
        )
        torch.testing.assert_close(draws.var(0), dist.std.square(), rtol=0.1, atol=1e-6)
        x, log_prob = a.gsde_sample(obs, dist, a.gsde_matrix(5))
        reference = (
            torch.distributions.Normal(dist.mean.double(), dist.std.double())
            .log_prob(x.double())
            .sum(-1)
        )
        torch.testing.assert_close(log_prob.double(), reference, rtol=1e-5, atol=1e-5)


def test_one_matrix_gives_a_smooth_action_map_and_the_std_learns():
    """Held fixed, theta makes the noise a deterministic function of the state: nearby states get
    nearby noise (white noise would differ by its full std), and log_std gets a gradient."""
    a = actor()
    obs = torch.randn(1, 3)
    with torch.no_grad():
        dist = a.dist(torch.cat([obs, obs + 1e-3]))
        theta = a.gsde_matrix(1).expand(2, -1, -1)
        x, _ = a.gsde_sample(torch.cat([obs, obs + 1e-3]), dist, theta)
        noise = x - dist.mean
    assert float((noise[0] - noise[1]).abs().max()) < 0.05 * float(noise.abs().max())
    dist = a.dist(obs)
    a.log_prob(dist, torch.zeros(1, 2)).sum().backward()
    assert a.log_std.grad is not None and float(a.log_std.grad.abs().sum()) > 0


@pytest.mark.parametrize("init_log_std", [0.0, -1.0])
def test_the_initial_action_std_is_exp_init_log_std_times_the_features_rms(init_log_std):
    """Each noise std starts at exp(init_log_std) / sqrt(H), so a state's action std is
    exp(init_log_std) rms(z(s)): the plain policy's std for unit-scale features, however wide the
    trunk (at exp(init_log_std) itself it would grow as sqrt(H))."""
    for width in (16, 256):
        torch.manual_seed(0)
        head = GaussianHead(gsde=True, init_log_std=init_log_std)
        a = GaussianActor(3, 2, LOW, HIGH, (width, width), head)
        obs = 3 * torch.randn(64, 3)
        with torch.no_grad():
            z = a.trunk(obs).double()
            expected = np.exp(init_log_std) * torch.sqrt(
                z.square().mean(-1) + GSDE_EPS / np.exp(2 * init_log_std)
            )
            torch.testing.assert_close(
                a.dist(obs).std.double(), expected.unsqueeze(-1).expand(-1, 2), rtol=1e-5, atol=1e-7
            )


def test_gsde_settings_are_checked():
    ppo = ALGORITHMS["ppo"]
    with pytest.raises(HelmsmanError, match="drop state_dependent_std"):
        ppo.make_config("Pendulum-v1", None, gsde=True, state_dependent_std=True)
    with pytest.raises(HelmsmanError, match="gsde_sample_freq must be -1 or at least 1"):
        ppo.make_config("Pendulum-v1", None, gsde=True, gsde_sample_freq=0)
    with pytest.raises(HelmsmanError, match="gsde"):
        ppo.make_config("Pendulum-v1", None, gsde=True, dist="beta")


@pytest.mark.parametrize("name", ["ppo", "trpo", "reinforce", "sac"])
def test_a_sample_freq_without_gsde_is_a_warning(name):
    spec = ALGORITHMS[name]
    default = spec.make_config("Pendulum-v1", None).gsde_sample_freq
    other = 8 if default != 8 else 2
    said = [
        w
        for w in spec.make_config("Pendulum-v1", None, gsde_sample_freq=other).warnings()
        if "gsde_sample_freq" in w
    ]
    assert len(said) == 1 and "--gsde" in said[0]
    assert not any(
        "gsde_sample_freq" in w
        for w in spec.make_config("Pendulum-v1", None, gsde=True, gsde_sample_freq=other).warnings()
    )
    assert not any(
        "gsde_sample_freq" in w for w in spec.make_config("Pendulum-v1", None).warnings()
    )


@pytest.mark.parametrize("freq, fresh", [(-1, 1), (4, 64 // 4)])
def test_the_noise_matrix_is_held_for_gsde_sample_freq_steps(freq, fresh, tmp_path, monkeypatch):
    """A rollout of 64 steps per env draws one matrix per rollout (-1) or one every 4 steps."""
    calls = []
    original = GaussianActor.gsde_matrix
    monkeypatch.setattr(
        GaussianActor, "gsde_matrix", lambda self, n: calls.append(n) or original(self, n)
    )
    spec = ALGORITHMS["trpo"]
    cfg = spec.make_config("Pendulum-v1", None, run_dir=str(tmp_path / "r"), steps=128, num_envs=2,
                           n_steps=64, hidden=(16, 16), gsde=True, gsde_sample_freq=freq,
                           eval_every=128, eval_episodes=1, log_every=128, progress=False,
                           tensorboard=False)
    spec.train(cfg)
    assert calls == [2] * fresh
    theta = load_checkpoint(RunDir(tmp_path / "r").last)["loop"]["gsde_theta"]
    assert theta.shape == (2, 16, 1)


# -- SAC
# --------------------------------------------------------------------------------------------
def sac_agent(**overrides):
    spec = ALGORITHMS["sac"]
    cfg = spec.make_config("Pendulum-v1", None, gsde=True, hidden=(16, 16), **overrides)
    torch.manual_seed(0)
    return spec.build(cfg, 3, 1, np.array([-2.0]), np.array([2.0]), torch.device("cpu")), cfg


def test_sac_explores_with_the_matrix_it_holds_and_its_policy_is_that_noise_s_gaussian():
    from helmsman.training.noise import GsdeNoise, NoiseBank

    algo, _ = sac_agent(gsde_sample_freq=3)
    actor, obs = algo.agent.actor, torch.randn(1, 3)
    bank = NoiseBank([GsdeNoise(3, seed=5)])
    with torch.no_grad():
        # the same state 7 times
        actions = torch.cat([algo.explore(obs, 0, bank) for _ in range(7)])
        dist = actor.dist(obs)
        z = actor.trunk(obs)
        variance = z.square() @ actor.log_std.exp().square()
        torch.testing.assert_close(
            dist.base.std.square(), variance + GSDE_EPS, rtol=1e-5, atol=1e-8
        )
    # one matrix for steps 1-3, a fresh one for 4-6, another for 7: equal actions within a window
    assert torch.equal(actions[0], actions[1]) and torch.equal(actions[1], actions[2])
    assert not torch.equal(actions[2], actions[3]) and torch.equal(actions[3], actions[5])
    assert not torch.equal(actions[5], actions[6])
    episode = NoiseBank([GsdeNoise(-1, seed=5)])  # -1: a fresh matrix at each episode start only
    with torch.no_grad():
        first = [algo.explore(obs, 0, episode) for _ in range(3)]
        episode.reset(0)
        second = algo.explore(obs, 0, episode)
    assert torch.equal(first[0], first[2]) and not torch.equal(first[0], second)


def test_sac_gsde_settings_are_checked():
    with pytest.raises(
        HelmsmanError, match="gsde is the exploration noise of the squashed Gaussian"
    ):
        sac_agent(noise="pink")
    with pytest.raises(HelmsmanError, match="gsde_sample_freq must be -1 or at least 1"):
        sac_agent(gsde_sample_freq=0)


# -- issue 42, item 8: the noise is drawn from the distribution that scores it -------------------
def test_a_wide_noise_is_drawn_with_the_std_its_log_probability_uses():
    torch.manual_seed(0)
    a = GaussianActor(3, 2, LOW, HIGH, (16, 16), GaussianHead(gsde=True, init_log_std=3.0))
    obs = 3.0 * torch.randn(6, 3)
    with torch.no_grad():
        dist = a.dist(obs)
        true_std = gsde_log_std(a.trunk(obs), a.log_std).exp()
        assert (true_std > 1.5 * math.exp(LOG_STD_MAX)).any()  # the clamp is at work
        assert torch.allclose(dist.std, true_std.clamp(max=math.exp(LOG_STD_MAX)))
        draws = torch.stack([a.gsde_sample(obs, dist, a.gsde_matrix(6))[0] for _ in range(4000)])
    torch.testing.assert_close(draws.std(0), dist.std, rtol=0.06, atol=0)


def test_sac_explores_with_the_std_its_log_probability_uses(monkeypatch):
    from helmsman.algos.sac import gsde_sample
    from helmsman.training.noise import GsdeNoise, NoiseBank

    algo, _ = sac_agent()
    actor = algo.agent.actor
    with torch.no_grad():
        actor.log_std.fill_(3.0)
    monkeypatch.setattr(SquashedGaussian, "squash", lambda self, u: u)  # the pre-tanh sample
    obs = torch.randn(4, 3)
    with torch.no_grad():
        dist = actor.dist(obs)
        true_std = gsde_log_std(actor.trunk(obs), actor.log_std).exp()
        assert (true_std > 1.15 * math.exp(LOG_STD_MAX)).all()
        draws = []
        for seed in range(3000):
            bank = NoiseBank([GsdeNoise(-1, seed=seed) for _ in range(4)])
            draws.append(gsde_sample(actor, obs, bank))
        draws = torch.stack(draws)
    torch.testing.assert_close(draws.std(0), dist.base.std, rtol=0.06, atol=0)
