"""Recurrent SAC (``--recurrent lstm|gru`` in the off-policy loop): the sequence replay, the
memory's states carried while acting and stored, the update's burn-in, resume, export and
refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import assert_same_run
from test_recurrent import assert_exported_steps_as_run

import helmsman
from helmsman.algos import ALGORITHMS
from helmsman.algos.sac import RecurrentSACAgent, recurrent_actor_objective, recurrent_critic_loss
from helmsman.core.recurrent import Memory, RecurrentPolicy
from helmsman.core.sequence_replay import SequenceReplayBuffer
from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.runs import RunDir

SPEC = ALGORITHMS["sac"]
SMALL = dict(num_envs=2, batch_size=32, seq_len=8, burn_in=4, recurrent_hidden=8, hidden=(16,),
             learning_starts=100, eval_every=300, eval_episodes=1, log_every=100, progress=False,
             tensorboard=False, steps=300, threads=1, compile=False)


def small(run_dir, **over):
    return SPEC.make_config("Pendulum-v1", None, run_dir=str(run_dir),
                            **{**SMALL, "recurrent": "gru", **over})


# -- the buffer ---------------------------------------------------------------------------------
def filled(capacity: int, n_envs: int, steps: int) -> SequenceReplayBuffer:
    """A buffer whose obs is (env, t) and state t, for ``steps`` steps of ``n_envs`` envs."""
    buffer = SequenceReplayBuffer(capacity, 2, 1, 1, seq_len=3, burn_in=2, num_envs=n_envs)
    for t in range(steps):
        for env in range(n_envs):
            buffer.add(np.array([env, t]), np.zeros(1), 0.0, np.array([env, t + 1]), False, False,
                       state=torch.tensor([float(t)]), start=float(t % 7 == 0))
    return buffer


@pytest.mark.parametrize("capacity, steps", [(60, 12), (60, 100), (61, 100)])
def test_a_sampled_run_is_one_envs_consecutive_steps_from_its_stored_state(capacity, steps):
    buffer = filled(capacity, 3, steps)
    assert buffer.capacity % 3 == 0
    batch = buffer.sample(3 * 50, torch.Generator().manual_seed(0))  # 50 runs of 2 + 3 steps
    obs = batch.obs.obs  # [T, B, 2]
    assert obs.shape == (5, 50, 2) and batch.action.shape == (5, 50, 1)
    env, t = obs[..., 0], obs[..., 1]
    assert (env == env[0]).all()  # one env per run
    assert (t[1:] - t[:-1] == 1).all()  # consecutive, never across the write head
    oldest = steps - buffer.capacity // 3
    assert t.min() >= max(0, oldest) and t.max() <= steps - 1
    assert torch.equal(batch.obs.state[:, 0], t[0])  # the state stored at each run's first step
    assert torch.equal(batch.obs.start, (t % 7 == 0).float())
    assert torch.equal(batch.next_obs[..., 1], t + 1)


def test_a_buffer_too_short_for_one_run_says_so_and_its_state_round_trips():
    with pytest.raises(ValueError, match="a run of 5 steps needs 13 transitions"):
        filled(30, 3, 4).sample(3)
    buffer, copy = filled(30, 3, 20), filled(30, 3, 1)
    copy.load_state_dict(buffer.state_dict())
    for name in SequenceReplayBuffer.FIELDS:
        assert torch.equal(getattr(copy, name), getattr(buffer, name)), name
    assert (copy.pos, copy.size) == (buffer.pos, buffer.size)


@pytest.mark.parametrize("kind", ["lstm", "gru"])
def test_trace_is_the_state_after_every_step_of_unroll(kind):
    torch.manual_seed(0)
    memory = Memory(kind, 3, 5)
    x, start = torch.randn(6, 4, 3), (torch.rand(6, 4) < 0.3).float()
    state = torch.randn(4, memory.state_size)
    states = memory.trace(x, state, start)
    features, last = memory.unroll(x, state, start)
    assert states.shape == (6, 4, memory.state_size)
    assert torch.equal(memory.features(states), features) and torch.equal(states[-1], last)


# -- acting and storing -------------------------------------------------------------------------
def test_the_stored_state_is_what_the_memory_held_before_it_read_the_step(tmp_path):
    """No update (learning starts after the run): re-reading each env's observations with the
    saved memory gives the stored states, zeroed at the episode start at step 200."""
    cfg = small(tmp_path / "r", steps=500, learning_starts=600, checkpoint_every=500)
    SPEC.train(cfg)
    ckpt = load_checkpoint(RunDir(tmp_path / "r").last)
    memory = Memory("gru", 3, 8)
    memory.load_state_dict({k.removeprefix("critic.memory."): v for k, v in ckpt["agent"].items()
                            if k.startswith("critic.memory.")})
    saved = ckpt["buffer"]
    for env in range(2):
        rows = slice(env, None, 2)  # the loop adds env 0, then env 1
        obs, start, state = saved["obs"][rows], saved["start"][rows], saved["state"][rows]
        assert torch.equal(start.nonzero().flatten(), torch.tensor([0, 200]))
        with torch.no_grad():
            after = memory.trace(obs.unsqueeze(1), torch.zeros(1, 8), start.unsqueeze(1))[:, 0]
        before = torch.cat([torch.zeros(1, 8), after[:-1]]) * (1 - start).unsqueeze(-1)
        torch.testing.assert_close(state, before, rtol=0, atol=1e-6)
        torch.testing.assert_close(ckpt["memory"]["state"][env], after[-1], rtol=0, atol=1e-6)


def test_the_actor_leaves_the_memory_to_the_critics():
    torch.manual_seed(0)
    cfg = small("unused")
    agent = RecurrentSACAgent(3, 1, np.array([-2.0]), np.array([2.0]), cfg)
    buffer = SequenceReplayBuffer(60, 3, 1, agent.critic.memory.state_size, 8, 4)
    for t in range(40):
        buffer.add(np.random.randn(3), np.random.uniform(-1, 1, 1), 1.0, np.random.randn(3),
                   False, False, state=torch.zeros(8), start=float(t == 0))
    batch = buffer.sample(32, torch.Generator().manual_seed(1))
    alpha = torch.tensor(0.2)
    memory = list(agent.critic.memory.parameters())
    recurrent_critic_loss(agent, batch, 0.99, alpha, 4).loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in memory)
    assert all(p.grad is None for p in agent.critic_target.parameters())
    agent.zero_grad(set_to_none=True)
    objective = recurrent_actor_objective(agent, batch.obs, alpha, 4)
    (alpha * objective.log_prob - objective.q_value(objective.action)).mean().backward()
    assert all(p.grad is None for p in memory)
    assert any(p.grad is not None for p in agent.actor.parameters())
    assert objective.action.shape == (4 * 8, 1)  # the runs' 8 steps past the burn-in


# -- runs ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind, cut", [("lstm", 160), ("gru", 230)])
def test_a_recurrent_sac_run_cut_mid_run_resumes_bit_exactly(kind, cut, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    SPEC.train(small(a, recurrent=kind))
    assert SPEC.train(small(b, recurrent=kind), stop_at=cut).interrupted
    stored = json.loads(RunDir(b).config.read_text())["config"]
    assert (stored["recurrent"], stored["seq_len"], stored["burn_in"]) == (kind, 8, 4)
    assert "memory" in load_checkpoint(RunDir(b).last)
    SPEC.train(SPEC.config_from_run(b), resume=True)
    assert_same_run(a, b)


def test_a_recurrent_sac_run_resumes_into_fresh_episodes_from_zero(tmp_path):
    run_dir = tmp_path / "run"
    assert SPEC.train(small(run_dir), stop_at=150).interrupted
    saved = load_checkpoint(RunDir(run_dir).last)["memory"]
    assert saved["state"].abs().max() > 0 and saved["start"].max() == 0
    result = SPEC.train(SPEC.config_from_run(run_dir), resume=True, env_snapshot=False)
    assert result.step == 300 and not result.interrupted
    starts = load_checkpoint(RunDir(run_dir).last)["buffer"]["start"]
    assert starts[150:152].tolist() == [1.0, 1.0]  # both envs' first steps after the resume


def test_a_masked_recurrent_sac_run_loads_evaluates_and_exports_equal_to_torch(tmp_path):
    pytest.importorskip("onnxruntime")
    from helmsman.tools.export import export_policy

    run_dir = tmp_path / "run"
    SPEC.train(small(run_dir, obs_mask=(2,), recurrent="lstm"))
    run = helmsman.load(run_dir, "last")
    assert isinstance(run.policy, RecurrentPolicy)
    assert run.evaluate(episodes=1)["mean_length"] == 200
    result = export_policy(run_dir, "onnx", tmp_path / "p.onnx", "last")
    assert result.ok and result.recurrent and result.max_abs_diff <= 1e-5
    assert_exported_steps_as_run(result, run, 16)


# -- refusals -----------------------------------------------------------------------------------
@pytest.mark.parametrize("over, words", [
    (dict(batch_size=20), "--batch-size must be a multiple of it, not 20"),
    (dict(learning_starts=10), "--learning-starts must be at least 24"),
    (dict(n_step=3), "SAC --recurrent does not take --n-step yet"),
    (dict(pixels="on"), "SAC --recurrent does not take --pixels or image keys yet"),
    (dict(her=True, num_envs=1), "SAC --recurrent does not take --her yet"),
    (dict(norm_obs=True), "SAC --recurrent does not take --norm-obs yet"),
    (dict(dist="beta"), "SAC --recurrent does not take --dist beta yet"),
    (dict(compile=True), "SAC --recurrent does not take --compile yet"),
    (dict(burn_in=-1), "burn_in must be 0 or more"),
])
def test_settings_recurrent_sac_cannot_take_are_refused_in_one_sentence(over, words, tmp_path):
    with pytest.raises(HelmsmanError, match=words) as err:
        small(tmp_path, **over)
    assert "\n" not in str(err.value) and str(err.value).endswith(".")
