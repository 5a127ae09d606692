"""TD3, DDPG, CrossQ, TQC, PPO, TRPO, A2C and REINFORCE from pixels. The off-policy critics'
image encoder is shared with the actor (read detached); TD3's target actor reads the target
critic's encoder, which moves once per Polyak step; the on-policy policy and value network have an
encoder each. Resume and export as for SAC."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import SMALL, assert_same_run

import helmsman
from helmsman.algos import ALGORITHMS
from helmsman.core.buffers import Batch
from helmsman.core.optim import own_parameters
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.runs import RunDir

PIXELS = dict(pixels="on", pixels_size=32, frame_stack=2, action_repeat=2, augment="shift",
              learning_starts=100, batch_size=32, eval_every=150, steps=300, threads=1,
              buffer_size=1_000)
OBS_DIM = 32 * 32 * 6


def config(run_dir, name="td3", **overrides):
    return ALGORITHMS[name].make_config("Pendulum-v1", None, run_dir=str(run_dir),
                                        **{**SMALL, **PIXELS, **overrides})


def assert_the_export_takes_raw_frames(run_dir, tmp_path, seed: int) -> None:
    """The ONNX export of ``run_dir``'s policy equals torch to 1e-5 on 1,000 raw frames, and
    ``Run.act`` takes one frame as the camera gives it."""
    pytest.importorskip("onnxruntime")
    from helmsman.tools.export import export_policy, load_exported

    out = tmp_path / "policy.onnx"
    export_policy(run_dir, "onnx", out=out)
    frames = np.random.default_rng(seed).integers(0, 256, (1_000, OBS_DIM), dtype=np.uint8)
    exported = np.asarray(load_exported(out, "onnx")(frames.astype(np.float32)))
    run = helmsman.load(run_dir)
    with torch.no_grad():
        expected = run.policy.deterministic_action(torch.as_tensor(frames)).numpy()
    assert exported.shape == (1_000, 1)
    assert np.abs(exported - expected).max() < 1e-5
    assert run.act(frames[0].reshape(32, 32, 6)).shape == (1,)


def test_the_encoders_are_shared_and_the_target_encoder_moves_once_per_polyak_step():
    cfg = config("unused", hidden=(16, 16), tau=0.5)
    torch.manual_seed(0)
    algo = ALGORITHMS["td3"].build(cfg, OBS_DIM, 1, np.array([-2.0]), np.array([2.0]),
                                   torch.device("cpu"))
    agent = algo.agent
    assert agent.actor.net.encoder.inner is agent.critic.encoder
    assert agent.actor_target.net.encoder.inner is agent.critic_target.encoder
    held = {id(p) for g in algo.optimizers["actor"].param_groups for p in g["params"]}
    assert not held & {id(p) for p in agent.critic.encoder.parameters()}
    before = [p.clone() for p in agent.critic_target.encoder.parameters()]
    own = own_parameters(agent.actor_target, agent.critic_target)  # the actor's MLP
    head_before = [p.clone() for p in own]
    obs = torch.randint(0, 256, (8, OBS_DIM), dtype=torch.uint8)
    batch = Batch(obs, torch.rand(8, 1) * 2 - 1, torch.randn(8), obs.flip(0), torch.zeros(8),
                  torch.zeros(8))
    algo.update(batch, 0)  # policy_delay 2: index 0 steps the actor and the targets too
    for old, target, online in zip(before, agent.critic_target.encoder.parameters(),
                                   agent.critic.encoder.parameters(), strict=True):
        assert torch.allclose(target, old + 0.5 * (online - old))  # one step, not two
    for old, target, online in zip(head_before, own,
                                   own_parameters(agent.actor, agent.critic), strict=True):
        assert torch.allclose(target, old + 0.5 * (online - old))


@pytest.fixture(scope="module")
def td3_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("td3-pixels")
    a, b = base / "a", base / "b"
    spec = ALGORITHMS["td3"]
    spec.train(config(a))
    spec.train(config(b), stop_at=150)
    spec.train(spec.config_from_run(b), resume=True)
    return a, b


def test_pixel_td3_resumes_bit_exactly(td3_runs):
    assert_same_run(*td3_runs)


def test_a_pixel_td3_policy_exports_to_onnx_equal_to_torch_on_1000_frames(td3_runs, tmp_path):
    assert_the_export_takes_raw_frames(td3_runs[0], tmp_path, seed=1)


def test_ddpg_trains_from_pixels_too(tmp_path):
    ALGORITHMS["ddpg"].train(config(tmp_path / "d", "ddpg", steps=120, eval_every=120))
    run = helmsman.load(tmp_path / "d")
    assert run.act(np.zeros((32, 32, 6), np.uint8)).shape == (1,)


@pytest.fixture(scope="module")
def ppo_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("ppo-pixels")
    spec = ALGORITHMS["ppo"]

    def cfg(d):
        return spec.make_config("Pendulum-v1", None, run_dir=str(d), pixels="on", pixels_size=32,
                                frame_stack=2, steps=256, n_steps=128, batch_size=64, n_epochs=2,
                                hidden=(16, 16), eval_every=256, eval_episodes=1, threads=1,
                                progress=False, tensorboard=False)

    a, b = base / "a", base / "b"
    spec.train(cfg(a))
    spec.train(cfg(b), stop_at=200)  # mid-rollout
    spec.train(spec.config_from_run(b), resume=True)
    return a, b


def test_pixel_ppo_has_an_encoder_per_network_and_resumes_bit_exactly(ppo_runs):
    from helmsman.core.nets import DrQEncoder

    a, b = ppo_runs
    agent = ALGORITHMS["ppo"].build(ALGORITHMS["ppo"].config_from_run(a), OBS_DIM, 1,
                                    np.array([-2.0]), np.array([2.0]), torch.device("cpu")).agent
    encoders = [m for m in agent.modules() if isinstance(m, DrQEncoder)]
    assert len(encoders) == 2 and encoders[0] is not encoders[1]  # the policy's, the value's
    assert_same_run(a, b)


def test_a_pixel_rollout_stores_its_frames_as_uint8(tmp_path):
    spec = ALGORITHMS["ppo"]
    cfg = spec.make_config("Pendulum-v1", None, run_dir=str(tmp_path / "p"), pixels="on",
                           pixels_size=32, frame_stack=2, steps=100, n_steps=128, hidden=(16, 16),
                           threads=1, progress=False, tensorboard=False)
    spec.train(cfg, stop_at=60)  # checkpointed mid-rollout
    rollout = load_checkpoint(RunDir(tmp_path / "p").last)["buffer"]
    assert rollout["pos"] == 60
    for key in ("obs", "next_obs"):
        assert rollout[key].dtype == torch.uint8 and rollout[key].shape == (60, 1, OBS_DIM)
    assert rollout["obs"].float().max() > 0 and rollout["sample"].dtype == torch.float32


def test_a_pixel_ppo_policy_exports_and_acts_on_raw_frames(ppo_runs, tmp_path):
    assert_the_export_takes_raw_frames(ppo_runs[0], tmp_path, seed=2)


# -- the rest of the algorithms -------------------------------------------------------------------
OFF_POLICY = {"crossq": dict(critic_hidden=(16, 16)),
              "tqc": dict(critic_hidden=(16, 16), n_quantiles=5)}
ON_POLICY = {"a2c": dict(n_steps=16), "trpo": dict(n_steps=64, batch_size=32, cg_iters=3),
             "reinforce": dict(n_steps=64, batch_size=32)}


@pytest.mark.parametrize("name", sorted(OFF_POLICY))
def test_crossq_and_tqc_share_the_critic_encoder_which_only_the_critic_loss_trains(name):
    cfg = config("unused", name, hidden=(16, 16), **OFF_POLICY[name])
    torch.manual_seed(0)
    algo = ALGORITHMS[name].build(cfg, OBS_DIM, 1, np.array([-2.0]), np.array([2.0]),
                                  torch.device("cpu"))
    agent, encoder = algo.agent, algo.agent.critic.encoder
    assert agent.actor.trunk.encoder.inner is encoder
    held = {id(p) for g in algo.optimizers["actor"].param_groups for p in g["params"]}
    assert not held & {id(p) for p in encoder.parameters()}
    assert held  # the actor's own layers
    obs = torch.randint(0, 256, (8, OBS_DIM), dtype=torch.uint8)
    batch = Batch(obs, torch.rand(8, 1) * 2 - 1, torch.randn(8), obs.flip(0), torch.zeros(8),
                  torch.zeros(8))
    before = [p.clone() for p in encoder.parameters()]
    actor_before = [p.clone() for p in own_parameters(agent.actor, agent.critic)]
    algo.update(batch, 0)
    assert any(not torch.equal(a, b) for a, b in zip(before, encoder.parameters(), strict=True))
    assert any(not torch.equal(a, b)
               for a, b in zip(actor_before, own_parameters(agent.actor, agent.critic),
                               strict=True))
    # the actor's objective alone leaves the encoder without a gradient
    agent.zero_grad(set_to_none=True)
    module = __import__(f"helmsman.algos.{name}", fromlist=["actor_objective"])
    objective = module.actor_objective(agent, obs, torch.tensor(0.1))
    (0.1 * objective.log_prob - objective.q_value(objective.action)).mean().backward()
    assert all(p.grad is None for p in encoder.parameters())


def on_policy_config(run_dir, name):
    return ALGORITHMS[name].make_config(
        "Pendulum-v1", None, run_dir=str(run_dir), pixels="on", pixels_size=32, frame_stack=2,
        steps=128, hidden=(16, 16), eval_every=128, eval_episodes=1, threads=1, progress=False,
        tensorboard=False, **ON_POLICY[name])


@pytest.mark.parametrize("name", sorted(OFF_POLICY) + sorted(ON_POLICY))
def test_every_other_algorithm_trains_from_pixels_resumes_bit_exactly_and_exports(name,
                                                                                 tmp_path):
    spec = ALGORITHMS[name]
    a, b = tmp_path / "a", tmp_path / "b"
    if name in OFF_POLICY:
        make = lambda d: config(d, name, steps=140, eval_every=140, **OFF_POLICY[name])  # noqa: E731
        cut = 120
    else:
        make = lambda d: on_policy_config(d, name)  # noqa: E731
        cut = 100  # mid-rollout
    spec.train(make(a))
    spec.train(make(b), stop_at=cut)
    spec.train(spec.config_from_run(b), resume=True)
    assert_same_run(a, b)
    assert_the_export_takes_raw_frames(a, tmp_path, seed=3)


@pytest.mark.parametrize("name", ["sac", "tqc", "crossq", "td3"])
def test_the_actor_objective_encodes_its_frames_once_with_the_same_numbers(name):
    from helmsman.training.update import q_actor_loss

    extra = OFF_POLICY.get(name, {})
    cfg = config("unused", name, hidden=(16, 16), **extra)
    torch.manual_seed(0)
    algo = ALGORITHMS[name].build(cfg, OBS_DIM, 1, np.array([-2.0]), np.array([2.0]),
                                  torch.device("cpu"))
    agent = algo.agent
    module = __import__(f"helmsman.algos.{name}", fromlist=["actor_objective"])
    obs = torch.randint(0, 256, (8, OBS_DIM), dtype=torch.uint8)
    calls = []
    hook = agent.critic.encoder.register_forward_hook(lambda *_: calls.append(1))

    def loss_and_grads(objective):
        agent.zero_grad(set_to_none=True)
        torch.manual_seed(1)  # the same reparameterization noise
        loss = q_actor_loss(objective()).loss
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in agent.actor.parameters()
                               if p.grad is not None]

    args = (agent, obs) if name == "td3" else (agent, obs, torch.tensor(0.1))
    once, once_grads = loss_and_grads(lambda: module.actor_objective(*args))
    assert len(calls) == 1  # the actor and the critic read one pass of the shared encoder
    hook.remove()
    # the two passes it replaces: the actor's own (detached) and the critic's (detached)
    if name == "td3":
        def twice():
            action = agent.actor(obs)
            return module.QObjective(action, lambda a: agent.critic(obs, a, detach=True,
                                                                    members=1)[0], None)
    else:
        def twice():
            crit = agent.critic
            reduce = ((lambda q: q.mean(dim=(0, 2))) if name == "tqc"
                      else (lambda q: q.min(0).values))
            return module.maxent.actor_objective(
                agent.actor, obs, torch.tensor(0.1),
                lambda a: reduce(crit(obs, a, detach=True)))
    again, again_grads = loss_and_grads(twice)
    assert torch.equal(once, again)
    assert len(once_grads) == len(again_grads) > 0
    for a, b in zip(once_grads, again_grads, strict=True):
        assert torch.equal(a, b)


def test_n_step_returns_over_frames_equal_the_flat_buffers():
    from helmsman.core.frames import NStepFrameReplayBuffer
    from helmsman.core.nstep import NStepReplayBuffer

    shape, n_envs = (8, 8, 6), 2  # 2 stacked RGB frames, two envs added in turn
    frames = NStepFrameReplayBuffer(40, shape, 1, 3, 0.9, n_envs)
    flat = NStepReplayBuffer(40, 8 * 8 * 6, 1, 3, 0.9, n_envs)
    rng = np.random.default_rng(0)

    def frame():
        return rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)

    stacks = [[frame()] * 2 for _ in range(n_envs)]
    for t in range(70):  # the ring wraps; episodes of 9 and 13 steps end inside
        for e in range(n_envs):
            obs = np.concatenate(stacks[e], -1).reshape(-1)
            stacks[e] = stacks[e][1:] + [frame()]
            nxt = np.concatenate(stacks[e], -1).reshape(-1)
            end = (t + 1) % (9 + 4 * e) == 0
            action, reward = rng.uniform(-1, 1, 1), float(rng.normal())
            for buffer in (frames, flat):
                buffer.add(obs, action, reward, nxt, end and e == 0, end and e == 1)
            if end:
                stacks[e] = [frame()] * 2
    a, b = (buf.sample(300, torch.Generator().manual_seed(4)) for buf in (frames, flat))
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x.float(), y.float())
    assert (a.discount < 0.9 ** 2).any()  # some returns ran three steps


def test_pixel_ddpg_with_n_step_returns_resumes_bit_exactly(tmp_path):
    spec = ALGORITHMS["ddpg"]
    a, b = tmp_path / "a", tmp_path / "b"
    make = lambda d: config(d, "ddpg", steps=140, eval_every=140, n_step=3)  # noqa: E731
    spec.train(make(a))
    spec.train(make(b), stop_at=120)
    spec.train(spec.config_from_run(b), resume=True)
    assert_same_run(a, b)
    assert load_checkpoint(RunDir(a).last)["buffer"]["frames"].dtype == torch.uint8


@pytest.mark.parametrize("kind", ["gru", "lstm"])
def test_recurrent_ppo_from_pixels_remembers_encoded_frames_resumes_and_exports(kind, tmp_path):
    """--recurrent with --pixels: each memory reads its own image encoder's features (the layers
    after it read the memory's features, not frames); the run resumes bit-exactly mid-rollout and
    its export, checked over 200-step sequences of frames, equals torch."""
    from helmsman.core.nets import DrQEncoder
    from helmsman.core.recurrent import Memory

    spec = ALGORITHMS["ppo"]

    def cfg(d):
        return spec.make_config("Pendulum-v1", None, run_dir=str(d), pixels="on", pixels_size=32,
                                frame_stack=2, recurrent=kind, recurrent_hidden=8, seq_len=8,
                                steps=128, n_steps=64, batch_size=32, n_epochs=2, hidden=(16,),
                                eval_every=128, eval_episodes=1, threads=1, progress=False,
                                tensorboard=False)

    a, b = tmp_path / "a", tmp_path / "b"
    spec.train(cfg(a))
    spec.train(cfg(b), stop_at=100)
    spec.train(spec.config_from_run(b), resume=True)
    assert_same_run(a, b)
    agent = spec.build(spec.config_from_run(a), OBS_DIM, 1, np.array([-2.0]), np.array([2.0]),
                       torch.device("cpu")).agent
    memories = [m for m in agent.modules() if isinstance(m, Memory)]
    assert len(memories) == 2 and all(isinstance(m.encoder, DrQEncoder) for m in memories)
    assert memories[0].encoder is not memories[1].encoder
    assert sum(isinstance(m, DrQEncoder) for m in agent.modules()) == 2  # none after a memory
    pytest.importorskip("onnxruntime")
    from helmsman.tools.export import SEQUENCE_STEPS, export_policy

    result = export_policy(a, "onnx", out=tmp_path / "policy.onnx")
    assert result.batch * SEQUENCE_STEPS == 1_000 and result.max_abs_diff < 1e-5
    assert result.in_bounds
