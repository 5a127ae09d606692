"""The env collector both loops share: true final observations, episode sums, finite checks,
snapshots and their resume, and what each observation view folds into the statistics."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import BAD_STEP, NAN_OBS_ID

from helmsman.core.normalize import ObsNormalizer
from helmsman.errors import HelmsmanError
from helmsman.training.collector import Collector, NormalizedObservations, RawObservations
from helmsman.training.envs import make_vec_env
from helmsman.training.noise import NoiseBank, OrnsteinUhlenbeckNoise

CPU = torch.device("cpu")


class FakeSession:
    """What the collector reads and calls of a :class:`~helmsman.training.lifecycle.Session`."""

    def __init__(self, env: str, num_envs: int = 2, step: int = 0,
                 env_snapshot: bool = True) -> None:
        self.cfg = SimpleNamespace(env=env, num_envs=num_envs, vector="sync", seed=0)
        self.step, self.env_snapshot = step, env_snapshot
        self.episodes: list[tuple[int, float, int]] = []
        self.closers: list = []
        self.saved = None
        self.step_hooks: list = []  # no callback has on_step

    def on_exit(self, close) -> None:
        self.closers.append(close)

    def episode_done(self, ep_return: float, ep_length: int) -> None:
        self.episodes.append((self.step, ep_return, ep_length))

    def broken_env(self, problem: str, snapshot) -> HelmsmanError:
        self.saved = snapshot()
        return HelmsmanError(problem)


def actions(n: int, t: int) -> np.ndarray:
    return np.full((n, 1), np.sin(0.1 * t), np.float32)


def test_a_step_returns_the_true_final_observation_and_counts_the_episodes():
    session = FakeSession("Pendulum-v1")  # 200-step episodes, cut by truncation
    envs = Collector(session, RawObservations(None, CPU))
    envs.start(None)
    plain = make_vec_env("Pendulum-v1", 2)  # the same envs stepped by hand
    obs, _ = plain.reset(seed=0)
    np.testing.assert_array_equal(envs.obs, obs)
    returns = np.zeros(2)
    for t in range(200):
        step = envs.step(actions(2, t))
        np.testing.assert_array_equal(step.obs, obs)
        obs, reward, terminated, truncated, infos = plain.step(actions(2, t))
        returns += reward
        np.testing.assert_array_equal(step.reward, reward)
    assert step.truncated.all() and not step.terminated.any() and step.ended.tolist() == [0, 1]
    np.testing.assert_array_equal(step.next_obs, np.stack(infos["final_obs"]))  # not the reset obs
    np.testing.assert_array_equal(envs.obs, obs)  # the envs are at the next episodes' first obs
    assert not np.allclose(envs.obs, step.next_obs)
    assert session.step == 400
    assert session.episodes == [(400, returns[0], 200), (400, returns[1], 200)]
    assert envs.ep_return.tolist() == [0.0, 0.0] and envs.ep_length.tolist() == [0, 0]
    plain.close()
    for close in session.closers:
        close()


def test_a_non_finite_observation_stops_after_saving_the_last_good_state_without_the_envs():
    session = FakeSession(NAN_OBS_ID, num_envs=1)
    state = lambda: ({"buffer": "kept"}, {"extra": 1})  # noqa: E731 - the loop's own part
    envs = Collector(session, RawObservations(None, CPU), state=state)
    envs.start(None)
    for t in range(BAD_STEP - 1):
        envs.step(actions(1, t))
    good = envs.obs.copy()
    with pytest.raises(HelmsmanError, match=f"observation at env step {BAD_STEP} has non-finite"):
        envs.step(actions(1, BAD_STEP))
    entries, loop = session.saved
    assert entries == {"buffer": "kept", "envs": None} and loop["extra"] == 1
    assert session.step == BAD_STEP - 1 and torch.equal(loop["obs"], torch.as_tensor(good))
    assert loop["ep_length"].tolist() == [BAD_STEP - 1]


def ou_bank(n: int) -> NoiseBank:
    return NoiseBank([OrnsteinUhlenbeckNoise(1, seed=i) for i in range(n)])


def test_a_resume_goes_on_in_the_saved_episodes_or_starts_fresh_ones_where_it_may_not():
    session = FakeSession("Pendulum-v1")
    noise = ou_bank(2)
    envs = Collector(session, RawObservations(None, CPU), noise)
    envs.start(None)
    for t in range(30):
        envs.step(actions(2, t))
        noise.sample(torch.zeros(2, 1))
    entries, loop = envs.snapshot()
    ckpt = {**entries, "loop": loop}
    assert len(ckpt["envs"]) == 2 and loop["ep_length"].tolist() == [30, 30] and "noise" in ckpt
    ahead = [envs.step(actions(2, t)).next_obs for t in range(30, 40)]
    after = noise.sample(torch.zeros(2, 1))

    restored_session = FakeSession("Pendulum-v1", step=60)
    restored_noise = ou_bank(2)
    restored = Collector(restored_session, RawObservations(None, CPU), restored_noise)
    restored.start(ckpt, on_fresh=lambda obs: pytest.fail("the saved episodes go on"))
    assert restored.ep_length.tolist() == [30, 30]
    for t, expected in zip(range(30, 40), ahead, strict=True):
        np.testing.assert_array_equal(restored.step(actions(2, t)).next_obs, expected)
    assert torch.equal(restored_noise.sample(torch.zeros(2, 1)), after)

    cut: list = []
    fresh_session = FakeSession("Pendulum-v1", step=60, env_snapshot=False)  # --no-env-snapshot
    fresh_noise = ou_bank(2)
    fresh = Collector(fresh_session, RawObservations(None, CPU), fresh_noise)
    fresh.start(ckpt, on_fresh=cut.append)
    np.testing.assert_array_equal(cut[0], loop["obs"].numpy())  # where the cut episodes had reached
    assert fresh.ep_length.tolist() == [0, 0] and all(len(p.x) == 0 for p in fresh_noise.processes)
    first, _ = make_vec_env("Pendulum-v1", 2).reset(seed=60)  # seeded seed + step
    np.testing.assert_array_equal(fresh.obs, first)


@pytest.mark.parametrize("view, folded", [
    (RawObservations, 1 + 300 + 1),  # every observation collected: true final ones and resets
    (NormalizedObservations, 1 + 300),  # the ones the policy acts on: resets, not final ones
])
def test_each_view_folds_what_its_loop_stores(view, folded):
    norm = ObsNormalizer(3)
    session = FakeSession("Pendulum-v1", num_envs=1)
    envs = Collector(session, view(norm, CPU))
    envs.start(None)
    for t in range(300):
        step = envs.step(actions(1, t))
    assert float(norm.count) == pytest.approx(folded)
    if view is NormalizedObservations:  # stored as the policy saw them: normalized float32 tensors
        assert isinstance(step.obs, torch.Tensor) and step.obs.dtype == torch.float32
        assert step.obs.abs().max() < 5.0
    else:  # raw, as the env returned them
        assert isinstance(step.obs, np.ndarray) and np.abs(step.obs).max() > 1.0
