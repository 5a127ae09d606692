"""``--actor-head own`` (issue 43): from pixels the actor reads the critic's convolutions detached,
through a projection of its own that the actor's loss trains (DrQ, SAC-AE); the drq preset's
choice."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import SMALL
from test_pixels import PIXELS

import helmsman
from helmsman.algos import ALGORITHMS
from helmsman.algos import sac as sac_module
from helmsman.core.nets import Encoded
from helmsman.errors import HelmsmanError
from helmsman.training.pixels import OwnHead, encoded_once

OBS_DIM = 32 * 32 * 6  # PIXELS' 32x32 RGB frames, 2 stacked


def config(run_dir="unused", **overrides):
    return ALGORITHMS["sac"].make_config(
        "Pendulum-v1", None, run_dir=str(run_dir),
        **{**SMALL, **PIXELS, "actor_head": "own", "hidden": (16, 16), **overrides})


def agent_and_batch():
    torch.manual_seed(0)
    cfg = config()
    agent = sac_module.SACAgent(OBS_DIM, 1, np.array([-2.0]), np.array([2.0]), cfg)
    obs = torch.randint(0, 256, (8, OBS_DIM), dtype=torch.uint8)
    batch = sac_module.Batch(obs, torch.rand(8, 1) * 2 - 1, torch.randn(8), obs.flip(0),
                             torch.zeros(8), torch.zeros(8))
    return cfg, agent, batch


def test_the_drq_preset_gives_the_actor_its_own_projection():
    cfg = ALGORITHMS["sac"].make_config("dm_control/cartpole-swingup-v0", "drq")
    assert cfg.actor_head == "own" and cfg.target_every == 2 and cfg.tau == 0.01
    assert ALGORITHMS["sac"].make_config("Pendulum-v1", None).actor_head == "shared"


def test_the_actor_owns_its_projection_and_not_the_convolutions():
    cfg, agent, batch = agent_and_batch()
    encoder, mine = agent.critic.encoder, agent.actor.trunk.encoder
    assert isinstance(mine, OwnHead) and mine.inner is encoder
    own = list(mine.head.parameters())
    assert own and all(not torch.equal(a, b) for a, b in
                       zip(own[:1], list(encoder.head.parameters())[:1], strict=True))
    opt = sac_module.maxent.max_entropy_optimizers(agent, cfg)
    held = {id(p) for group in opt["actor"].param_groups for p in group["params"]}
    assert {id(p) for p in own} <= held
    assert not held & {id(p) for p in encoder.parameters()}  # convolutions and critic's head
    critic_held = {id(p) for group in opt["critic"].param_groups for p in group["params"]}
    assert {id(p) for p in encoder.parameters()} <= critic_held
    assert not critic_held & {id(p) for p in own}


def test_each_loss_trains_its_own_part():
    _, agent, batch = agent_and_batch()
    encoder, mine = agent.critic.encoder, agent.actor.trunk.encoder
    sac_module.critic_loss(agent, batch, 0.99, torch.tensor(0.1)).loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in encoder.conv.parameters())
    assert all(p.grad is None for p in mine.head.parameters())  # the target reads no gradient
    agent.zero_grad(set_to_none=True)
    objective = sac_module.actor_objective(agent, batch.obs, torch.tensor(0.1))
    (0.1 * objective.log_prob - objective.q_value(objective.action)).mean().backward()
    assert all(p.grad is None for p in encoder.parameters())  # convolutions and critic's head
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in mine.head.parameters())


def test_one_pass_of_the_convolutions_gives_what_each_network_computes():
    _, agent, batch = agent_and_batch()
    seen, seen_q = encoded_once(agent.actor, agent.critic, batch.obs)
    assert isinstance(seen, Encoded) and isinstance(seen_q, Encoded)
    with torch.no_grad():
        a = agent.actor.dist(batch.obs).base.mean
        b = agent.actor.dist(seen).base.mean
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
        q_a = agent.critic(batch.obs, batch.action)
        q_b = agent.critic(seen_q, batch.action)
        torch.testing.assert_close(q_a, q_b, rtol=0, atol=1e-6)
    assert not torch.allclose(seen.features, seen_q.features)  # two projections


@pytest.mark.parametrize("overrides, message", [
    (dict(pixels="keep-state"), "--actor-head own is for --pixels frames"),
    (dict(pixels="off", augment="none", frame_stack=1, action_repeat=1),
     "--actor-head own is for --pixels frames"),
])
def test_own_head_without_one_image_encoder_is_refused(overrides, message):
    with pytest.raises(HelmsmanError, match=message):
        ALGORITHMS["sac"].train(config("unused", **overrides))


def test_a_run_with_its_own_head_loads_exports_and_resumes(tmp_path):
    pytest.importorskip("onnxruntime")
    from helmsman.tools.export import export_policy, load_exported

    spec = ALGORITHMS["sac"]
    a, b = tmp_path / "a", tmp_path / "b"
    spec.train(config(a, steps=200, eval_every=200))
    spec.train(config(b, steps=200, eval_every=200), stop_at=150)
    resumed = spec.config_from_run(b)
    assert resumed.actor_head == "own"
    spec.train(resumed, resume=True)
    pa, pb = (helmsman.load(p).policy for p in (a, b))
    for (key, x), (_, y) in zip(pa.state_dict().items(), pb.state_dict().items(), strict=True):
        assert torch.equal(x, y), key
    out = tmp_path / "policy.onnx"
    export_policy(a, "onnx", out=out)
    frames = np.random.default_rng(0).integers(0, 256, (200, OBS_DIM), dtype=np.uint8)
    exported = np.asarray(load_exported(out, "onnx")(frames.astype(np.float32)))
    with torch.no_grad():
        expected = pa.deterministic_action(torch.as_tensor(frames)).numpy()
    np.testing.assert_allclose(exported, expected, atol=1e-5)


@pytest.mark.parametrize("name", ["td3", "crossq", "tqc"])
def test_every_off_policy_actor_can_own_its_projection(name):
    """One update of each: the actor's own head moves, the convolutions move by the critic's
    step alone (the same as with the actor step skipped), and the actor optimizer holds the
    head and not the convolutions."""
    from test_pixel_algorithms import config as algo_config

    cfg = algo_config("unused", name, hidden=(16, 16), actor_head="own")
    if name in ("crossq", "tqc"):
        cfg = algo_config("unused", name, hidden=(16, 16), critic_hidden=(16, 16),
                          actor_head="own")
    obs = torch.randint(0, 256, (8, OBS_DIM), dtype=torch.uint8)
    batch = sac_module.Batch(obs, torch.rand(8, 1) * 2 - 1, torch.randn(8), obs.flip(0),
                             torch.zeros(8), torch.zeros(8))
    after = {}
    for index in (0, 1):  # index 0 steps the actor; index 1 (a delayed actor) may not
        torch.manual_seed(0)
        algo = ALGORITHMS[name].build(cfg, OBS_DIM, 1, np.array([-2.0]), np.array([2.0]),
                                      torch.device("cpu"))
        agent = algo.agent
        trunk = getattr(agent.actor, "trunk", None) or agent.actor.net
        mine = trunk.encoder
        assert isinstance(mine, OwnHead) and mine.inner is agent.critic.encoder
        held = {id(p) for g in algo.optimizers["actor"].param_groups for p in g["params"]}
        assert {id(p) for p in mine.head.parameters()} <= held
        assert not held & {id(p) for p in agent.critic.encoder.parameters()}
        head = [p.clone() for p in mine.head.parameters()]
        algo.update(batch, index)
        if index == 0:
            assert all(not torch.equal(a, b) for a, b in zip(head, mine.head.parameters(),
                                                              strict=True))
        after[index] = [p.clone() for p in agent.critic.encoder.conv.parameters()]
    if name == "td3":  # TD3's delayed actor: the critic step alone at index 1
        for a, b in zip(after[0], after[1], strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
