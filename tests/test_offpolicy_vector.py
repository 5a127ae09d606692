"""The off-policy loop over parallel envs: --num-envs N (sync or async), fractional utd_ratio."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import SMALL

from helmsman.algos import ALGORITHMS
from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.offpolicy import updates_due
from helmsman.training.runs import RunDir


def config(name, run_dir, **overrides):
    return ALGORITHMS[name].make_config(
        "Pendulum-v1", None, run_dir=str(run_dir), **{**SMALL, **overrides}
    )


def test_updates_are_owed_per_transition_and_fractions_spread_evenly():
    cfg = config("sac", "unused", learning_starts=100, utd_ratio=0.25)
    assert updates_due(99, cfg) == 0 and updates_due(100, cfg) == 0 and updates_due(103, cfg) == 1
    assert [updates_due(100 + 4 * k + 3, cfg) for k in range(4)] == [1, 2, 3, 4]
    whole = config("sac", "unused", learning_starts=100, utd_ratio=2)
    # as one env did before: utd per step
    assert updates_due(100, whole) == 2 and updates_due(109, whole) == 20
    assert updates_due(5, config("sac", "unused", learning_starts=0, utd_ratio=1)) == 5
    with pytest.raises(HelmsmanError, match="utd_ratio must be positive"):
        config("sac", "unused", utd_ratio=0)


@pytest.mark.parametrize(
    "name, extra",
    [
        ("td3", {"noise": "pink"}),
        ("sac", {"utd_ratio": 0.5}),
        ("crossq", {"critic_hidden": (32, 32)}),
        ("dqn-grid", {"bins": 3}),
        ("sac", {"gsde": True, "gsde_sample_freq": 16}),
    ],
)
def test_parallel_envs_train_and_resume_exactly(name, extra, tmp_path):
    spec = ALGORITHMS[name]
    a, b = tmp_path / "a", tmp_path / "b"
    cfg = lambda d: config(name, d, steps=600, num_envs=3, **extra)  # noqa: E731
    full = spec.train(cfg(a))
    assert full.step == 600
    first = spec.train(cfg(b), stop_at=300)
    ckpt = load_checkpoint(RunDir(b).last)
    assert ckpt["loop"]["obs"].shape == (3, 3) and len(ckpt["envs"]) == 3
    assert ckpt["buffer"]["size"] == first.step  # a transition per env per step
    spec.train(spec.config_from_run(b), resume=True)
    ma, mb = (read_metrics(p) for p in (a, b))
    ma, mb = ({k: v for k, v in m.items() if not k.startswith("time/")} for m in (ma, mb))
    assert ma == mb
    # Pendulum's 200-step episodes end together in the 3 envs: 3 episodes, all at 600 transitions
    assert [s for s, _ in ma["rollout/ep_length"]] == [600] * 3 and {
        v for _, v in ma["rollout/ep_length"]
    } == {200}
    assert len({v for _, v in ma["rollout/ep_return"]}) == 3  # three different episodes
    la, lb = load_checkpoint(RunDir(a).last), load_checkpoint(RunDir(b).last)
    for key, value in la["agent"].items():
        assert torch.equal(value, lb["agent"][key]), key


def test_the_envs_differ_and_updates_follow_the_ratio(tmp_path):
    cfg = config("sac", tmp_path / "r", steps=400, num_envs=4, utd_ratio=0.25, learning_starts=200)
    ALGORITHMS["sac"].train(cfg)
    buffer = load_checkpoint(RunDir(tmp_path / "r").last)["buffer"]
    first_obs = buffer["obs"][:4]  # one step of the 4 envs, seeded seed + i
    assert len({tuple(o.tolist()) for o in first_obs}) == 4
    assert buffer["size"] == 400
    # 200 transitions after the warm-up at 1/4 update each: 50 updates of SAC's critic
    assert (
        int(
            load_checkpoint(RunDir(tmp_path / "r").last)["optimizers"]["critic"]["state"][0]["step"]
        )
        == 50
    )


def test_async_envs_train(tmp_path):
    result = ALGORITHMS["td3"].train(
        config("td3", tmp_path / "x", steps=300, num_envs=2, vector="async")
    )
    assert result.step == 300 and np.isfinite(read_metrics(result.run_dir)["eval/return"][-1][1])
    # async envs cannot be snapshotted
    assert load_checkpoint(RunDir(tmp_path / "x").last)["envs"] is None


def test_her_with_parallel_envs_is_refused():
    with pytest.raises(HelmsmanError, match="her works with one env"):
        config("sac", "unused", her=True, num_envs=2)


def test_a_checkpoint_of_the_one_env_loop_still_resumes_exactly(tmp_path):
    """Checkpoints written before --num-envs held one "env" snapshot, scalar episode counters and
    an [obs_dim] observation; they resume into the same run."""
    from helmsman.training.checkpoints import save_checkpoint

    spec = ALGORITHMS["sac"]
    a, b = tmp_path / "a", tmp_path / "b"
    spec.train(config("sac", a, steps=500))
    spec.train(config("sac", b, steps=500), stop_at=250)
    ckpt = load_checkpoint(RunDir(b).last)
    ckpt["env"] = ckpt.pop("envs")[0]
    ckpt.pop("noise")
    loop = ckpt["loop"]
    loop["obs"], loop["ep_return"], loop["ep_length"] = (
        loop["obs"][0],
        float(loop["ep_return"][0]),
        int(loop["ep_length"][0]),
    )
    save_checkpoint(RunDir(b).last, {k: v for k, v in ckpt.items() if k != "format"})
    spec.train(spec.config_from_run(b), resume=True)
    ma, mb = (read_metrics(p) for p in (a, b))
    assert {k: v for k, v in ma.items() if not k.startswith("time/")} == {
        k: v for k, v in mb.items() if not k.startswith("time/")
    }
