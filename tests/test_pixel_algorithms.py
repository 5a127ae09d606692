"""TD3, DDPG and PPO from pixels. TD3's critic image encoder is shared with the actor (read
detached), the target actor reading the target critic's encoder, which moves once per Polyak
step; PPO's policy and value network have an encoder each. Resume and export as for SAC."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import SMALL

import helmsman
from helmsman.algos import ALGORITHMS
from helmsman.core.buffers import Batch
from helmsman.core.optim import own_parameters
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import RunDir

PIXELS = dict(pixels="on", pixels_size=32, frame_stack=2, action_repeat=2, augment="shift",
              learning_starts=100, batch_size=32, eval_every=150, steps=300, threads=1,
              buffer_size=1_000)
OBS_DIM = 32 * 32 * 6


def config(run_dir, name="td3", **overrides):
    return ALGORITHMS[name].make_config("Pendulum-v1", None, run_dir=str(run_dir),
                                        **{**SMALL, **PIXELS, **overrides})


def assert_the_same_run(a, b) -> None:
    """Runs ``a`` (uninterrupted) and ``b`` (cut and resumed): the same metrics and weights."""
    ma, mb = ({k: v for k, v in read_metrics(p).items() if not k.startswith("time/")}
              for p in (a, b))
    assert ma == mb
    la, lb = load_checkpoint(RunDir(a).last), load_checkpoint(RunDir(b).last)
    for key, value in la["agent"].items():
        assert torch.equal(value, lb["agent"][key]), key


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
    assert_the_same_run(*td3_runs)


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
    assert_the_same_run(a, b)


def test_a_pixel_ppo_policy_exports_and_acts_on_raw_frames(ppo_runs, tmp_path):
    assert_the_export_takes_raw_frames(ppo_runs[0], tmp_path, seed=2)
