"""Goal-conditioned envs: Dict observations flattened goals first, Hindsight Experience Replay,
``eval/success_rate``; on the test suite's ``HelmsmanReach-v0`` and, marked slow, FetchReach-v4."""

from __future__ import annotations

import json
import math

import custom_envs  # noqa: F401  (registers HelmsmanReach-v0)
import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import assert_clean_error, run_cli

import helmsman
from helmsman.algos import ALGORITHMS
from helmsman.core.buffers import HerReplayBuffer, HerSpec, ReplayBuffer
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.envs import EnvRef, FlatDictObservation, dict_layout
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import RunDir

REACH = "HelmsmanReach-v0"
TINY = dict(learning_starts=100, hidden=(32, 32), batch_size=64, eval_every=250, eval_episodes=5,
            log_every=125, progress=False, tensorboard=False, threads=1)


def test_a_dict_observation_is_one_vector_goals_first():
    env = EnvRef(REACH).make()
    layout = dict_layout(env)
    assert list(layout.layout) == ["observation", "achieved_goal", "desired_goal"]
    assert env.observation_space.shape == (6,) and layout.is_goal_env
    obs, _ = env.reset(seed=3)
    base = env.unwrapped
    np.testing.assert_array_equal(
        obs, np.concatenate([base.x, base.x, base.goal]).astype(np.float32)
    )
    # the other keys follow, sorted, and each is flattened
    space = gym.spaces.Dict(
        {
            "z": gym.spaces.Box(0, 1, (2, 2)),
            "observation": gym.spaces.Box(-1, 1, (3,)),
            "a": gym.spaces.Box(-5, 5, (1,)),
        }
    )
    wrapped = FlatDictObservation(_Static(space))
    assert list(wrapped.layout) == [
        "observation",
        "a",
        "z",
    ] and wrapped.observation_space.shape == (8,)
    assert wrapped.observation_space.low.tolist() == [-1, -1, -1, -5, 0, 0, 0, 0]
    assert not wrapped.is_goal_env


def test_a_dict_entry_that_is_not_a_box_is_named():
    space = gym.spaces.Dict(
        {"observation": gym.spaces.Box(-1, 1, (3,)), "mode": gym.spaces.Discrete(3)}
    )
    with pytest.raises(HelmsmanError, match="'mode' is a Discrete"):
        FlatDictObservation(_Static(space))


class _Static(gym.Env):
    def __init__(self, space):
        self.observation_space, self.action_space = space, gym.spaces.Box(-1, 1, (1,))


# -- the buffer ----------------------------------------------------------------------------------
def episodes_buffer(
    capacity: int, lengths: list[int], k: int = 4, strategy: str = "future", running: int = 0
) -> HerReplayBuffer:
    """Episodes whose achieved goal after step t of episode e is (e, t + 1); desired goal (99,
    99)."""

    def reward(achieved, desired, infos):
        assert len(infos) == len(achieved)
        return -(np.linalg.norm(achieved - desired, axis=-1) > 0.5).astype(np.float32)

    buf = HerReplayBuffer(capacity, 5, 1, HerSpec(slice(1, 3), slice(3, 5), reward, k, strategy))
    for e, length in enumerate([*lengths, running]):
        for t in range(length):
            obs = np.array([t, e, t, 99, 99], np.float32)
            nxt = np.array([t + 1, e, t + 1, 99, 99], np.float32)
            end = e < len(lengths) and t == length - 1
            buf.add(obs, [0.0], -1.0, nxt, False, end)
    return buf


@pytest.mark.parametrize("strategy", HerReplayBuffer.STRATEGIES)
@pytest.mark.parametrize("capacity", [1000, 23])  # 23: the ring has overwritten the oldest episodes
def test_relabelled_goals_come_from_the_same_episode(strategy, capacity):
    lengths = [5, 9, 3, 7, 6]
    buf = episodes_buffer(capacity, lengths, k=4, strategy=strategy, running=4)
    all_lengths = [*lengths, 4]
    batch = buf.sample(20_000, torch.Generator().manual_seed(0))
    relabelled = (batch.obs[:, 3:] != 99).any(1)
    assert abs(relabelled.float().mean().item() - 0.8) < 0.02
    # untouched rows are as stored
    assert (batch.next_obs[~relabelled, 3:] == 99).all() and (batch.reward[~relabelled] == -1).all()
    stored = {(int(e), int(t)) for e, t in buf.obs[: buf.size, 1:3].tolist()}
    obs, nxt = batch.obs[relabelled], batch.next_obs[relabelled]
    assert torch.equal(obs[:, 3:], nxt[:, 3:])  # the same goal in obs and next_obs
    episode, step, goal_episode, goal_step = obs[:, 1], obs[:, 2], obs[:, 3], obs[:, 4]
    assert torch.equal(goal_episode, episode)
    for e, t, g in zip(
        episode.long().tolist(), step.long().tolist(), goal_step.long().tolist(), strict=True
    ):
        assert (e, g - 1) in stored  # the goal's transition is still in the buffer
        if strategy == "future":
            assert t + 1 <= g <= all_lengths[e]
        elif strategy == "final":
            assert g == all_lengths[e]
    # the reward is the env's for the new goal: 0 exactly where the next state achieved it
    achieved_it = (nxt[:, 1:3] - nxt[:, 3:]).norm(dim=1) <= 0.5
    assert torch.equal(batch.reward[relabelled], -(~achieved_it).float())
    if strategy == "future":  # the own next state is one of the future goals, so some rewards are 0
        assert achieved_it.any() and (~achieved_it).any()
    if strategy == "episode":  # earlier goals of the episode are drawn too
        assert (goal_step < step + 1).any()


def test_her_k0_samples_what_a_plain_buffer_samples_and_a_state_dict_round_trips():
    her = episodes_buffer(50, [5, 9, 3], k=0)
    plain = ReplayBuffer(50, 5, 1)
    for i in range(her.size):
        plain.add(her.obs[i].numpy(), her.action[i], float(her.reward[i]), her.next_obs[i].numpy(),
                  bool(her.terminated[i]), bool(her.truncated[i]))
    a, b = (
        her.sample(64, torch.Generator().manual_seed(1)),
        plain.sample(64, torch.Generator().manual_seed(1)),
    )
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    full = episodes_buffer(23, [5, 9, 3, 7], running=2)
    copy = episodes_buffer(23, [], running=0)
    copy.load_state_dict(full.state_dict())
    x, y = (
        full.sample(256, torch.Generator().manual_seed(2)),
        copy.sample(256, torch.Generator().manual_seed(2)),
    )
    for p, q in zip(x, y, strict=True):
        assert torch.equal(p, q)
    # the running episode goes on after a load
    copy.add(np.zeros(5), [0.0], 0.0, np.zeros(5), False, True)
    assert int(copy.episode_end[(copy.added - 1) % 23]) == copy.added - 1
    assert int(copy.episode_start[(copy.added - 1) % 23]) == full.current_start


# -- training -------------------------------------------------------------------------------------
def test_her_learns_a_sparse_goal_task_that_sac_alone_does_not_yet(tmp_path):
    """The same 2,500 steps and seed; with HER the success rate rises, without it stays lower."""
    runs = {}
    for her in (True, False):
        result = helmsman.train("sac", REACH, steps=2500, seed=0,
                                run_dir=str(tmp_path / f"her-{her}"), preset=None, her=her,
                                gamma=0.95, actor_lr=1e-3, critic_lr=1e-3, **TINY)
        runs[her] = read_metrics(result.run_dir)["eval/success_rate"]
    with_her, without = runs[True], runs[False]
    assert len(with_her) == 10 and all(0.0 <= v <= 1.0 for _, v in with_her)
    assert max(v for _, v in with_her[-3:]) >= 0.8
    assert np.mean([v for _, v in with_her[-3:]]) > np.mean([v for _, v in without[-3:]])


def test_a_run_with_her_resumes_exactly(tmp_path):
    spec = ALGORITHMS["sac"]

    def cfg(run_dir):
        return spec.make_config(
            REACH, None, run_dir=str(run_dir), steps=500, her=True, her_k=2, norm_obs=True, **TINY
        )

    a, b = tmp_path / "a", tmp_path / "b"
    spec.train(cfg(a))
    first = spec.train(cfg(b), stop_at=333)  # mid-episode, between log rows
    assert first.interrupted
    assert load_checkpoint(RunDir(b).last)["buffer"]["added"] == 333
    spec.train(spec.config_from_run(b), resume=True)
    ma, mb = (read_metrics(p) for p in (a, b))
    ma, mb = ({k: v for k, v in m.items() if not k.startswith("time/")} for m in (ma, mb))
    assert ma == mb and "eval/success_rate" in ma
    la, lb = load_checkpoint(RunDir(a).last), load_checkpoint(RunDir(b).last)
    for key, value in la["agent"].items():
        assert torch.equal(value, lb["agent"][key]), key
    stored = json.loads(RunDir(b).config.read_text())["config"]
    assert stored["her"] is True and stored["her_k"] == 2 and stored["her_strategy"] == "future"
    assert stored["norm_obs"] is True


def test_normalized_observations_travel_with_the_policy(tmp_path):
    """--norm-obs: the statistics count every observation collected (resets included), the loaded
    policy applies them to raw observations, and the export carries them."""
    result = helmsman.train("td3", "Pendulum-v1", steps=300, seed=0, run_dir=str(tmp_path / "n"),
                            preset=None, norm_obs=True, **TINY)
    run = helmsman.load(result.run_dir, "last")
    norm = run.policy.obs_norm
    # steps + resets (200-step episodes)
    assert math.isclose(float(norm.count), 300 + 300 // 200 + 1, rel_tol=1e-6)
    assert 0.0 < float(norm.var.min()) and float(norm.mean.abs().max()) > 0.0
    obs = np.array([[0.3, -0.9, 4.0]], np.float32)
    with torch.no_grad():
        z = (
            (torch.as_tensor(obs, dtype=torch.float64) - norm.mean) / torch.sqrt(norm.var + 1e-8)
        ).float()
        expected = run.policy.to_env(run.policy(z)).numpy()
    np.testing.assert_allclose(run.act(obs), expected, rtol=1e-6, atol=1e-6)
    from helmsman.tools.export import export_policy

    exported = export_policy(result.run_dir, "torchscript", tmp_path / "p.pt", "last")
    assert exported.ok and exported.max_abs_diff <= 1e-5
    with pytest.raises(HelmsmanError, match="dqn-grid does not normalize observations"):
        helmsman.train("dqn-grid", "Pendulum-v1", steps=50, run_dir=str(tmp_path / "d"),
                       preset=None, norm_obs=True, **TINY)


def test_her_on_an_env_without_goals_is_one_sentence(tmp_path):
    proc = run_cli("train", "sac", "--env", "Pendulum-v1", "--her", "--steps", "200", "--run-dir",
                   str(tmp_path / "p"), "--no-progress", cwd=tmp_path)
    assert_clean_error(proc, "--her needs a goal-conditioned env", "drop --her")
    assert [
        line for line in proc.stderr.splitlines() if line.startswith("error:")
    ] == proc.stderr.splitlines()[-1:]
    with pytest.raises(HelmsmanError, match="her_strategy must be one of future, final, episode"):
        ALGORITHMS["td3"].make_config(REACH, None, her=True, her_strategy="later")


def test_evaluate_reports_the_success_rate_of_a_goal_env(tmp_path, capsys):
    result = helmsman.train(
        "td3", REACH, steps=300, seed=1, run_dir=str(tmp_path / "t"), preset=None, her=True, **TINY
    )
    run = helmsman.load(result.run_dir)
    evaluation = run.evaluate(episodes=4, seed=0)
    assert 0.0 <= evaluation["success_rate"] <= 1.0 and math.isclose(
        evaluation["success_rate"] * 4, round(evaluation["success_rate"] * 4)
    )
    assert run.act(np.zeros(6, np.float32)).shape == (2,)
    capsys.readouterr()
    assert main(["evaluate", str(result.run_dir), "--episodes", "4", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["success_rate"] == evaluation["success_rate"]


@pytest.mark.slow
def test_sac_with_her_reaches_on_fetch_reach(tmp_path):
    pytest.importorskip("gymnasium_robotics")
    result = helmsman.train("sac", "FetchReach-v4", steps=4000, seed=0,
                            run_dir=str(tmp_path / "fetch"), eval_every=2000, eval_episodes=10,
                            progress=False, tensorboard=False, threads=1)
    config = json.loads(RunDir(result.run_dir).config.read_text())
    assert config["origin"]["preset"] == "fetch" and config["config"]["her"] is True
    success = read_metrics(result.run_dir)["eval/success_rate"]
    assert success[-1][1] >= 0.9, success


# -- issue 42, item 6: a resume that starts fresh episodes closes the cut one -------------------
class MarkedEpisodes(gym.Env):
    """A goal env whose achieved goal is ``(m, t / 20)``: ``m`` drawn at each reset marks the
    episode, so a relabelled goal names the episode it came from; the desired goal is (5, 5)."""

    def __init__(self) -> None:
        box = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict(
            {"observation": box, "achieved_goal": box, "desired_goal": box}
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.marker, self.t = 0.0, 0

    def compute_reward(self, achieved_goal, desired_goal, info):
        distance = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(distance > 0.01).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.marker, self.t = float(self.np_random.uniform(-1.0, 1.0)), 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), -1.0, False, False, {}

    def _obs(self) -> dict[str, np.ndarray]:
        goal = np.array([self.marker, self.t / 20], np.float32)
        return {"observation": goal, "achieved_goal": goal.copy(),
                "desired_goal": np.full(2, 5.0, np.float32)}


MARKED = "HelmsmanTestMarkedEpisodes-v0"
gym.register(MARKED, entry_point=MarkedEpisodes, max_episode_steps=20)


@pytest.mark.parametrize("strategy", HerReplayBuffer.STRATEGIES)
def test_a_resume_with_fresh_episodes_closes_the_cut_episode(tmp_path, strategy):
    spec = ALGORITHMS["sac"]
    cfg = spec.make_config(MARKED, None, run_dir=str(tmp_path), steps=300, her=True, her_k=4,
                           her_strategy=strategy, buffer_size=1000, **{**TINY, "eval_every": 300})
    assert spec.train(cfg, stop_at=130).interrupted  # mid-episode: 120..129 are cut
    spec.train(spec.config_from_run(tmp_path), resume=True, env_snapshot=False)
    saved = load_checkpoint(RunDir(tmp_path).last)["buffer"]
    env = FlatDictObservation(MarkedEpisodes())
    layout = env.layout
    her = HerSpec(layout["achieved_goal"], layout["desired_goal"], env.compute_reward, 4, strategy)
    buf = HerReplayBuffer(1000, 6, 1, her)
    buf.load_state_dict(saved)
    assert buf.added == 300
    assert (buf.episode_end[120:130] == 129).all() and (buf.episode_start[130:150] == 130).all()
    batch = buf.sample(20_000, torch.Generator().manual_seed(0))
    achieved, desired = batch.obs[:, layout["achieved_goal"]], batch.obs[:, layout["desired_goal"]]
    relabelled = (desired != 5.0).any(1)
    assert relabelled.float().mean() > 0.7
    # every relabelled goal names the transition's own episode
    assert torch.equal(desired[relabelled, 0], achieved[relabelled, 0])
    cut_marker = buf.obs[125, layout["achieved_goal"]][0]
    assert (achieved[relabelled, 0] == cut_marker).any()  # the cut episode's are drawn too
