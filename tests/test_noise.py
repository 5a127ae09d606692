"""Exploration noise (:mod:`helmsman.training.noise`): the statistics of each process against
independent computations, seeding, checkpoint round trips and episode resets, and its wiring into
TD3/DDPG and the max-entropy family (white is exactly the draws made before)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch
from conftest import assert_clean_error, run_cli

from helmsman.algos import ALGORITHMS
from helmsman.algos.maxent import squashed_sample
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.noise import (
    DEFAULT_CHUNK,
    OU_DT,
    OU_THETA,
    ColoredNoise,
    NoiseBank,
    OrnsteinUhlenbeckNoise,
    WhiteNoise,
    colored_sequence,
    noise_seed,
)
from helmsman.training.runs import RunDir

LIKE = torch.zeros(3)


def draws(process, n: int, like: torch.Tensor = LIKE) -> torch.Tensor:
    """``n`` consecutive draws: ``[n, A]``."""
    return torch.stack([process.sample(like) for _ in range(n)])


def through_checkpoint(state: dict) -> dict:
    """``state`` after a save and a ``weights_only`` load, as a checkpoint holds it."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


# -- colored noise
# ------------------------------------------------------------------------------------
@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0])
@pytest.mark.parametrize("length", [1000, 201])
def test_colored_noise_has_a_power_law_spectrum_of_slope_minus_beta(beta, length):
    # 2000 sequences
    y = colored_sequence(length, 2000, beta, torch.Generator().manual_seed(1)).numpy()
    power = (np.abs(np.fft.rfft(y, axis=0)) ** 2).mean(1)  # mean periodogram, NumPy's FFT
    f = np.fft.rfftfreq(length)
    inner = slice(1, len(f) - 1)  # neither DC nor Nyquist
    slope = np.polyfit(np.log(f[inner]), np.log(power[inner]), 1)[0]
    assert slope == pytest.approx(-beta, abs=0.03)


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0])
def test_colored_noise_has_unit_variance_at_every_step(beta):
    y = colored_sequence(200, 4000, beta, torch.Generator().manual_seed(2))  # [200, 4000]
    assert y.dtype == torch.float64 and y.shape == (200, 4000)
    assert float(y.var()) == pytest.approx(1.0, abs=0.03)
    for t in (0, 57, 199):  # stationary: across realizations at one step too (std error ~0.022)
        assert float(y[t].var()) == pytest.approx(1.0, abs=0.1), t
    assert abs(float(y.mean())) < 0.05


def test_pink_noise_is_correlated_in_time_and_white_is_not():
    def lag1(y):
        return float(np.corrcoef(y[:-1].ravel(), y[1:].ravel())[0, 1])

    g = torch.Generator().manual_seed(3)
    white, pink = (colored_sequence(1000, 200, beta, g).numpy() for beta in (0.0, 1.0))
    assert abs(lag1(white)) < 0.02
    assert lag1(pink) > 0.6
    # a pink sequence drifts: its episode mean varies far more than white noise's 1/sqrt(1000)
    assert pink.mean(0).std() > 5 * white.mean(0).std()


def test_a_pink_process_consumes_one_sequence_per_episode_and_draws_the_next_when_used_up():
    a, b = ColoredNoise(3, 10, seed=4), ColoredNoise(3, 10, seed=4)
    first = draws(a, 25)  # 2.5 sequences
    g = torch.Generator().manual_seed(4)
    expected = torch.cat([colored_sequence(10, 3, 1.0, g) for _ in range(3)])[:25].float()
    assert torch.equal(first, expected)
    # reset mid-sequence: the rest of the sequence is dropped, the next draw starts a fresh one
    draws(b, 5)
    b.reset()
    assert b.position == b.length
    assert torch.equal(draws(b, 10), expected[10:20])


# -- Ornstein-Uhlenbeck
# -------------------------------------------------------------------------------
def test_ou_noise_is_stationary_with_unit_variance_and_autocorrelation_decay_to_the_lag():
    ou = OrnsteinUhlenbeckNoise(4000, seed=5)
    x = draws(ou, 301, torch.zeros(4000)).double().numpy()  # [301, 4000] independent dims
    decay = 1.0 - OU_THETA * OU_DT
    for t in (0, 150, 300):  # starts from the stationary law: unit variance from the first step
        assert x[t].var() == pytest.approx(1.0, abs=0.08), t
    for lag in (1, 50, 300):
        assert np.corrcoef(x[0], x[lag])[0, 1] == pytest.approx(decay**lag, abs=0.04), lag


def test_ou_reset_starts_an_independent_stationary_draw():
    ou = OrnsteinUhlenbeckNoise(4000, seed=6)
    before = draws(ou, 10, torch.zeros(4000))[-1].double().numpy()
    ou.reset()
    after = ou.sample(torch.zeros(4000)).double().numpy()
    assert abs(np.corrcoef(before, after)[0, 1]) < 0.06  # without the reset it would be ~0.9985
    assert after.var() == pytest.approx(1.0, abs=0.08)


# -- white
# ------------------------------------------------------------------------------------------
def test_white_noise_is_the_global_generators_randn_like():
    torch.manual_seed(7)
    got = draws(WhiteNoise(), 5)
    torch.manual_seed(7)
    assert torch.equal(got, torch.stack([torch.randn_like(LIKE) for _ in range(5)]))
    assert WhiteNoise().state_dict() == {"kind": "white"}


def test_white_noise_reproduces_the_exploration_draws_of_td3_and_sac_before_noise_processes():
    obs = torch.randn(1, 3)
    cfg = ALGORITHMS["td3"].make_config("Pendulum-v1", None)
    td3 = ALGORITHMS["td3"].build(cfg, 3, 1, np.array([-2.0]), np.array([2.0]), torch.device("cpu"))
    with torch.no_grad():
        torch.manual_seed(8)
        got = td3.explore(obs, 0, NoiseBank([WhiteNoise()]))[0]  # [N = 1, A]
        torch.manual_seed(8)
        mu = td3.agent.actor(obs)[0]
        assert torch.equal(
            got, (mu + cfg.exploration_noise * torch.randn_like(mu)).clamp(-1.0, 1.0)
        )

        sac = ALGORITHMS["sac"].build(
            ALGORITHMS["sac"].make_config("Pendulum-v1", None),
            3,
            2,
            np.array([-1.0, 0.0]),
            np.array([1.0, 3.0]),
            torch.device("cpu"),
        )
        torch.manual_seed(9)
        got = squashed_sample(sac.agent.actor, obs, NoiseBank([WhiteNoise()]))[0]
        torch.manual_seed(9)
        dist = sac.agent.actor.dist(obs)
        assert torch.equal(got, dist.squash(dist.base.sample())[0])  # the code squashed_sample had


def test_sac_explores_with_mu_plus_sigma_times_the_noise_draw():
    sac = ALGORITHMS["sac"].build(
        ALGORITHMS["sac"].make_config("Pendulum-v1", None),
        3,
        2,
        np.array([-1.0, -1.0]),
        np.array([1.0, 1.0]),
        torch.device("cpu"),
    )
    obs = torch.randn(1, 3)
    with torch.no_grad():
        got = draws(ColoredNoise(2, 10, seed=1), 4, torch.zeros(2))
        mean, log_std = sac.agent.actor(obs)
        pink = ColoredNoise(2, 10, seed=1)
        actions = torch.cat([sac.explore(obs, 0, NoiseBank([pink])) for _ in range(4)])
    assert torch.allclose(actions, torch.tanh(mean + log_std.exp() * got), atol=1e-6)


# -- seeding and checkpoints
# ------------------------------------------------------------------------
def test_noise_is_reproducible_from_the_seed_and_apart_per_env():
    cfg = ALGORITHMS["td3"].make_config("Pendulum-v1", None, noise="pink", seed=3)
    same = [draws(cfg.make_noise(3, 200), 20) for _ in range(2)]
    assert torch.equal(*same)
    other_env = draws(cfg.make_noise(3, 200, index=1), 20)
    other_seed = draws(
        ALGORITHMS["td3"].make_config("Pendulum-v1", None, noise="pink", seed=4).make_noise(3, 200),
        20,
    )
    assert not torch.allclose(same[0], other_env) and not torch.allclose(same[0], other_seed)
    assert len({noise_seed(0, 0), noise_seed(0, 1), noise_seed(1, 0)}) == 3


@pytest.mark.parametrize("kind", ["pink", "ou"])
def test_a_state_dict_round_trip_continues_the_same_sequence(kind):
    def make(seed):
        return (
            ColoredNoise(3, 10, seed=seed)
            if kind == "pink"
            else OrnsteinUhlenbeckNoise(3, seed=seed)
        )

    a = make(10)
    draws(a, 7)
    state = through_checkpoint(a.state_dict())
    b = make(99)  # another seed: everything comes from the state
    b.load_state_dict(state)
    assert torch.equal(draws(a, 30), draws(b, 30))  # across the end of pink's sequence too
    a.reset(), b.reset()
    assert torch.equal(draws(a, 5), draws(b, 5))


def test_a_state_of_another_kind_is_refused_in_one_sentence():
    with pytest.raises(
        HelmsmanError,
        match="exploration noise is 'pink', not 'ou'; resume with the run's own --noise",
    ):
        OrnsteinUhlenbeckNoise(1).load_state_dict(ColoredNoise(1, 5).state_dict())


def test_a_pink_sequence_is_the_time_limit_long_unless_noise_chunk_says():
    def cfg(**kw):
        return ALGORITHMS["sac"].make_config("Pendulum-v1", None, **{"noise": "pink", **kw})

    assert cfg().make_noise(2, 200).length == 200
    assert cfg().make_noise(2, None).length == DEFAULT_CHUNK
    assert cfg(noise_chunk=64).make_noise(2, 200).length == 64
    assert isinstance(
        ALGORITHMS["sac"].make_config("Pendulum-v1", None).make_noise(2, 200), WhiteNoise
    )
    assert isinstance(cfg(noise="ou").make_noise(2, 200), OrnsteinUhlenbeckNoise)


@pytest.mark.parametrize("name", ["td3", "ddpg", "sac", "crossq", "tqc"])
def test_the_noise_settings_are_checked(name):
    spec = ALGORITHMS[name]
    assert spec.make_config("Pendulum-v1", None).noise == "white"
    with pytest.raises(HelmsmanError, match="noise must be one of white, pink, ou, not 'bad'"):
        spec.make_config("Pendulum-v1", None, noise="bad")
    with pytest.raises(HelmsmanError, match="noise_chunk must be 0"):
        spec.make_config("Pendulum-v1", None, noise_chunk=-1)
    with pytest.raises(HelmsmanError, match="noise_beta must be a finite number"):
        spec.make_config("Pendulum-v1", None, noise_beta=float("nan"))
    assert any(
        "noise_beta" in w for w in spec.make_config("Pendulum-v1", None, noise_beta=2.0).warnings()
    )
    assert not spec.make_config("Pendulum-v1", None, noise="pink", noise_beta=2.0).warnings()


# -- the loop
# -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["td3", "sac"])
def test_a_run_with_pink_noise_logs_finishes_and_resets_the_sequence_each_episode(
    name, tmp_path, capsys
):
    run = tmp_path / name
    flags = [
        "--learning-starts",
        "50",
        "--eval-every",
        "300",
        "--eval-episodes",
        "1",
        "--log-every",
        "100",
        "--hidden",
        "32",
        "32",
        "--batch-size",
        "64",
        "--no-progress",
        "--no-tensorboard",
    ]
    assert (
        main(
            [
                "train",
                name,
                "--env",
                "Pendulum-v1",
                "--preset",
                "none",
                "--steps",
                "300",
                "--noise",
                "pink",
                "--run-dir",
                str(run),
                *flags,
            ]
        )
        == 0
    )
    metrics = read_metrics(run)
    assert {"rollout/ep_return", "eval/return", "train/critic_loss"} <= set(metrics)
    assert json.loads(RunDir(run).config.read_text())["config"]["noise"] == "pink"
    noise = load_checkpoint(RunDir(run).last)["noise"]
    assert noise["kind"] == "pink" and noise["sequence"].shape == (200, 1)  # Pendulum's time limit
    # exploring from step 50, a new sequence at the episode start at step 200: 100 steps into it
    # (without the reset the first sequence would have run out at step 250, 50 steps into the next)
    assert noise["position"] == 100


def test_a_bad_noise_is_one_sentence_on_the_command_line():
    proc = run_cli(
        "train", "td3", "--env", "Pendulum-v1", "--steps", "10", "--noise", "bad", "--no-progress"
    )
    assert_clean_error(proc, "noise must be one of white, pink, ou, not 'bad'")
    assert proc.stderr.strip().count("\n") == 0, proc.stderr
