"""The shared on-policy pieces: rollout buffer, normalization, vector envs, the Gaussian and Beta
policies, and the loop (resume, saved statistics, refused spaces), run through PPO at tiny sizes."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import assert_clean_error, run_cli

import helmsman
from helmsman.algos import ppo, reinforce, trpo
from helmsman.core.buffers import RolloutBuffer, RolloutRow
from helmsman.core.nets import ON_POLICY_NET, BetaActor, GaussianActor, GaussianHead
from helmsman.core.normalize import ObsNormalizer, RewardScaler
from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.envs import make_vec_env, restore_vec_env, snapshot_vec_env
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import RunDir

TINY = dict(num_envs=2, n_steps=64, hidden=(16, 16), batch_size=64, n_epochs=2, eval_every=256,
            eval_episodes=1, log_every=128, progress=False, tensorboard=False)


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory


def tiny_ppo(env: str, run_dir, **overrides):
    return ppo.SPEC.make_config(env, None, run_dir=str(run_dir), **{**TINY, **overrides})


def capture_rollouts(monkeypatch, module):
    """Record (actor state before the update, rollout) for every update of ``module``'s loop."""
    seen, spec = [], module.SPEC

    def build(*args):
        algo = spec.build(*args)
        inner = algo.update

        def update(agent, opt, rollout, cfg, frac):
            seen.append(({k: v.clone() for k, v in agent.actor.state_dict().items()}, rollout))
            return inner(agent, opt, rollout, cfg, frac)

        algo.update = update
        return algo

    monkeypatch.setattr(module, "SPEC", replace(spec, build=build))
    return seen


# -- pieces ---------------------------------------------------------------------------------------
def test_a_cut_rollout_changes_only_the_rows_that_had_not_ended():
    from helmsman.training.onpolicy import cut_rollout

    buf = RolloutBuffer(4, 3, 2, 1)
    for terminated, truncated in (([0, 0, 0], [0, 0, 0]), ([0, 1, 0], [1, 0, 0])):
        buf.add(
            RolloutRow(torch.zeros(3, 2), torch.zeros(3, 1), torch.zeros(3), torch.zeros(3),
                       torch.zeros(3), torch.tensor(terminated), torch.tensor(truncated),
                       torch.tensor([7.0, 0.0, 0.0]), torch.zeros(3, 2))
        )
    cut_rollout(buf, torch.tensor([-1.0, -2.0, -3.0]))
    rows = buf.rows()
    # env 0 was a time-limit truncation: it keeps V(true final obs) = 7; env 1 terminated: no
    # bootstrap; env 2 was running: now a truncation bootstrapped from V(its last obs) = -3
    assert rows["final_value"][1].tolist() == [7.0, 0.0, -3.0]
    assert rows["truncated"][1].tolist() == [1, 0, 1] and rows["terminated"][1].tolist() == [
        0,
        1,
        0,
    ]
    assert rows["final_value"][0].tolist() == [7.0, 0.0, 0.0]  # earlier rows untouched


def test_rollout_buffer_round_trip_and_shapes():
    buf = RolloutBuffer(4, 2, 3, 1)
    for t in range(3):
        buf.add(
            RolloutRow(torch.full((2, 3), t), torch.full((2, 1), t), torch.ones(2), torch.ones(2),
                       torch.ones(2), torch.tensor([0, 1]), torch.tensor([1, 0]),
                       torch.full((2,), 5.0), torch.full((2, 3), t + 1))
        )
    rows = buf.rows()
    assert (
        rows["obs"].shape == (3, 2, 3)
        and rows["sample"].shape == (3, 2, 1)
        and rows["final_value"].shape == (3, 2)
    )
    assert rows["next_obs"].shape == (3, 2, 3) and rows["next_obs"][:, 0, 0].tolist() == [1, 2, 3]
    assert rows["terminated"][:, 1].tolist() == [1, 1, 1] and rows["truncated"][:, 0].tolist() == [
        1,
        1,
        1,
    ]
    other = RolloutBuffer(4, 2, 3, 1)
    other.load_state_dict(buf.state_dict())
    assert other.pos == 3
    for k, v in other.rows().items():
        assert torch.equal(v, rows[k]), k


def test_rollout_buffer_numpy_writes_equal_torch_ones():
    """On CPU a row is written through numpy views of the tensors; the values (float64 rewards
    rounded to float32, bool flags, tensors) equal those of torch's own writes."""
    g = np.random.default_rng(2)
    fast, slow = RolloutBuffer(3, 2, 3, 2), RolloutBuffer(3, 2, 3, 2)
    slow._views = None  # torch's path, as on CUDA
    for _ in range(3):
        row = (
            torch.randn(2, 3),
            torch.randn(2, 2),
            torch.randn(2),
            g.normal(size=2) * 1e3,
            torch.randn(2),
            g.random(2) < 0.5,
            g.random(2) < 0.5,
            torch.randn(2),
            torch.randn(2, 3),
        )
        fast.add(RolloutRow(*row))
        slow.add(RolloutRow(*row))
    for k, v in fast.rows().items():
        assert v.dtype == torch.float32 and torch.equal(v, slow.rows()[k]), k
    fast.load_state_dict(slow.state_dict())  # loads into the same tensors: later writes still land
    fast.reset()
    fast.add(RolloutRow(*(np.zeros(x.shape) if isinstance(x, torch.Tensor) else x for x in row)))
    assert fast.rows()["obs"].abs().sum() == 0.0 and fast.pos == 1


def test_obs_normalizer_matches_numpy_statistics():
    g = np.random.default_rng(0)
    data = g.normal(3.0, 2.0, size=(300, 4))
    norm = ObsNormalizer(4)
    for chunk in np.split(data, 6):
        norm.update(torch.as_tensor(chunk))
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), rtol=1e-6)
    np.testing.assert_allclose(norm.var.numpy(), data.var(0), rtol=1e-6)
    z = norm(torch.as_tensor(data[:5]))
    np.testing.assert_allclose(
        z.numpy(), (data[:5] - data.mean(0)) / np.sqrt(data.var(0) + 1e-8), rtol=1e-4
    )
    assert torch.equal(ObsNormalizer(4, enabled=False)(torch.ones(2, 4)), torch.ones(2, 4))


def test_the_one_observation_fast_paths_give_the_bits_of_the_torch_ones():
    """The loop's numpy paths (one observation folded in, the normalized float32 copy, one env's
    reward scale) against the batch formulas in torch and numpy, bit for bit: observations of
    mixed scales, clipped ones among them."""
    g = np.random.default_rng(1)
    fast, batch = ObsNormalizer(5), ObsNormalizer(5)
    for t in range(200):
        raw = (
            g.normal(0.0, 1.0, size=(1, 5)) * np.array([1e-3, 1.0, 30.0, 1e4, 1.0]) + t % 7
        ).astype(np.float32)
        fast.update(raw)
        batch._update_batch(torch.as_tensor(raw))
        for name in ("mean", "var", "count"):
            assert torch.equal(getattr(fast, name), getattr(batch, name)), (t, name)
        outlier = raw * np.float32(1e3)  # beyond the clip at 10 std for some entries
        for x in (raw, outlier):
            assert torch.equal(fast.normalized(x, torch.device("cpu")), fast(torch.as_tensor(x)))
    assert (fast(torch.as_tensor(outlier)).abs() == 10.0).any()
    off = ObsNormalizer(5, enabled=False)
    assert torch.equal(
        off.normalized(raw.astype(np.float64), torch.device("cpu")), torch.as_tensor(raw)
    )
    # copied into the same tensors: the numpy views stay true
    fast.load_state_dict(batch.state_dict())
    fast.update(raw)
    batch._update_batch(torch.as_tensor(raw))
    assert torch.equal(fast.mean, batch.mean) and torch.equal(fast.var, batch.var)
    one, ref = RewardScaler(1, 0.99), RewardScaler(1, 0.99)
    ref_mean, ref_var, ref_count = 0.0, 1.0, 1e-8
    for r in g.normal(0.0, 5.0, size=100):
        done = np.array([g.random() < 0.05])
        ret = ref.ret * 0.99 + r  # the general formula, with numpy's mean and var of the batch
        bm, bv = float(ret.mean()), float(ret.var())
        delta, total = bm - ref_mean, ref_count + 1
        ref_mean += delta * 1 / total
        ref_var = (ref_var * ref_count + bv * 1 + delta**2 * ref_count * 1 / total) / total
        ref_count = total
        ref.ret = np.where(done, 0.0, ret)
        assert np.array_equal(one.scale(np.array([r]), done),
                              np.clip(np.array([r]) / np.sqrt(ref_var + 1e-8), -10, 10))
        assert one.var == ref_var and one.mean == ref_mean


def test_mlp_forward_calls_the_layers_functions_with_the_same_bits_and_gradients():
    from helmsman.core.nets import mlp

    torch.manual_seed(0)
    net = mlp(6, (32, 16), 3, torch.nn.Tanh)
    net.append(torch.nn.Softplus())  # a layer it has no function for is called as a module
    x = torch.randn(7, 6, requires_grad=True)
    reference = x
    for layer in net:  # nn.Sequential's own forward: one module call per layer
        reference = layer(reference)
    out = net(x)
    assert torch.equal(out, reference)
    (g_fast,) = torch.autograd.grad(out.square().sum(), net[0].weight)
    (g_ref,) = torch.autograd.grad(reference.square().sum(), net[0].weight)
    assert torch.equal(g_fast, g_ref)
    assert torch.equal(net[:2](x), torch.tanh(net[0](x)))  # slicing still gives a working stack


def test_reward_scaler_divides_by_the_return_std_and_round_trips():
    scaler = RewardScaler(2, 0.9)
    for _ in range(50):
        scaled = scaler.scale(np.array([1.0, 2.0]), np.array([False, False]))
    returns_std = np.sqrt(scaler.var)
    np.testing.assert_allclose(scaled, np.array([1.0, 2.0]) / np.sqrt(scaler.var + 1e-8))
    assert returns_std > 1.0
    other = RewardScaler(2, 0.9)
    other.load_state_dict(scaler.state_dict())
    assert np.array_equal(other.scale(np.ones(2), np.array([True, False])),
                          scaler.scale(np.ones(2), np.array([True, False])))
    assert scaler.ret[0] == 0.0 and scaler.ret[1] != 0.0


def test_vector_env_gives_the_true_final_obs_and_no_dummy_step_after_a_reset():
    vec = make_vec_env("Pendulum-v1", 2)  # 200-step episodes, cut by truncation
    obs, _ = vec.reset(seed=0)
    for _ in range(199):
        obs, *_ = vec.step(np.zeros((2, 1), np.float32))
    prev = obs
    obs, reward, term, trunc, infos = vec.step(np.zeros((2, 1), np.float32))
    assert trunc.all() and not term.any() and infos["_final_obs"].all()
    final = np.stack(infos["final_obs"])
    assert not np.allclose(final, obs)  # obs is the reset one; the final one came through infos
    assert np.abs(final - prev).max() < 1.0  # the final obs continues the episode (small dt)
    # the next step is a real transition of the new episode (NEXT_STEP mode would return reward 0)
    obs2, reward2, term2, trunc2, _ = vec.step(np.zeros((2, 1), np.float32))
    assert (reward2 != 0).all() and not (term2 | trunc2).any()
    blobs = snapshot_vec_env(vec)
    restored = restore_vec_env("Pendulum-v1", blobs)
    a = np.full((2, 1), 0.5, np.float32)
    np.testing.assert_array_equal(vec.step(a)[0], restored.step(a)[0])
    vec.close()


def test_gaussian_env_action_is_clipped_but_the_stored_sample_is_not():
    torch.manual_seed(0)
    low, high = np.array([-1.0, 0.0]), np.array([3.0, 0.5])
    actor = GaussianActor(3, 2, low, high, (8,), GaussianHead(init_log_std=1.0))
    dist = actor.dist(torch.zeros(500, 3))
    sample, log_prob = actor.sample(dist)
    assert (sample.abs() > 1).any()  # wide policy: many samples fall outside [-1, 1]
    env_action = actor.to_env(sample)
    assert (env_action >= torch.tensor(low, dtype=torch.float32)).all()
    assert (env_action <= torch.tensor(high, dtype=torch.float32)).all()
    torch.testing.assert_close(
        env_action, actor.action_loc + actor.action_scale * sample.clamp(-1, 1)
    )
    torch.testing.assert_close(log_prob, dist.log_prob(sample))  # of the unclipped sample
    assert not torch.allclose(log_prob, dist.log_prob(sample.clamp(-1, 1)))


def test_stored_samples_in_a_run_are_unclipped_with_their_log_probs(monkeypatch, tmp_path):
    seen = capture_rollouts(monkeypatch, ppo)
    ppo.SPEC.train(tiny_ppo("InvertedPendulum-v5", tmp_path / "r", steps=128, init_log_std=0.5))
    state, rollout = seen[0]
    assert (rollout.sample.abs() > 1).any()
    actor = GaussianActor(
        4, 1, np.array([-3.0]), np.array([3.0]), (16, 16), GaussianHead(init_log_std=0.5)
    )
    actor.load_state_dict(state)
    with torch.no_grad():
        torch.testing.assert_close(
            actor.log_prob(actor.dist(rollout.obs), rollout.sample), rollout.log_prob
        )


def test_squashed_variant_stored_log_probs_equal_recomputed_ones(monkeypatch, tmp_path):
    seen = capture_rollouts(monkeypatch, ppo)
    cfg = tiny_ppo(
        "Pendulum-v1", tmp_path / "r", steps=128, squash=True, norm_obs=True, init_log_std=1.0
    )
    ppo.SPEC.train(cfg)
    state, rollout = seen[0]
    net = replace(ON_POLICY_NET, hidden=(16, 16), norm_obs=True)
    actor = GaussianActor(3, 1, np.array([-2.0]), np.array([2.0]), net, GaussianHead(squash=True))
    actor.load_state_dict(state)
    with torch.no_grad():
        dist = actor.dist(rollout.obs)
        torch.testing.assert_close(
            dist.log_prob_latent(rollout.sample), rollout.log_prob, rtol=0, atol=1e-5
        )
    assert (rollout.sample.abs() > 1.5).any()  # pre-tanh u, not an action in [-1, 1]


def test_beta_actor_stores_latents_in_the_open_interval_and_acts_inside_asymmetric_bounds():
    torch.manual_seed(0)
    low, high = np.array([-1.0, 0.0]), np.array([3.0, 0.5])
    actor = BetaActor(3, 2, low, high, (8,))
    dist = actor.dist(torch.randn(500, 3))
    # the near-zero initial head: Beta(1 + log 2, 1 + log 2) in every state, centred
    torch.testing.assert_close(
        dist.alpha, torch.full((500, 2), 1.0 + np.log(2.0)), rtol=0, atol=0.05
    )
    sample, log_prob = actor.sample(dist)
    assert ((sample > 0) & (sample < 1)).all()
    torch.testing.assert_close(log_prob, dist.log_prob_latent(sample))
    env_action = actor.to_env(sample)
    torch.testing.assert_close(
        env_action,
        torch.tensor(low, dtype=torch.float32)
        + torch.tensor(high - low, dtype=torch.float32) * sample,
    )
    assert (env_action >= torch.tensor(low, dtype=torch.float32)).all()
    assert (env_action <= torch.tensor(high, dtype=torch.float32)).all()
    # the deterministic action is the mean, (alpha - beta) / (alpha + beta) on [-1, 1]
    obs = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    with torch.no_grad():
        d = actor.dist(torch.from_numpy(obs))
        unit = (d.alpha - d.beta) / (d.alpha + d.beta)
    np.testing.assert_allclose(
        actor.act(obs), (actor.action_loc + actor.action_scale * unit).numpy(), rtol=1e-6
    )
    stochastic = actor.act(np.repeat(obs[:1], 200, 0), deterministic=False)
    assert (
        stochastic.std(0).min() > 0.05 and (stochastic >= low).all() and (stochastic <= high).all()
    )


def test_beta_variant_stored_log_probs_equal_recomputed_ones(monkeypatch, tmp_path):
    seen = capture_rollouts(monkeypatch, ppo)
    ppo.SPEC.train(tiny_ppo("Pendulum-v1", tmp_path / "r", steps=128, dist="beta", norm_obs=True))
    state, rollout = seen[0]
    net = replace(ON_POLICY_NET, hidden=(16, 16), norm_obs=True)
    actor = BetaActor(3, 1, np.array([-2.0]), np.array([2.0]), net)
    actor.load_state_dict(state)
    with torch.no_grad():
        torch.testing.assert_close(actor.log_prob(actor.dist(rollout.obs), rollout.sample),
                                   rollout.log_prob, rtol=0, atol=1e-5)
    # the latent x, not an action on [-1, 1]
    assert ((rollout.sample > 0) & (rollout.sample < 1)).all()
    assert rollout.sample.min() < 0.1 and rollout.sample.max() > 0.9


@pytest.mark.parametrize(
    "setting", [dict(squash=True), dict(state_dependent_std=True), dict(init_log_std=-0.5)]
)
def test_the_beta_policy_refuses_the_gaussian_only_settings(setting):
    name = next(iter(setting))
    with pytest.raises(
        HelmsmanError, match=f"invalid PPO config: {name} shapes the Gaussian policy only"
    ):
        ppo.SPEC.make_config("Pendulum-v1", dist="beta", **setting)
    with pytest.raises(HelmsmanError, match="one of 'gaussian', 'beta'"):
        trpo.SPEC.make_config("Pendulum-v1", dist="gamma")
    assert reinforce.SPEC.make_config("Pendulum-v1", dist="beta").dist == "beta"


def test_cli_refuses_beta_with_squash_in_one_sentence(tmp_path):
    proc = run_cli("train", "ppo", "--env", "Pendulum-v1", "--dist", "beta", "--squash",
                   "--run-dir", str(tmp_path / "r"))
    assert_clean_error(proc, "squash shapes the Gaussian policy only", "dist='beta'", code=1)
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "r").exists()
    assert "--dist {gaussian,beta}" in run_cli("train", "trpo", "--help").stdout


# -- runs -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("module", [ppo, trpo, reinforce])
def test_a_discrete_env_is_refused(module, tmp_path):
    cfg = module.SPEC.make_config(
        "CartPole-v1", None, run_dir=str(tmp_path / "r"), progress=False, tensorboard=False
    )
    with pytest.raises(HelmsmanError, match="continuous Box action space"):
        module.SPEC.train(cfg)
    assert not (tmp_path / "r").exists()


def test_obs_norm_stats_are_saved_and_applied_by_the_loaded_policy(tmp_path):
    run_dir = tmp_path / "r"
    helmsman.train("ppo", "InvertedPendulum-v5", preset=None, run_dir=str(run_dir), steps=256,
                   norm_obs=True, **{k: v for k, v in TINY.items() if k != "progress"})
    ckpt = load_checkpoint(RunDir(run_dir).last)
    stats = {k: ckpt["actor"][f"obs_norm.{k}"] for k in ("mean", "var", "count")}
    assert stats["count"] > 256 and not torch.allclose(
        stats["mean"], torch.zeros(4, dtype=torch.float64)
    )
    run = helmsman.load(run_dir, "last")
    for k, v in stats.items():
        assert torch.equal(getattr(run.policy.obs_norm, k), v)
    obs = np.array([0.1, -0.05, 0.3, -0.2])
    with torch.no_grad():
        z = (torch.as_tensor(obs) - stats["mean"]) / torch.sqrt(stats["var"] + 1e-8)
        mean = run.policy.dist(z.clamp(-10, 10).float().unsqueeze(0)).mean[0]
    np.testing.assert_allclose(run.act(obs), (3.0 * mean.clamp(-1, 1)).numpy(), rtol=1e-6)
    run.policy.obs_norm.enabled = False
    assert not np.allclose(run.act(obs), 3.0 * mean.clamp(-1, 1).numpy())


def without_time(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if not k.startswith("time/")}


@pytest.mark.parametrize("dist", ["gaussian", "beta"])
def test_trpo_and_reinforce_train_and_load(tmp_path, dist):
    for name in ("trpo", "reinforce"):
        run = helmsman.train(name, "Pendulum-v1", preset=None, run_dir=str(tmp_path / name),
                             steps=128, num_envs=2, n_steps=32, hidden=(8,), batch_size=32,
                             eval_every=128, eval_episodes=1, tensorboard=False, dist=dist)
        metrics = run.metrics()
        assert {"train/policy_loss", "train/value_loss", "train/entropy", "eval/return"} <= set(
            metrics
        )
        loaded = helmsman.load(run.run_dir)
        assert loaded.algo == name
        assert isinstance(loaded.policy, BetaActor if dist == "beta" else GaussianActor)
        obs = np.zeros(3)
        np.testing.assert_array_equal(loaded.act(obs), run.act(obs))


def test_async_vector_env_trains(tmp_path):
    # 2 x 128 steps: both envs end their 200-step episode (final_obs through the worker processes)
    run = ppo.SPEC.train(
        tiny_ppo("Pendulum-v1", tmp_path / "r", steps=512, vector="async", n_epochs=1)
    )
    assert run.step == 512
    assert len(read_metrics(run.run_dir)["rollout/ep_return"]) == 2
    # not snapshotted: documented
    assert load_checkpoint(RunDir(tmp_path / "r").last)["envs"] is None


def test_vector_env_is_the_gymnasium_one():
    vec = make_vec_env("Pendulum-v1", 3)
    assert isinstance(vec, gym.vector.SyncVectorEnv) and vec.num_envs == 3
    assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    vec.close()


@pytest.mark.parametrize("env_id", ["HelmsmanTestNaNObs-v0", "HelmsmanTestInfReward-v0"])
def test_non_finite_env_output_stops_with_a_checkpoint(env_id, tmp_path):
    from conftest import BAD_STEP

    cfg = tiny_ppo(env_id, tmp_path / "r", steps=512, num_envs=1, n_steps=32)
    with pytest.raises(HelmsmanError, match="non-finite|reward at env step"):
        ppo.SPEC.train(cfg)
    ckpt = load_checkpoint(RunDir(tmp_path / "r").last)
    assert ckpt["loop"]["step"] == BAD_STEP - 1 and ckpt["envs"] is None
    assert ckpt["buffer"]["pos"] == (BAD_STEP - 1) % 32
