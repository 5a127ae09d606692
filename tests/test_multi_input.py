"""Multi-input observations (issue 43, items 2-3): a Dict of images and vectors read by one encoder
per key, --pixels keep-state, the uint8 multi-input replay, resume, load and export."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import SMALL, assert_same_run

import helmsman
from helmsman.algos import ALGORITHMS
from helmsman.core.buffers import ReplayBuffer
from helmsman.core.multi_input import (
    InputKey,
    InputLayout,
    MultiInputEncoder,
    MultiInputReplayBuffer,
)
from helmsman.core.nets import DrQEncoder
from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.envs import EnvRef, FlatDictObservation
from helmsman.training.metrics import read_metrics
from helmsman.training.multi_input import env_layout
from helmsman.training.pixels import DetachedFeatures, shift_images
from helmsman.training.runs import RunDir

TINY = dict(SMALL, learning_starts=60, batch_size=16, eval_every=100, steps=200, threads=1,
            buffer_size=500, checkpoint_every=1_000)
KEEP = dict(pixels="keep-state", pixels_size=32, frame_stack=2, action_repeat=2, augment="shift")


class Camera(gym.Env):
    """A cart on a line seen by a camera: ``{"camera": a CHW uint8 frame with a bright column at
    the cart, "joints": (position, velocity)}``; reward ``-|position|``; 20 steps an episode. A
    ``note`` key of text where ``text`` (a key helmsman cannot read)."""

    metadata = {"render_modes": []}

    def __init__(self, text: bool = False, render_mode: str | None = None) -> None:
        spaces: dict[str, gym.Space] = {
            "camera": gym.spaces.Box(0, 255, (3, 16, 16), np.uint8),
            "joints": gym.spaces.Box(-np.inf, np.inf, (2,), np.float32),
        }
        if text:
            spaces["note"] = gym.spaces.Text(8)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.text, self.x, self.v, self.t = text, 0.0, 0.0, 0

    def _obs(self) -> dict:
        frame = np.zeros((3, 16, 16), np.uint8)
        frame[:, :, int(np.clip(8 + 4 * self.x, 0, 15))] = 255
        out = {"camera": frame, "joints": np.array([self.x, self.v], np.float32)}
        return {**out, "note": "cart"} if self.text else out

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.v, self.t = float(self.np_random.uniform(-1, 1)), 0.0, 0
        return self._obs(), {}

    def step(self, action):
        self.v = 0.9 * self.v + 0.1 * float(np.clip(action, -1, 1)[0])
        self.x, self.t = self.x + self.v, self.t + 1
        return self._obs(), -abs(self.x), False, self.t >= 20, {}


class VectorDict(gym.Env):
    """Two vector keys ``a`` (2) and ``b`` (1); :class:`VectorFlat` is the same env with the flat
    vector ``[a, b]`` as its observation."""

    metadata = {"render_modes": []}
    flat = False

    def __init__(self, render_mode: str | None = None) -> None:
        box = lambda n: gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)  # noqa: E731
        self.observation_space = box(3) if self.flat else gym.spaces.Dict({"a": box(2),
                                                                           "b": box(1)})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.s = np.zeros(3, np.float32)

    def _obs(self):
        return self.s.copy() if self.flat else {"a": self.s[:2].copy(), "b": self.s[2:].copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = self.np_random.normal(size=3).astype(np.float32)
        return self._obs(), {}

    def step(self, action):
        self.s = (0.9 * self.s + np.float32(action[0])).astype(np.float32)
        return self._obs(), -float(np.square(self.s).sum()), False, False, {}


class VectorFlat(VectorDict):
    flat = True


class CameraReach(gym.Env):
    """A goal-conditioned point in the plane seen by a camera: ``{"camera": an HWC uint8 frame
    with a bright pixel at the point, "achieved_goal", "desired_goal", "observation"}``, a sparse
    reward from a vectorized ``compute_reward`` (Gymnasium-Robotics' ``GoalEnv`` form)."""

    metadata = {"render_modes": []}

    def __init__(self, render_mode: str | None = None) -> None:
        box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict({
            "camera": gym.spaces.Box(0, 255, (16, 16, 3), np.uint8),
            "achieved_goal": box, "desired_goal": box, "observation": box})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.x, self.goal, self.t = np.zeros(2), np.zeros(2), 0

    def compute_reward(self, achieved_goal, desired_goal, info):
        distance = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(distance > 0.1).astype(np.float32)

    def _obs(self) -> dict:
        frame = np.zeros((16, 16, 3), np.uint8)
        i, j = (np.clip(8 + 7 * self.x, 0, 15)).astype(int)
        frame[i, j] = 255
        x = self.x.astype(np.float32)
        return {"camera": frame, "achieved_goal": x.copy(),
                "desired_goal": self.goal.astype(np.float32), "observation": x}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.5, 0.5, 2)
        self.goal, self.t = self.np_random.uniform(-0.8, 0.8, 2), 0
        return self._obs(), {}

    def step(self, action):
        self.x = np.clip(self.x + 0.15 * np.clip(np.asarray(action, np.float64), -1, 1), -1, 1)
        self.t += 1
        reward = float(self.compute_reward(self.x, self.goal, {}))
        return self._obs(), reward, False, self.t >= 10, {}


gym.register("HelmsmanCamera-v0", entry_point=Camera)
gym.register("HelmsmanCameraReach-v0", entry_point=CameraReach)
gym.register("HelmsmanCameraText-v0", entry_point=Camera, kwargs={"text": True})
gym.register("HelmsmanVectorDict-v0", entry_point=VectorDict, max_episode_steps=25)
gym.register("HelmsmanVectorFlat-v0", entry_point=VectorFlat, max_episode_steps=25)


def sac_config(env, run_dir, **overrides):
    return ALGORITHMS["sac"].make_config(env, None, run_dir=str(run_dir),
                                         **{**TINY, **overrides})


def one_sentence(err) -> bool:
    return str(err.value).count(". ") == 0 and str(err.value).endswith(".")


# -- the layout and the wrappers ------------------------------------------------------------------
def test_keep_state_stacks_the_frames_and_keeps_the_state_beside_them():
    env = EnvRef("InvertedPendulum-v5", pixels="keep-state", pixels_size=32, frame_stack=3).make()
    raw = gym.make("InvertedPendulum-v5")
    layout = env_layout(env)
    assert layout is not None and layout.texts() == ("pixels:image:32x32x9:hwc:3",
                                                     "state:vector:4")
    obs, _ = env.reset(seed=3)
    state, _ = raw.reset(seed=3)
    assert obs.dtype == np.float32 and obs.shape == (32 * 32 * 9 + 4,)
    frames = obs[:-4].reshape(32, 32, 9)
    assert np.array_equal(frames[..., :3], frames[..., 6:])  # a reset fills the stack
    assert np.array_equal(obs[-4:], state.astype(np.float32))  # the state, not stacked
    action = np.array([0.5], np.float32)
    nxt = env.step(action)[0]
    assert np.array_equal(nxt[-4:], raw.step(action)[0].astype(np.float32))
    newer = nxt[:-4].reshape(32, 32, 9)
    assert np.array_equal(newer[..., :6], frames[..., 3:])  # shifted by one frame
    env.close()
    raw.close()


def test_a_dict_of_vectors_alone_is_flattened_as_before():
    env = EnvRef("HelmsmanVectorDict-v0", frame_stack=2).make()
    assert env_layout(env) is None
    assert isinstance(env.env, FlatDictObservation)  # flattened first, then stacked
    obs, _ = env.reset(seed=0)
    assert obs.shape == (6,) and np.array_equal(obs[:3], obs[3:])


def test_a_dict_of_vectors_trains_exactly_as_the_same_flat_env(tmp_path):
    runs = {}
    for name in ("VectorDict", "VectorFlat"):
        run_dir = tmp_path / name
        ALGORITHMS["sac"].train(sac_config(f"Helmsman{name}-v0", run_dir, steps=150))
        runs[name] = run_dir
        assert ALGORITHMS["sac"].config_from_run(run_dir).obs_layout == ()
    metrics = [{k: v for k, v in read_metrics(p).items() if not k.startswith("time/")}
               for p in runs.values()]
    assert metrics[0] == metrics[1]
    agents = [load_checkpoint(RunDir(p).last)["agent"] for p in runs.values()]
    for key, value in agents[0].items():
        assert torch.equal(value, agents[1][key]), key


def test_a_dict_frame_stack_stacks_the_image_keys_along_their_channels():
    env = EnvRef("HelmsmanCamera-v0", frame_stack=2).make()
    layout = env_layout(env)
    assert layout.texts() == ("camera:image:6x16x16:chw:2", "joints:vector:2")
    obs, _ = env.reset(seed=0)
    nxt = env.step(np.array([1.0], np.float32))[0]
    camera, new_camera = obs[:1536].reshape(6, 16, 16), nxt[:1536].reshape(6, 16, 16)
    assert np.array_equal(new_camera[:3], camera[3:])  # CHW: stacked along axis 0
    assert obs.shape == (6 * 256 + 2,)


def test_layout_texts_round_trip():
    layout = InputLayout((InputKey("cam:left", "image", (8, 16, 16), "chw", 2),
                          InputKey("state", "vector", (5,))))
    assert InputLayout.parse(layout.texts()) == layout
    with pytest.raises(ValueError, match="not an input key"):
        InputKey.parse("state:vector:0")


# -- the networks ---------------------------------------------------------------------------------
def test_the_encoder_reads_each_key_with_its_own_network():
    layout = InputLayout((InputKey("joints", "vector", (3,)),
                          InputKey("camera", "image", (16, 16, 3))))
    torch.manual_seed(0)
    encoder = MultiInputEncoder(layout)
    assert encoder.out_dim == 3 + 50
    frames = torch.randint(0, 256, (5, 16, 16, 3), dtype=torch.uint8)
    joints = torch.randn(5, 3)
    obs = torch.cat([joints, frames.reshape(5, -1).float()], dim=1)
    alone = DrQEncoder((16, 16, 3))
    alone.load_state_dict(encoder.images[0].state_dict())
    out = encoder(obs)
    assert torch.equal(out[:, :3], joints)  # vectors: identity
    assert torch.allclose(out[:, 3:], alone(frames), atol=1e-6)


def test_sac_shares_one_multi_input_encoder_trained_by_the_critic_alone():
    from helmsman.algos.sac import SACAgent, critic_loss

    texts = ("pixels:image:32x32x6:hwc:2", "state:vector:4")
    cfg = sac_config("InvertedPendulum-v5", "unused", **KEEP, obs_layout=texts)
    obs_dim = 32 * 32 * 6 + 4
    agent = SACAgent(obs_dim, 1, np.array([-3.0]), np.array([3.0]), cfg)
    shared = agent.critic.encoder
    assert isinstance(shared, MultiInputEncoder)
    assert isinstance(agent.actor.trunk.encoder, DetachedFeatures)
    assert agent.actor.trunk.encoder.inner is shared
    assert agent.critic_target.encoder is not shared  # the target's own, Polyak-averaged copy
    obs = torch.cat([torch.randint(0, 256, (8, 6144)).float(), torch.randn(8, 4)], dim=1)
    mean, _ = agent.actor(obs)
    mean.sum().backward()
    assert all(p.grad is None for p in shared.parameters())  # the actor's loss stops short
    from helmsman.core.buffers import Batch

    batch = Batch(obs, torch.zeros(8, 1), torch.zeros(8), obs, torch.zeros(8), torch.zeros(8))
    critic_loss(agent, batch, 0.99, torch.tensor(0.1)).loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in shared.parameters())


def test_random_shift_moves_the_image_keys_only():
    layout = InputLayout((InputKey("camera", "image", (3, 16, 16), "chw"),
                          InputKey("joints", "vector", (2,))))
    obs = torch.cat([torch.randint(0, 256, (6, 768)).float(), torch.randn(6, 2)], dim=1)
    out = shift_images(obs, layout, torch.Generator().manual_seed(0))
    assert torch.equal(out[:, -2:], obs[:, -2:])
    assert not torch.equal(out[:, :768], obs[:, :768])
    assert set(out[:, :768].unique().tolist()) <= set(obs[:, :768].unique().tolist())


# -- the replay buffer ----------------------------------------------------------------------------
def test_the_buffer_stores_uint8_frames_and_rebuilds_next_obs_exactly():
    env = EnvRef("InvertedPendulum-v5", pixels="keep-state", pixels_size=16, frame_stack=3,
                 action_repeat=2).make()
    layout = env_layout(env)
    multi = MultiInputReplayBuffer(64, layout, 1)
    plain = ReplayBuffer(64, layout.size, 1)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(40):  # random actions: InvertedPendulum falls within a few steps, resets
        action = rng.uniform(-3, 3, 1).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for buffer in (multi, plain):
            buffer.add(obs, action / 3, reward, next_obs, terminated, truncated)
        obs = env.reset()[0] if terminated or truncated else next_obs
    episodes = int(plain.terminated.sum() + plain.truncated.sum())
    assert episodes >= 2  # episode ends inside
    ring = multi.rings["pixels"]
    assert ring.frames.dtype == torch.uint8 and ring.frame_size == 16 * 16 * 3
    # each frame once: an episode of T steps keeps T + 3 frames (the last one may be open)
    assert ring.count <= 40 + 3 * (episodes + 1)
    assert multi.vectors.obs.shape == (64, 4)
    a, b = (buf.sample(50, torch.Generator().manual_seed(1)) for buf in (multi, plain))
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    # a checkpoint of the buffer loads into a fresh one that samples the same
    again = MultiInputReplayBuffer(64, layout, 1)
    again.load_state_dict(multi.state_dict())
    c = again.sample(50, torch.Generator().manual_seed(2))
    for x, y in zip(c, plain.sample(50, torch.Generator().manual_seed(2)), strict=True):
        assert torch.equal(x, y)
    env.close()


def test_her_relabels_the_goal_keys_of_a_multi_input_buffer_as_on_the_flat_vector():
    from helmsman.core.buffers import HerReplayBuffer, HerSpec
    from helmsman.training.offpolicy import her_spec

    env = EnvRef("HelmsmanCameraReach-v0", frame_stack=2).make()
    layout = env_layout(env)
    assert [k.kind for k in layout.keys].count("image") == 1
    flat = dict_layout_of(env)
    cfg = sac_config("HelmsmanCameraReach-v0", "unused", her=True)
    spec = her_spec(cfg, env, layout)  # the goals among the vector keys alone
    width = sum(k.size for k in layout.keys if k.kind == "vector")
    multi = MultiInputReplayBuffer(64, layout, 2, vectors=HerReplayBuffer(64, width, 2, spec))
    plain = HerReplayBuffer(64, layout.size, 2, HerSpec(
        flat.layout["achieved_goal"], flat.layout["desired_goal"], flat.compute_reward))
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(45):  # episodes of 10 steps, wrapping nothing
        action = rng.uniform(-1, 1, 2).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for buffer in (multi, plain):
            buffer.add(obs, action, reward, next_obs, terminated, truncated)
        obs = env.reset()[0] if terminated or truncated else next_obs
    a, b = (buf.sample(200, torch.Generator().manual_seed(3)) for buf in (multi, plain))
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    # relabelled rows exist, and their rewards are the env's for the new goal
    desired = a.obs[:, flat.layout["desired_goal"]]
    achieved = a.next_obs[:, flat.layout["achieved_goal"]]
    stored = plain.sample(200, torch.Generator().manual_seed(3))  # the same draws again
    assert torch.equal(stored.obs, a.obs)
    expected = env.unwrapped.compute_reward(achieved.numpy(), desired.numpy(), None)
    np.testing.assert_array_equal(a.reward.numpy(), expected)
    assert (a.reward == 0).any()  # some goals were reached in hindsight
    env.close()


def test_n_step_returns_of_a_multi_input_buffer_equal_the_flat_buffers():
    from helmsman.core.nstep import NStepReplayBuffer

    env = EnvRef("InvertedPendulum-v5", pixels="keep-state", pixels_size=16, frame_stack=2,
                 action_repeat=2).make()
    layout = env_layout(env)
    width = sum(k.size for k in layout.keys if k.kind == "vector")
    multi = MultiInputReplayBuffer(48, layout, 1, vectors=NStepReplayBuffer(48, width, 1, 3, 0.9))
    plain = NStepReplayBuffer(48, layout.size, 1, 3, 0.9)
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(70):  # the ring wraps; InvertedPendulum falls and resets inside
        action = rng.uniform(-3, 3, 1).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for buffer in (multi, plain):
            buffer.add(obs, action / 3, reward, next_obs, terminated, truncated)
        obs = env.reset()[0] if terminated or truncated else next_obs
    a, b = (buf.sample(100, torch.Generator().manual_seed(5)) for buf in (multi, plain))
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    assert (a.discount < 0.9 ** 2).any() and (a.discount > 0.9 ** 3).any()
    env.close()


def test_keep_state_sac_with_n_step_returns_resumes_bit_exactly(tmp_path):
    spec = ALGORITHMS["sac"]
    a, b = tmp_path / "a", tmp_path / "b"
    over = dict(KEEP, n_step=3, steps=120, learning_starts=60, eval_every=120)
    spec.train(sac_config("InvertedPendulum-v5", a, **over))
    spec.train(sac_config("InvertedPendulum-v5", b, **over), stop_at=90)
    spec.train(spec.config_from_run(b), resume=True)
    assert_same_run(a, b)


def dict_layout_of(env):
    from helmsman.training.envs import dict_layout

    return dict_layout(env)


def test_her_trains_on_a_dict_env_with_a_camera_and_resumes_bit_exactly(tmp_path):
    spec = ALGORITHMS["sac"]
    a, b = tmp_path / "a", tmp_path / "b"
    over = dict(her=True, frame_stack=2, augment="shift", steps=120, learning_starts=60,
                eval_every=120)
    spec.train(sac_config("HelmsmanCameraReach-v0", a, **over))
    spec.train(sac_config("HelmsmanCameraReach-v0", b, **over), stop_at=90)
    spec.train(spec.config_from_run(b), resume=True)
    _, la = assert_same_run(a, b)
    assert la["buffer"]["added"] == 120 and "camera" in la["buffer"]["frames"]


def test_a_buffer_saved_with_whole_stacks_loads_into_the_frame_rings():
    """helmsman 0.3 stored each transition's image stacks whole and next_obs's newest frames;
    a checkpoint of that layout resumes into the frame rings with the same transitions."""
    layout = InputLayout((InputKey("camera", "image", (6, 4, 4), "chw", 2),
                          InputKey("joints", "vector", (2,))))
    rng = np.random.default_rng(3)
    plain = ReplayBuffer(16, layout.size, 1)
    frames = [rng.integers(0, 256, 48).astype(np.float32) for _ in range(30)]
    prev = frames[0]
    for t in range(1, 30):  # 29 transitions in a buffer of 16: it wrapped
        obs = np.concatenate([prev, frames[t - 1], [t, -t]]).astype(np.float32)
        nxt = np.concatenate([frames[t - 1], frames[t], [t + 1, -t - 1]]).astype(np.float32)
        plain.add(obs, [0.1 * t], float(t), nxt, t % 7 == 0, False)
        prev = frames[t - 1] if t % 7 else frames[t]  # a new episode repeats its first frame
    old = {"capacity": 16, "pos": plain.pos, "size": plain.size,
           "image": plain.obs[:, :96].to(torch.uint8),
           "next_image": plain.next_obs[:, 48:96].to(torch.uint8),
           "obs": plain.obs[:, 96:], "next_obs": plain.next_obs[:, 96:],
           **{k: getattr(plain, k) for k in ("action", "reward", "terminated", "truncated")}}
    multi = MultiInputReplayBuffer(16, layout, 1)
    multi.load_state_dict(old)
    assert (multi.pos, multi.size) == (plain.pos, plain.size)
    a, b = (buf.sample(40, torch.Generator().manual_seed(0)) for buf in (multi, plain))
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)


# -- runs: resume, load, evaluate, export ---------------------------------------------------------
@pytest.fixture(scope="module")
def keep_state_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("keep")
    a, b = base / "a", base / "b"
    spec = ALGORITHMS["sac"]
    short = dict(KEEP, steps=160, eval_every=80)
    spec.train(sac_config("InvertedPendulum-v5", a, **short))
    spec.train(sac_config("InvertedPendulum-v5", b, **short), stop_at=80)
    resumed = spec.config_from_run(b)
    assert (resumed.pixels, resumed.frame_stack) == ("keep-state", 2)  # config.json round trip
    assert resumed.obs_layout == ("pixels:image:32x32x6:hwc:2", "state:vector:4")
    spec.train(resumed, resume=True)
    return a, b


def test_keep_state_sac_resumes_bit_exactly(keep_state_runs):
    a, b = keep_state_runs
    ma, la = assert_same_run(a, b)
    assert len(ma["train/q_mean"]) >= 2  # updates before and after the cut
    lb = load_checkpoint(RunDir(b).last)
    buffer = la["buffer"]
    ring = buffer["frames"]["pixels"]
    # each frame once: 160 transitions of 2-frame stacks keep 160 + 2 frames per episode, not
    # 160 * 3 (the layout before)
    episodes = int(buffer["terminated"].sum() + buffer["truncated"].sum()) + 1
    assert ring["frames"].dtype == torch.uint8 and ring["frames"].shape[1] == 32 * 32 * 3
    assert ring["frames"].shape[0] == 160 + 2 * episodes
    for key in ("obs", "next_obs", "action"):
        assert torch.equal(buffer[key], lb["buffer"][key]), key
    assert torch.equal(ring["frames"], lb["buffer"]["frames"]["pixels"]["frames"])


def test_a_keep_state_run_loads_and_evaluates_on_rebuilt_envs(keep_state_runs):
    run = helmsman.load(keep_state_runs[0])
    assert run.env.pixels == "keep-state" and run.env.frame_stack == 2
    assert isinstance(run.policy.trunk.encoder.inner, MultiInputEncoder)
    result = run.evaluate(episodes=1)
    assert result["episodes"] == 1 and result["mean_length"] >= 1


def test_enjoy_plays_a_keep_state_run_on_its_rebuilt_env(keep_state_runs):
    from helmsman.tools.enjoy import enjoy

    result = enjoy(keep_state_runs[0], episodes=2)
    assert len(result.returns) == 2 and min(result.lengths) >= 1


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_the_export_takes_one_input_per_key_and_equals_torch(keep_state_runs, tmp_path, fmt):
    if fmt == "onnx":
        pytest.importorskip("onnxruntime")
    from helmsman.tools.export import export_policy, load_exported

    out = tmp_path / ("policy.onnx" if fmt == "onnx" else "policy.pt")
    result = export_policy(keep_state_runs[0], fmt, out=out, batch=300)
    assert result.ok and result.max_abs_diff < 1e-5
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (300, 32, 32, 6), dtype=np.uint8)
    state = rng.normal(0, 2, (300, 4)).astype(np.float32)
    exported = np.asarray(load_exported(out, fmt)(frames, state))
    flat = np.concatenate([frames.reshape(300, -1).astype(np.float32), state], axis=1)
    policy = helmsman.load(keep_state_runs[0]).policy
    with torch.no_grad():
        expected = policy.deterministic_action(torch.as_tensor(flat)).numpy()
    assert exported.shape == (300, 1) and np.abs(exported - expected).max() < 1e-5
    import json

    contract = json.loads(result.sidecar.read_text())
    assert [(i["name"], i["dtype"]) for i in contract["inputs"]] == [("pixels", "uint8"),
                                                                      ("state", "float32")]
    if fmt == "onnx":
        import onnxruntime as ort

        inputs = ort.InferenceSession(str(out)).get_inputs()
        assert [(i.name, i.type) for i in inputs] == [("pixels", "tensor(uint8)"),
                                                      ("state", "tensor(float)")]


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_an_action_filter_goes_into_the_multi_input_graph(keep_state_runs, tmp_path, fmt):
    if fmt == "onnx":
        pytest.importorskip("onnxruntime")
    from helmsman.core.filters import ActionFilter
    from helmsman.tools.export import export_policy, load_exported

    out = tmp_path / ("policy.onnx" if fmt == "onnx" else "policy.pt")
    result = export_policy(keep_state_runs[0], fmt, out=out, batch=300,
                           action_filter="ratelimit:0.01")
    assert result.ok and result.action_filter == "ratelimit:0.01"
    contract = json.loads(result.sidecar.read_text())
    assert [i["name"] for i in contract["inputs"]] == ["pixels", "state", "prev_action",
                                                       "episode_start"]
    assert [o["name"] for o in contract["outputs"]] == ["action", "raw_action"]
    # one episode driven by hand: the graph's filtered actions are ActionFilter's on its raw ones
    run = helmsman.load(keep_state_runs[0])
    graph = load_exported(out, fmt, all_outputs=True)
    rng = np.random.default_rng(4)
    low, high = run.spaces["action_low"], run.spaces["action_high"]
    wrapper = ActionFilter(gym.make("InvertedPendulum-v5"), "ratelimit:0.01")
    wrapper.reset(seed=0)
    prev, bound = np.zeros((1, 1), np.float32), 0
    for t in range(20):
        frames = rng.integers(0, 256, (1, 32, 32, 6), dtype=np.uint8)
        state = rng.normal(0, 2, (1, 4)).astype(np.float32)
        action, raw = (np.asarray(x) for x in graph(frames, state, prev,
                                                    np.full((1, 1), float(t == 0), np.float32)))
        expected = wrapper.action(np.clip(raw[0], low, high))
        assert np.abs(action[0] - expected).max() < 1e-5
        bound += int(np.abs(action - raw).max() > 1e-6)
        prev = action
    assert bound > 0  # the limit held the action back on some steps


def test_a_dict_env_with_an_image_key_trains_with_sac_and_exports(tmp_path):
    pytest.importorskip("onnxruntime")
    from helmsman.tools.export import export_policy

    run_dir = tmp_path / "camera"
    ALGORITHMS["sac"].train(sac_config("HelmsmanCamera-v0", run_dir, frame_stack=2, steps=120))
    cfg = ALGORITHMS["sac"].config_from_run(run_dir)
    assert cfg.obs_layout == ("camera:image:6x16x16:chw:2", "joints:vector:2")
    ring = load_checkpoint(RunDir(run_dir).last)["buffer"]["frames"]["camera"]
    assert ring["frames"].dtype == torch.uint8 and ring["frames"].shape[1] == 3 * 16 * 16
    assert export_policy(run_dir, "onnx", batch=300).ok


# -- refusals -------------------------------------------------------------------------------------
def test_a_text_key_is_refused_in_one_sentence_naming_it(tmp_path):
    with pytest.raises(HelmsmanError, match="observation key 'note' is a Text") as err:
        helmsman.train("sac", "HelmsmanCameraText-v0", steps=50, run_dir=str(tmp_path / "r"),
                       progress=False, tensorboard=False)
    assert one_sentence(err) and "wrap the env" in str(err.value)
    assert not (tmp_path / "r" / "config.json").exists()


def test_keep_state_on_an_env_without_a_state_vector_is_refused(tmp_path):
    with pytest.raises(HelmsmanError, match="not a flat Box vector; use --pixels on") as err:
        EnvRef("HelmsmanCamera-v0", pixels="keep-state", pixels_size=16).make()
    assert one_sentence(err)


def test_keep_state_on_an_algorithm_without_image_networks_is_refused():
    with pytest.raises(HelmsmanError, match="DQN-grid has no image networks") as err:
        ALGORITHMS["dqn-grid"].make_config("InvertedPendulum-v5", None, pixels="keep-state")
    assert "keep-state" in str(err.value)


@pytest.mark.parametrize("algo, overrides, message", [
    ("dqn-grid", {}, "DQN-grid has no image networks; train this env.s image observations"),
    ("crossq", {"norm_obs": True}, "give --no-norm-obs"),
    ("sac", {"norm_obs": True}, "give --no-norm-obs"),
])
def test_image_keys_with_what_cannot_read_them_are_refused_at_the_start(tmp_path, algo,
                                                                        overrides, message):
    spec = ALGORITHMS[algo]
    cfg = spec.make_config("HelmsmanCamera-v0", None, run_dir=str(tmp_path / "r"), steps=50,
                           progress=False, tensorboard=False, **overrides)
    with pytest.raises(HelmsmanError, match=message):
        spec.train(cfg)
    assert not (tmp_path / "r" / "config.json").exists()


def test_a_resume_on_an_env_of_another_layout_is_refused(keep_state_runs):
    from dataclasses import replace

    from helmsman.training.multi_input import record_layout

    cfg = ALGORITHMS["sac"].config_from_run(keep_state_runs[0])
    env = EnvRef.of(replace(cfg, frame_stack=3)).make()
    with pytest.raises(HelmsmanError, match="observation layout .* differs from its env's"):
        record_layout(cfg, env)
    env.close()


def test_a_run_resumed_without_a_layout_keeps_its_flat_vector():
    from helmsman.training.multi_input import record_layout

    env = EnvRef("HelmsmanCamera-v0").make()
    cfg = sac_config("HelmsmanCamera-v0", "unused")
    assert cfg.obs_layout == ()
    assert record_layout(cfg, env, resuming=True) is cfg  # trained before multi-input networks
    assert record_layout(cfg, env).obs_layout == ("camera:image:3x16x16:chw:1", "joints:vector:2")

