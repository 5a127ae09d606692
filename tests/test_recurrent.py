"""Recurrent PPO (``--recurrent lstm|gru``) and ``--obs-mask``: the memory's resets, the update's
sequences, gradient through time, the stateful policy, resume, export and the refusals."""

from __future__ import annotations

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import assert_same_run

import helmsman
from helmsman.algos import ALGORITHMS, ppo
from helmsman.core.recurrent import Memory, RecurrentPolicy, Sequences, sequence_rollout
from helmsman.errors import HelmsmanError
from helmsman.training import onpolicy
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.envs import EnvRef
from helmsman.training.recurrent import make_policy
from helmsman.training.runs import RunDir

SPEC = ALGORITHMS["ppo"]
SMALL = dict(num_envs=2, n_steps=32, batch_size=32, seq_len=8, recurrent_hidden=8,
             hidden=(16,), eval_every=128, eval_episodes=1, log_every=64, progress=False,
             tensorboard=False, steps=256, threads=1)


def small(run_dir, **over):
    return SPEC.make_config("Pendulum-v1", None, run_dir=str(run_dir),
                            **{**SMALL, "recurrent": "lstm", **over})


# -- the memory ---------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["lstm", "gru"])
def test_the_state_is_zeroed_at_an_episode_start_and_nothing_before_it_reaches_after(kind):
    torch.manual_seed(0)
    memory = Memory(kind, 3, 5)
    x = torch.randn(10, 4, 3, requires_grad=True)
    start = torch.zeros(10, 4)
    start[6, 1] = 1.0  # env 1 starts an episode at step 6
    features, _ = memory.unroll(x, torch.randn(4, memory.state_size), start)
    alone, _ = memory.unroll(x[6:, 1:2], memory.initial(1), torch.zeros(4, 1))
    torch.testing.assert_close(features[6:, 1:2], alone, rtol=0, atol=1e-6)
    features[6:, 1].sum().backward()
    assert x.grad is not None
    assert x.grad[:6, 1].abs().max() == 0  # the gradient through time stops at the start
    assert x.grad[6:, 1].abs().max() > 0
    assert x.grad[:, [0, 2, 3]].abs().max() == 0


def test_an_lstm_state_is_h_and_c_concatenated_and_a_gru_state_is_h():
    lstm, gru = Memory("lstm", 2, 6), Memory("gru", 2, 6)
    assert (lstm.state_size, gru.state_size) == (12, 6)
    h, state = lstm.step(torch.ones(1, 2), lstm.initial(1))
    torch.testing.assert_close(state[:, :6], h)
    _, state_g = gru.step(torch.ones(1, 2), gru.initial(1))
    assert state_g.shape == (1, 6)


def test_gradient_through_time_learns_what_only_the_first_step_showed():
    """A value shown at the first step only, asked for at the last of 6: the memory learns it
    (the gradient reaches back through the state), a model of the current input cannot."""
    torch.manual_seed(0)
    memory, head = Memory("gru", 2, 16), torch.nn.Linear(16, 1)
    mlp = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    opt = torch.optim.Adam([*memory.parameters(), *head.parameters()], lr=1e-2)
    opt_mlp = torch.optim.Adam(mlp.parameters(), lr=1e-2)
    start = torch.zeros(6, 64)
    for _ in range(300):
        target = torch.randn(64)
        x = torch.zeros(6, 64, 2)
        x[0, :, 0], x[:, :, 1] = target, 1.0  # the cue, then only a constant
        features, _ = memory.unroll(x, memory.initial(64), start)
        loss = (head(features[-1]).squeeze(-1) - target).square().mean()
        loss_mlp = (mlp(x[-1]).squeeze(-1) - target).square().mean()
        for o, lo in ((opt, loss), (opt_mlp, loss_mlp)):
            o.zero_grad()
            lo.backward()
            o.step()
    assert float(loss.detach()) < 0.1 < 0.5 < float(loss_mlp.detach())


# -- the update's sequences ----------------------------------------------------------------------
def rows_of(t: int, n: int) -> dict[str, torch.Tensor]:
    step = torch.arange(t * n, dtype=torch.float32).reshape(t, n)  # the row's own number
    rows = {name: step.clone() for name in ("log_prob", "value", "advantage", "returns",
                                            "episode_start")}
    rows.update(obs=step.unsqueeze(-1), sample=step.unsqueeze(-1), next_obs=step.unsqueeze(-1))
    return rows


def test_sequences_are_one_envs_consecutive_steps_with_their_stored_states():
    rows = rows_of(20, 3)  # 2 sequences of 8 and a tail of 4 per env
    states = {k: torch.full((3, 2), float(k)) for k in range(3)}
    rollout = sequence_rollout(rows, lambda k: {"actor_state": states[k] + 10 * torch.arange(
        3.0).unsqueeze(-1), "critic_state": states[k]}, 8)
    assert rollout.full is not None and rollout.tail is not None
    assert (rollout.full.count, rollout.full.length, rollout.tail.length) == (6, 8, 4)
    full = rollout.full.obs.reshape(6, 8)
    # sequence k * 3 + env: rows k * 8 ... k * 8 + 7 of that env
    for s in range(6):
        k, env = divmod(s, 3)
        assert full[s].tolist() == [float((k * 8 + i) * 3 + env) for i in range(8)]
        assert rollout.full.actor_state[s].tolist() == [k + 10.0 * env] * 2
    assert sorted(rollout.obs.flatten().tolist()) == [float(i) for i in range(60)]
    batches = rollout.minibatches(16)  # 2 sequences each, then the tail's 3
    assert [b.count for b in batches] == [2, 2, 2, 3]
    seen = torch.cat([b.obs.flatten() for b in batches])
    assert sorted(seen.tolist()) == [float(i) for i in range(60)]
    for b in batches:  # each minibatch's rows are whole sequences, its states theirs
        for s in range(b.count):
            seq = b.obs.reshape(b.count, b.length)[s]
            assert (seq.diff() == 3).all()
            assert int(b.critic_state[s, 0]) == int(seq[0]) // 3 // 8


def test_a_minibatch_of_sequences_resets_at_the_episode_starts_inside_it():
    torch.manual_seed(1)
    memory = Memory("lstm", 1, 4)
    obs = torch.randn(2 * 6, 1)
    start = torch.zeros(12)
    start[3] = 1.0  # the first sequence's 4th step starts an episode
    mb = Sequences(6, obs, *[torch.zeros(12)] * 5, obs, start,
                   torch.randn(2, 8), torch.randn(2, 8))
    features = mb.features(memory, mb.actor_state)
    alone, _ = memory.unroll(obs[3:6].unsqueeze(1), memory.initial(1), torch.zeros(3, 1))
    torch.testing.assert_close(features[3:6], alone[:, 0], rtol=0, atol=1e-6)


# -- the policy ---------------------------------------------------------------------------------
def recurrent_policy(kind="lstm", **over) -> RecurrentPolicy:
    cfg = ppo.PPOConfig(recurrent=kind, recurrent_hidden=8, hidden=(16,), **over)
    torch.manual_seed(0)
    return make_policy(2, 1, np.array([-2.0]), np.array([2.0]), cfg)


@pytest.mark.parametrize("dist", ["gaussian", "beta"])
def test_act_carries_the_state_across_calls_and_reset_starts_afresh(dist):
    policy = recurrent_policy(dist=dist)
    obs = np.array([0.5, -0.3], np.float32)
    first = policy.act(obs)
    second = policy.act(obs)
    assert not np.array_equal(first, second)  # the state moved
    policy.reset()
    np.testing.assert_array_equal(policy.act(obs), first)
    # a batch carries one state per row, each row as the single-observation calls
    policy.reset()
    batch = np.stack([obs, obs])
    np.testing.assert_allclose(policy.act(batch), np.stack([first, first]), atol=1e-6)
    np.testing.assert_allclose(policy.act(batch), np.stack([second, second]), atol=1e-6)
    assert (np.abs(policy.act(batch)) <= 2.0).all()


def test_evaluate_resets_the_policy_at_every_episode(monkeypatch):
    policy = recurrent_policy()
    resets = []
    monkeypatch.setattr(policy, "reset", lambda: resets.append(1))
    env = EnvRef("Pendulum-v1", obs_mask=(2,)).make()
    from helmsman.training.evaluation import evaluate_policy

    evaluate_policy(policy, env, 3, seed=0)
    assert len(resets) == 3
    from helmsman.training.video import record_episode  # enjoy's and the videos' episodes

    record_episode(env, policy, seed=0, video=None)
    assert len(resets) == 4


def test_with_recurrent_off_ppo_builds_the_policy_of_before():
    cfg = ppo.PPOConfig(hidden=(16,))
    low, high = np.array([-1.0]), np.array([1.0])
    torch.manual_seed(0)
    new = make_policy(3, 1, low, high, cfg)
    torch.manual_seed(0)
    old = onpolicy.make_actor(3, 1, low, high, cfg)
    assert type(new) is type(old)
    assert new.state_dict().keys() == old.state_dict().keys()
    for k, v in old.state_dict().items():
        assert torch.equal(v, new.state_dict()[k])


# -- training -----------------------------------------------------------------------------------
def test_the_first_minibatch_scores_the_stored_samples_as_collected(monkeypatch, tmp_path):
    seen = []

    def checking(agent, opt, rollout, cfg, remaining):
        mb = rollout.minibatches(cfg.batch_size)[0]
        with torch.no_grad():
            log_prob = agent.actor.log_prob(agent.policy_dist(mb), mb.sample)
            value = agent.batch_value(mb)
        seen.append(float(mb.episode_start.sum()))
        torch.testing.assert_close(log_prob, mb.log_prob, rtol=0, atol=1e-5)
        torch.testing.assert_close(value, mb.value, rtol=0, atol=1e-5)
        return update(agent, opt, rollout, cfg, remaining)

    update = ppo.update
    monkeypatch.setattr(ppo, "update", checking)
    # 200-step episodes, rollouts of 96 rows: episode starts fall inside sequences
    SPEC.train(small(tmp_path / "run", n_steps=96, steps=2 * 96 * 3, norm_obs=True))
    assert len(seen) == 3


@pytest.mark.parametrize("kind, cut", [("lstm", 100), ("gru", 150)])
def test_a_recurrent_run_cut_mid_rollout_resumes_bit_exactly(kind, cut, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    SPEC.train(small(a, recurrent=kind, obs_mask=(2,)))
    assert SPEC.train(small(b, recurrent=kind, obs_mask=(2,)), stop_at=cut).interrupted
    stored = json.loads(RunDir(b).config.read_text())["config"]
    assert (stored["recurrent"], stored["seq_len"], stored["obs_mask"]) == (kind, 8, [2])
    assert "recurrent" in load_checkpoint(RunDir(b).last)
    SPEC.train(SPEC.config_from_run(b), resume=True)
    assert_same_run(a, b)


def test_a_recurrent_run_resumes_into_fresh_episodes_with_zeroed_states(tmp_path):
    run_dir = tmp_path / "run"
    assert SPEC.train(small(run_dir), stop_at=100).interrupted
    saved = load_checkpoint(RunDir(run_dir).last)["recurrent"]
    assert saved["actor_state"].abs().max() > 0 and saved["start"].max() == 0
    result = SPEC.train(SPEC.config_from_run(run_dir), resume=True, env_snapshot=False)
    assert result.step == 256 and not result.interrupted


def test_a_masked_recurrent_run_loads_evaluates_and_exports_equal_to_torch(tmp_path):
    pytest.importorskip("onnxruntime")
    from helmsman.tools.export import export_policy

    run_dir = tmp_path / "run"
    SPEC.train(small(run_dir, obs_mask=(2,), norm_obs=True, steps=200))  # a partial rollout
    run = helmsman.load(run_dir, "last")
    assert isinstance(run.policy, RecurrentPolicy)
    assert run.evaluate(episodes=1)["mean_length"] == 200
    result = export_policy(run_dir, "onnx", tmp_path / "p.onnx", "last")
    assert result.ok and result.recurrent and result.max_abs_diff <= 1e-5
    assert_exported_steps_as_run(result, run, 16, steps=200)


def assert_exported_steps_as_run(result, run, state_size: int, steps: int = 120) -> None:
    """An exported recurrent policy's contract (inputs ``obs, h, episode_start``, outputs
    ``action, h_next``, ``h`` of ``state_size``), and the file stepped against ``Run.act`` to
    1e-5 over ``steps`` observations with an episode start halfway."""
    from helmsman.tools.export import load_exported

    contract = json.loads(result.sidecar.read_text())
    assert [i["name"] for i in contract["inputs"]] == ["obs", "h", "episode_start"]
    assert [o["name"] for o in contract["outputs"]] == ["action", "h_next"]
    assert contract["inputs"][1]["shape"] == ["batch", state_size]
    step = load_exported(result.path, "onnx", all_outputs=True)
    obs = np.random.default_rng(0).uniform(-1, 1, (steps, 2)).astype(np.float32)
    h, worst, starts = np.zeros((1, state_size), np.float32), 0.0, (0, steps // 2)
    for t in range(steps):
        if t in starts:
            run.policy.reset()
        start = np.array([[1.0 if t in starts else 0.0]], np.float32)
        action, h = step(obs[t : t + 1], h, start)
        worst = max(worst, float(np.abs(action[0] - run.act(obs[t])).max()))
    assert worst <= 1e-5


# -- refusals -----------------------------------------------------------------------------------
@pytest.mark.parametrize("over, words", [
    (dict(seq_len=0), "seq_len must be at least 1"),
    (dict(n_steps=36), "--n-steps must be a multiple of it"),
    (dict(batch_size=20), "--batch-size must be a multiple of --seq-len 8"),
    (dict(gsde=True), "--gsde does not work with --recurrent"),
    (dict(caps=True), "CAPS does not work with --recurrent"),
    (dict(recurrent_hidden=0), "recurrent_hidden must be at least 1"),
])
def test_settings_a_recurrent_run_cannot_take_are_refused_in_one_sentence(over, words, tmp_path):
    with pytest.raises(HelmsmanError, match=words) as err:
        small(tmp_path, **over)
    assert "\n" not in str(err.value) and str(err.value).endswith(".")


def test_recurrent_settings_on_another_algorithm_are_refused():
    with pytest.raises(HelmsmanError, match="TD3 has no recurrent policies; they train with ppo "
                                            "or sac"):
        helmsman.train("td3", "Pendulum-v1", steps=10, recurrent="lstm")
    proc = subprocess.run([sys.executable, "-m", "helmsman.tools.cli", "train", "td3", "--env",
                           "Pendulum-v1", "--steps", "10", "--recurrent", "lstm"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "--recurrent" in proc.stdout + proc.stderr


@pytest.mark.parametrize("mask, words", [
    ((3,), "names entries outside Pendulum-v1's observation of 3 entries"),
    ((0, 1, 2), "drops all 3 entries"),
])
def test_a_bad_obs_mask_is_refused_in_one_sentence(mask, words):
    with pytest.raises(HelmsmanError, match=words):
        EnvRef("Pendulum-v1", obs_mask=mask).make()


def test_obs_mask_drops_the_entries_and_keeps_the_rest_in_order():
    env = EnvRef("Pendulum-v1", obs_mask=(-1,)).make()
    full = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=3)
    ref, _ = full.reset(seed=3)
    np.testing.assert_array_equal(obs, ref[:2])
    assert env.observation_space.shape == (2,)
    np.testing.assert_array_equal(env.observation_space.high, full.observation_space.high[:2])


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_an_action_filter_goes_into_the_recurrent_graph(tmp_path, fmt):
    if fmt == "onnx":
        pytest.importorskip("onnxruntime")
    from helmsman.core.filters import ActionFilter
    from helmsman.tools.export import export_policy, load_exported

    SPEC.train(small(tmp_path / "run", steps=64))
    out = tmp_path / ("policy.onnx" if fmt == "onnx" else "policy.pt")
    result = export_policy(tmp_path / "run", fmt, out=out, action_filter="lowpass:0.3",
                           checkpoint="last", batch=8)
    assert result.ok and result.recurrent and result.action_filter == "lowpass:0.3"
    contract = json.loads(result.sidecar.read_text())
    assert [i["name"] for i in contract["inputs"]] == ["obs", "h", "prev_action",
                                                       "episode_start"]
    assert [o["name"] for o in contract["outputs"]] == ["action", "h_next", "raw_action"]
    # drive it by hand over two episodes, against the Python policy's step and ActionFilter
    run = helmsman.load(tmp_path / "run", "last")
    policy, graph = run.policy, load_exported(out, fmt, all_outputs=True)
    wrapper = ActionFilter(gym.make("Pendulum-v1"), "lowpass:0.3")
    rng = np.random.default_rng(5)
    size = policy.memory.state_size
    h, prev = np.zeros((1, size), np.float32), np.zeros((1, 1), np.float32)
    h_ref, bound = torch.zeros(1, size), 0
    for t in range(30):
        start = np.full((1, 1), float(t in (0, 15)), np.float32)
        obs = rng.normal(0, 1, (1, 3)).astype(np.float32)
        action, h, raw = (np.asarray(x) for x in graph(obs, h, prev, start))
        if start[0, 0]:
            wrapper.reset(seed=t)
        with torch.no_grad():
            raw_ref, h_ref = policy.step(torch.from_numpy(obs), h_ref, torch.from_numpy(start[0]))
        raw_ref = np.clip(raw_ref.numpy(), -2.0, 2.0)
        assert np.abs(raw - raw_ref).max() < 1e-5 and np.abs(h - h_ref.numpy()).max() < 1e-5
        assert np.abs(action[0] - wrapper.action(raw_ref[0])).max() < 1e-5
        bound += int(np.abs(action - raw).max() > 1e-6)
        prev = action
    assert bound > 0  # the filter moved the action
