"""n-step returns (``--n-step``): the sampled targets against a float64 reference, the one-step
case unchanged, the refusals, and an n-step run that resumes exactly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from conftest import SMALL

from helmsman.algos import ALGORITHMS
from helmsman.core.buffers import Batch, ReplayBuffer, continuation
from helmsman.core.nstep import NStepBatch, NStepReplayBuffer
from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.offpolicy import make_buffer
from helmsman.training.runs import RunDir

GAMMA = 0.9


def fill(buffer: ReplayBuffer, num_envs: int, steps: int, seed: int = 0) -> list[list[dict]]:
    """``steps`` steps of ``num_envs`` envs added as the off-policy loop adds them (env 0 first),
    episodes ending at random by termination or truncation; returns each env's transitions in
    float64, the reference's data. ``obs[0]`` is the transition's count of additions, so a sampled
    row says which transition it started from."""
    rng = np.random.default_rng(seed)
    history: list[list[dict]] = [[] for _ in range(num_envs)]
    count = 0
    for _ in range(steps):
        for i in range(num_envs):
            reward = float(np.float32(rng.normal()))
            end = rng.random()
            terminated, truncated = end < 0.12, 0.12 <= end < 0.24
            obs = np.array([count, i], np.float32)
            next_obs = np.array([count + 0.5, rng.normal()], np.float32)
            buffer.add(obs, np.zeros(1), reward, next_obs, terminated, truncated)
            history[i].append(dict(count=count, reward=reward, terminated=terminated,
                                   truncated=truncated, next_obs=next_obs))
            count += 1
    return history


def reference(history: list[list[dict]], count: int, n: int, gamma: float) -> tuple:
    """The n-step return of the transition added ``count``-th, by a plain loop in float64:
    ``(return, k, the transition it bootstraps from)``."""
    env = next(e for e in history if any(t["count"] == count for t in e))
    start = next(p for p, t in enumerate(env) if t["count"] == count)
    ret, k, last = 0.0, 0, None
    for t in env[start:start + n]:
        ret += gamma**k * t["reward"]
        k, last = k + 1, t
        if t["terminated"] or t["truncated"]:
            break
    return ret, k, last


@pytest.mark.parametrize("capacity", [10_000, 61])  # 61: the ring has wrapped, mid-step
@pytest.mark.parametrize("n,num_envs", [(3, 1), (3, 4), (5, 3)])
def test_sampled_returns_equal_a_float64_reference(capacity, n, num_envs):
    buffer = NStepReplayBuffer(capacity, 2, 1, n, GAMMA, num_envs)
    history = fill(buffer, num_envs, 80)
    batch = buffer.sample(3000, torch.Generator().manual_seed(1))
    ended = {"terminated": 0, "truncated": 0, "full": 0, "newest": 0}
    for row in range(len(batch.reward)):
        count = int(batch.obs[row, 0])
        ret, k, last = reference(history, count, n, GAMMA)
        assert float(batch.reward[row]) == pytest.approx(ret, rel=1e-6, abs=1e-6)
        assert float(batch.discount[row]) == pytest.approx(GAMMA**k, rel=1e-6)
        np.testing.assert_array_equal(batch.next_obs[row].numpy(), last["next_obs"])
        assert float(batch.terminated[row]) == float(last["terminated"])
        assert float(batch.truncated[row]) == float(last["truncated"])
        kind = ("terminated" if last["terminated"] else "truncated" if last["truncated"]
                else "full" if k == n else "newest")
        ended[kind] += 1
    # every way a return ends was sampled: a termination or a truncation inside the n steps, all
    # n steps, and the newest transitions of an env (its successors not collected yet)
    assert min(ended.values()) > 0, ended
    # the Bellman target's weight: gamma^k where the episode goes on or was truncated, 0 after a
    # termination
    expected = batch.discount * (1.0 - batch.terminated)
    assert torch.equal(continuation(batch, GAMMA), expected)


def test_one_step_batches_are_the_plain_buffers():
    plain, nstep = ReplayBuffer(100, 2, 1), NStepReplayBuffer(100, 2, 1, 1, GAMMA, 2)
    fill(plain, 2, 30)
    fill(nstep, 2, 30)
    a = plain.sample(64, torch.Generator().manual_seed(3))
    b = nstep.sample(64, torch.Generator().manual_seed(3))
    for name in ReplayBuffer.FIELDS:
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert not hasattr(a, "discount") and torch.allclose(b.discount, torch.full((64,), GAMMA))
    assert torch.equal(continuation(a, GAMMA), GAMMA * (1.0 - a.terminated))


def test_the_default_builds_the_one_step_buffer_and_n_step_builds_its_own():
    sac = ALGORITHMS["sac"]
    env = None  # a plain buffer needs no env
    assert type(make_buffer(sac.make_config("Pendulum-v1"), env, 3, 1, "cpu")) is ReplayBuffer
    cfg = sac.make_config("Pendulum-v1", n_step=3, num_envs=2, gamma=0.95)
    buffer = make_buffer(cfg, env, 3, 1, "cpu")
    assert isinstance(buffer, NStepReplayBuffer)
    assert (buffer.n, buffer.gamma, buffer.num_envs) == (3, 0.95, 2)


def test_a_cut_resume_truncates_each_envs_newest_transition():
    buffer = NStepReplayBuffer(100, 1, 1, 4, GAMMA, 3)
    for count in range(6):  # two steps of three envs; env 1's last step terminated
        buffer.add(np.array([count]), np.zeros(1), 1.0, np.zeros(1), count == 4, False)
    buffer.cut_episode()
    assert buffer.truncated[:6].tolist() == [0, 0, 0, 1, 0, 1]
    assert buffer.terminated[:6].tolist() == [0, 0, 0, 0, 1, 0]
    for count in range(6, 9):  # the fresh episodes after the resume
        buffer.add(np.array([count]), np.zeros(1), 1.0, np.zeros(1), False, False)
    batch = buffer.sample(300, torch.Generator().manual_seed(0))
    steps = (batch.discount.log() / np.log(GAMMA)).round().long()
    count = batch.obs[:, 0].long()
    assert set(count.tolist()) == set(range(9))
    # no sum crosses the cut: the newest transitions before it are one-step returns
    assert (steps[(count >= 3) & (count < 6)] == 1).all() and (steps[count < 3] == 2).all()


def test_the_buffer_saves_and_loads_exactly():
    a = NStepReplayBuffer(50, 2, 1, 3, GAMMA, 2)
    fill(a, 2, 40)
    b = NStepReplayBuffer(50, 2, 1, 3, GAMMA, 2)
    b.load_state_dict(a.state_dict())
    sa, sb = (x.sample(128, torch.Generator().manual_seed(5)) for x in (a, b))
    assert all(torch.equal(x, y) for x, y in zip(sa, sb, strict=True))


def test_zero_steps_and_her_are_refused_in_one_sentence():
    sac = ALGORITHMS["sac"]
    with pytest.raises(HelmsmanError, match=r"n_step must be at least 1 \(1 is the one-step"):
        sac.make_config("Pendulum-v1", n_step=0)
    with pytest.raises(HelmsmanError, match="drop --her or --n-step"):
        sac.make_config("Pendulum-v1", n_step=3, her=True)
    assert sac.make_config("Pendulum-v1", n_step=1, her=True).her  # one step works with HER


@pytest.mark.parametrize("name", ["sac", "td3", "crossq", "tqc", "dqn-grid"])
def test_every_off_policy_algorithm_takes_n_step(name):
    cfg = ALGORITHMS[name].make_config("Pendulum-v1", n_step=3)
    assert cfg.n_step == 3 and dataclasses.asdict(cfg)["n_step"] == 3


def test_a_target_reads_the_batch_discount():
    """SAC's critic target is r + gamma^k (1 - terminated) (Q - alpha log pi): with the same
    batch and critics, a discount of gamma^2 changes the target exactly by it."""
    from helmsman.algos import sac

    cfg = sac.SPEC.make_config("Pendulum-v1", None, hidden=(8,))
    algo = sac.SPEC.build(cfg, 3, 1, np.array([-2.0]), np.array([2.0]), torch.device("cpu"))
    torch.manual_seed(0)
    b = Batch(torch.randn(4, 3), torch.rand(4, 1) * 2 - 1, torch.randn(4), torch.randn(4, 3),
              torch.tensor([0.0, 1.0, 0.0, 0.0]), torch.zeros(4))
    alpha = torch.tensor(0.0)
    def loss(batch):  # the same next actions each time
        torch.manual_seed(1)
        with torch.no_grad():
            return sac.critic_loss(algo.agent, batch, cfg.gamma, alpha)

    one = loss(b)
    same = loss(NStepBatch(*b, discount=torch.full((4,), cfg.gamma)))
    two = loss(NStepBatch(*b, discount=torch.full((4,), cfg.gamma**2)))
    assert torch.equal(same.loss, one.loss) and not torch.equal(two.loss, one.loss)


@pytest.mark.parametrize("name", ["sac", "td3"])
def test_an_n_step_run_cut_and_resumed_equals_an_uncut_one(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    spec = ALGORITHMS[name]

    def config(run_dir):
        return spec.make_config("Pendulum-v1", None, run_dir=str(run_dir),
                                **{**SMALL, "steps": 500}, n_step=3, num_envs=2)

    full = spec.train(config(tmp_path / "a"))
    spec.train(config(tmp_path / "b"), stop_at=250)
    spec.train(spec.config_from_run(tmp_path / "b"), resume=True)
    drop = ("time/",)
    ma, mb = ({k: v for k, v in read_metrics(p).items() if not k.startswith(drop)}
              for p in (tmp_path / "a", tmp_path / "b"))
    assert ma == mb and full.step == 500
    la, lb = (load_checkpoint(RunDir(p).last) for p in (tmp_path / "a", tmp_path / "b"))
    assert all(torch.equal(v, lb["agent"][k]) for k, v in la["agent"].items())
