"""Pixel observations (issue 43, items 1-2): the --pixels, --frame-stack and --action-repeat
wrappers, SAC's shared image encoder, DrQ's random shift, uint8 replay, resume and export."""

from __future__ import annotations

import json
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import SMALL

import helmsman
from helmsman.algos import ALGORITHMS
from helmsman.algos import sac as sac_module
from helmsman.core.buffers import FrameStackReplayBuffer, ReplayBuffer
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import _bare_pixels
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.envs import EnvRef
from helmsman.training.metrics import read_metrics
from helmsman.training.pixels import (
    SHIFT_PAD,
    ActionRepeat,
    FrameStack,
    PixelObservation,
    block_crops,
    gathered_crops,
    random_shift,
)
from helmsman.training.runs import RunDir

PIXELS = dict(pixels="on", pixels_size=32, frame_stack=2, action_repeat=2, augment="shift",
              learning_starts=100, batch_size=32, eval_every=150, steps=300, threads=1,
              buffer_size=1_000)


class Counter(gym.Env):
    """Observation and reward: the number of steps taken; terminates after ``end`` steps; no
    renderer."""

    metadata = {"render_modes": []}

    def __init__(self, end: int = 5, render_mode: str | None = None) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.end, self.t, self.render_mode = end, 0, render_mode

    def _obs(self) -> np.ndarray:
        return np.array([self.t, -self.t], np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), float(self.t), self.t >= self.end, False, {}


gym.register("HelmsmanPixelCounter-v0", entry_point=Counter)


class ImageBox(gym.Env):
    """A camera env: its observation is a 20x24 RGB uint8 image whose brightness is the step."""

    observation_space = gym.spaces.Box(0, 255, (20, 24, 3), np.uint8)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros((20, 24, 3), np.uint8), {}

    def step(self, action):
        self.t += 1
        frame = np.full((20, 24, 3), 10 * self.t, np.uint8)
        return frame, -float(np.square(action).sum()), False, self.t >= 20, {}


gym.register("HelmsmanImageBox-v0", entry_point=ImageBox)


def config(run_dir, **overrides):
    return ALGORITHMS["sac"].make_config("Pendulum-v1", None, run_dir=str(run_dir),
                                         **{**SMALL, **PIXELS, **overrides})


def test_frame_stack_is_oldest_first_and_a_reset_fills_it():
    env = FrameStack(Counter(), 3)
    obs, _ = env.reset()
    assert obs.tolist() == [0, 0, 0, 0, 0, 0]
    obs, *_ = env.step(np.zeros(1))
    assert obs.tolist() == [0, 0, 0, 0, 1, -1]
    obs, *_ = env.step(np.zeros(1))
    obs, *_ = env.step(np.zeros(1))
    assert obs.tolist() == [1, -1, 2, -2, 3, -3]
    with pytest.raises(HelmsmanError, match="frame_stack must be at least 1"):
        FrameStack(Counter(), 0)


def test_image_frames_stack_along_the_channels():
    env = FrameStack(PixelObservation(gym.make("Pendulum-v1", render_mode="rgb_array"), 32), 3)
    first, _ = env.reset(seed=0)
    assert first.shape == (32, 32, 9) and first.dtype == np.uint8
    assert np.array_equal(first[..., :3], first[..., 6:])  # the first frame, three times
    obs, *_ = env.step(np.array([2.0], np.float32))
    assert np.array_equal(obs[..., :6], first[..., 3:])  # the older two, shifted down
    assert not np.array_equal(obs[..., 6:], first[..., 6:])  # the newest frame moved
    env.close()


def test_action_repeat_sums_rewards_and_stops_at_the_episode_end():
    env = ActionRepeat(Counter(end=5), 3)
    env.reset()
    obs, reward, terminated, _, _ = env.step(np.zeros(1))
    assert reward == 1 + 2 + 3 and obs[0] == 3 and not terminated
    obs, reward, terminated, _, _ = env.step(np.zeros(1))
    assert reward == 4 + 5 and obs[0] == 5 and terminated  # stopped at the termination


def test_an_env_that_cannot_render_is_refused_at_the_start(tmp_path):
    with pytest.raises(HelmsmanError, match="needs an env that renders rgb_array") as err:
        helmsman.train("sac", "HelmsmanPixelCounter-v0", steps=50, pixels="on",
                       run_dir=str(tmp_path / "r"), progress=False, tensorboard=False)
    assert str(err.value).count(". ") == 0  # one sentence
    assert not (tmp_path / "r" / "config.json").exists()


def test_an_image_box_env_trains_as_one_image_key(tmp_path):
    spec = ALGORITHMS["sac"]
    cfg = spec.make_config("HelmsmanImageBox-v0", None, run_dir=str(tmp_path / "c"),
                           **{**SMALL, "steps": 120, "learning_starts": 100, "batch_size": 16,
                              "eval_every": 120, "frame_stack": 2, "augment": "shift"})
    spec.train(cfg)
    stored = json.loads(RunDir(tmp_path / "c").config.read_text())["config"]
    assert stored["obs_layout"] == ["image:image:20x24x6:hwc:2"]
    run = helmsman.load(tmp_path / "c")
    frame = np.full((20, 24, 6), 30, np.uint8)
    assert run.act(frame).shape == (1,) and np.abs(run.act(frame)).max() <= 1.0
    with pytest.raises(HelmsmanError, match="DQN-grid has no image networks"):
        ALGORITHMS["dqn-grid"].train(ALGORITHMS["dqn-grid"].make_config(
            "HelmsmanImageBox-v0", None, run_dir=str(tmp_path / "p"), steps=64))


def test_augment_on_an_env_without_images_is_refused_before_any_file(tmp_path):
    cfg = config(tmp_path / "s", pixels="off", frame_stack=1)
    with pytest.raises(HelmsmanError, match="--augment shifts image observations") as err:
        ALGORITHMS["sac"].train(cfg)
    assert str(err.value).count(". ") == 0
    assert not (tmp_path / "s" / "config.json").exists()


@pytest.mark.parametrize("overrides, message", [
    (dict(frame_stack=0), "frame_stack must be at least 1"),
    (dict(action_repeat=0), "action_repeat must be at least 1"),
    (dict(norm_obs=True), "give --no-norm-obs"),
    (dict(her=True), "hold no goal keys for --her"),
])
def test_bad_pixel_settings_are_refused_in_one_sentence(overrides, message):
    with pytest.raises(HelmsmanError, match=message):
        config("unused", **overrides)


def test_pixels_on_an_algorithm_without_image_networks_is_refused():
    with pytest.raises(HelmsmanError, match="DQN-grid has no image networks; --pixels .* every "
                                            "algorithm but dqn-grid"):
        ALGORITHMS["dqn-grid"].make_config("Pendulum-v1", None, pixels="on")


def test_a_bare_pixels_flag_means_on():
    assert _bare_pixels(["--pixels", "--steps", "9"]) == ["--pixels", "on", "--steps", "9"]
    assert _bare_pixels(["--pixels"]) == ["--pixels", "on"]
    assert _bare_pixels(["--pixels", "keep-state"]) == ["--pixels", "keep-state"]


def test_the_encoder_is_shared_and_trained_by_the_critic_loss_only():
    cfg = config("unused", hidden=(16, 16))
    obs_dim = 32 * 32 * 6
    agent = sac_module.SACAgent(obs_dim, 1, np.array([-2.0]), np.array([2.0]), cfg)
    encoder = agent.critic.encoder
    assert agent.actor.trunk.encoder.inner is encoder
    assert agent.critic_target.encoder is not encoder  # the target's own, a copy at first
    for a, b in zip(encoder.parameters(), agent.critic_target.encoder.parameters(), strict=True):
        assert torch.equal(a, b)
    opt = sac_module.maxent.max_entropy_optimizers(agent, cfg)
    held = {id(p) for group in opt["actor"].param_groups for p in group["params"]}
    assert not held & {id(p) for p in encoder.parameters()}
    obs = torch.randint(0, 256, (8, obs_dim), dtype=torch.uint8)
    batch = sac_module.Batch(obs, torch.rand(8, 1) * 2 - 1, torch.randn(8), obs.flip(0),
                             torch.zeros(8), torch.zeros(8))
    sac_module.critic_loss(agent, batch, 0.99, torch.tensor(0.1)).loss.backward()
    grads = [p.grad for p in encoder.parameters()]
    assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)
    agent.zero_grad(set_to_none=True)
    objective = sac_module.actor_objective(agent, obs, torch.tensor(0.1))
    (0.1 * objective.log_prob - objective.q_value(objective.action)).mean().backward()
    assert all(p.grad is None for p in encoder.parameters())
    assert any(p.grad is not None for p in agent.actor.head.parameters())


def test_random_shift_is_a_replicate_padded_crop():
    shape = (12, 10, 3)
    frames = torch.randint(0, 256, (6, 12 * 10 * 3), dtype=torch.uint8)
    gen = torch.Generator().manual_seed(3)
    offsets = torch.randint(0, 2 * SHIFT_PAD + 1, (6, 2), generator=gen)  # the draw it makes
    out = random_shift(frames, shape, torch.Generator().manual_seed(3))
    assert out.shape == frames.shape and out.dtype == torch.uint8
    chw = frames.reshape(6, *shape).permute(0, 3, 1, 2).double()
    padded = F.pad(chw, (SHIFT_PAD,) * 4, mode="replicate")
    for i, (dy, dx) in enumerate(offsets.tolist()):
        crop = padded[i, :, dy:dy + 12, dx:dx + 10].permute(1, 2, 0).reshape(-1)
        assert torch.equal(crop, out[i].double())
    assert not torch.equal(out, frames)  # some frame moved


def test_the_cpu_block_crops_equal_the_gpu_gather():
    frames = torch.randint(0, 256, (40, 11, 13, 6), dtype=torch.uint8)
    gen = torch.Generator().manual_seed(0)
    corners = torch.randint(0, 2 * SHIFT_PAD + 1, (40, 2), generator=gen)
    corners[:4] = torch.tensor([[0, 0], [8, 8], [0, 8], [8, 0]])  # every extreme
    assert torch.equal(block_crops(frames, corners), gathered_crops(frames, corners))


def test_the_frame_buffer_rebuilds_next_obs_exactly_across_episode_ends():
    ref = EnvRef("Pendulum-v1", pixels="on", pixels_size=16, frame_stack=3, action_repeat=40)
    env = ref.make()
    shape = (16, 16, 9)
    frames = FrameStackReplayBuffer(64, shape, 1)
    plain = ReplayBuffer(64, 16 * 16 * 9, 1, obs_dtype=torch.uint8)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(12):  # episodes of 5 steps (200 / 40): two resets inside
        action = rng.uniform(-2, 2, 1).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for buffer in (frames, plain):
            buffer.add(obs, action / 2, reward, next_obs, terminated, truncated)
        obs = env.reset()[0] if terminated or truncated else next_obs
    assert frames.next_obs.shape[1] * 3 == frames.obs.shape[1]
    a, b = (buf.sample(40, torch.Generator().manual_seed(1)) for buf in (frames, plain))
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    env.close()


@pytest.fixture(scope="module")
def pixel_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("pixels")
    a, b = base / "a", base / "b"
    spec = ALGORITHMS["sac"]
    spec.train(config(a))
    spec.train(config(b), stop_at=150)
    resumed = spec.config_from_run(b)
    assert (resumed.pixels, resumed.pixels_size, resumed.frame_stack, resumed.action_repeat,
            resumed.augment) == ("on", 32, 2, 2, "shift")  # config.json round trip
    spec.train(resumed, resume=True)
    return a, b


def test_pixel_sac_resumes_bit_exactly(pixel_runs):
    a, b = pixel_runs
    ma, mb = (read_metrics(p) for p in (a, b))
    ma, mb = ({k: v for k, v in m.items() if not k.startswith("time/")} for m in (ma, mb))
    assert ma == mb
    la, lb = load_checkpoint(RunDir(a).last), load_checkpoint(RunDir(b).last)
    for key, value in la["agent"].items():
        assert torch.equal(value, lb["agent"][key]), key
    buffer = la["buffer"]
    # each frame once: 300 transitions of 2-frame stacks in episodes of 100 (200 env steps at
    # action repeat 2): 300 + 3 * 2 frames, not 300 * 3
    assert buffer["frames"].dtype == torch.uint8 and buffer["frames"].shape == (306, 32 * 32 * 3)
    assert buffer["numbers"].shape == (300, 3)  # obs's 2 frames and next_obs's newest
    assert torch.equal(buffer["frames"], lb["buffer"]["frames"])


def test_a_pixel_run_loads_and_evaluates_on_rebuilt_pixel_envs(pixel_runs):
    run = helmsman.load(pixel_runs[0])
    assert run.env.pixels == "on" and run.env.frame_stack == 2 and run.env.action_repeat == 2
    env = EnvRef.of(run.env).make()
    assert env.observation_space.shape == (32 * 32 * 6,) and env.observation_space.dtype == np.uint8
    result = run.evaluate(episodes=1)
    assert result["mean_length"] == 100  # Pendulum's 200 steps at repeat 2
    env.close()


def test_the_onnx_export_takes_raw_frames_and_equals_torch(pixel_runs, tmp_path):
    pytest.importorskip("onnxruntime")
    from helmsman.tools.export import export_policy, load_exported

    out = tmp_path / "policy.onnx"
    export_policy(pixel_runs[0], "onnx", out=out)
    frames = np.random.default_rng(0).integers(0, 256, (1_000, 32 * 32 * 6), dtype=np.uint8)
    exported = np.asarray(load_exported(out, "onnx")(frames.astype(np.float32)))
    policy = helmsman.load(pixel_runs[0]).policy
    with torch.no_grad():
        expected = policy.deterministic_action(torch.as_tensor(frames)).numpy()
    assert exported.shape == (1_000, 1)
    assert np.abs(exported - expected).max() < 1e-5


def test_frame_stack_and_action_repeat_work_on_state_vectors_for_on_policy_runs(tmp_path):
    spec = ALGORITHMS["ppo"]
    cfg = spec.make_config("Pendulum-v1", None, run_dir=str(tmp_path / "p"), steps=256,
                           n_steps=128, frame_stack=2, action_repeat=4, eval_episodes=1,
                           eval_every=256, progress=False, tensorboard=False)
    spec.train(cfg)
    run = helmsman.load(tmp_path / "p")
    assert run.spaces["obs_low"].shape == (6,)  # Pendulum's 3-d state, stacked twice
    assert run.evaluate(episodes=1)["mean_length"] == 50  # 200 env steps at repeat 4


def test_the_nature_cnn_encoder_is_a_stored_choice(tmp_path):
    from helmsman.core.nets import DrQEncoder, NatureCNN

    cfg = config(tmp_path / "n", image_encoder="nature", pixels_size=36, frame_stack=1, steps=120,
                 learning_starts=100, eval_every=120)
    ALGORITHMS["sac"].train(cfg)
    stored = json.loads(RunDir(tmp_path / "n").config.read_text())["config"]
    assert stored["image_encoder"] == "nature"
    run = helmsman.load(tmp_path / "n")
    assert isinstance(run.policy.trunk.encoder.inner, NatureCNN)
    assert run.act(np.zeros((36, 36, 3), np.uint8)).shape == (1,)
    default = ALGORITHMS["sac"].make_config("Pendulum-v1", None, pixels="on")
    agent = sac_module.SACAgent(84 * 84 * 3, 1, np.array([-2.0]), np.array([2.0]), default)
    assert isinstance(agent.critic.encoder, DrQEncoder)


@pytest.mark.slow  # inductor compiles the convolutions' update (about a minute on 2 cores)
@pytest.mark.skipif(not shutil.which("g++") and not shutil.which("c++"),
                    reason="inductor needs a C++ compiler")
def test_a_compiled_pixel_run_matches_eager_and_resumes_exactly(tmp_path):
    import torch._inductor.config as inductor_config

    spec = ALGORITHMS["sac"]
    runs = {}
    with inductor_config.patch(fallback_random=True):  # eager's random streams
        for name, compile_, stop in [("eager", False, None), ("a", True, None), ("b", True, 200)]:
            cfg = config(tmp_path / name, compile=compile_, steps=250, eval_every=250,
                         precision="float32")
            spec.train(cfg, stop_at=stop)
            if stop is not None:
                spec.train(spec.config_from_run(tmp_path / name), resume=True)
            runs[name] = load_checkpoint(RunDir(tmp_path / name).last)["agent"]
    for key, value in runs["a"].items():
        assert torch.equal(value, runs["b"][key]), key  # compiled, cut and resumed: the same
        assert torch.allclose(value.float(), runs["eager"][key].float(), atol=1e-4), key
