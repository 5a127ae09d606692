"""Policy export (:mod:`helmsman.tools.export`): ONNX and TorchScript files against the Python
policy."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import assert_clean_error, run_cli
from torch import nn

import helmsman
from helmsman.core.filters import ActionFilter, parse_filter
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.tools.export import (
    DeployedPolicy,
    default_path,
    export_onnx,
    export_policy,
    export_torchscript,
    load_exported,
    sample_filter_inputs,
    sample_observations,
    sidecar_path,
)
from helmsman.training.evaluation import evaluate_policy

ASYM_ID = "HelmsmanTestAsymmetric-v0"
LOW = np.array([-1.0, 0.5], np.float32)  # asymmetric about 0, and different per dimension
HIGH = np.array([3.0, 2.0], np.float32)
TOL = 1e-5

# TorchScript is deprecated in recent torch, but it is what LibTorch loads.
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")


class AsymmetricEnv(gym.Env):
    """A 2-D action task with asymmetric bounds; observations 0-1 are bounded, 2-3 are not and sit
    far from zero (so observation normalization matters)."""

    def __init__(self, render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(np.array([-1, -1, -np.inf, -np.inf], np.float32),
                                                np.array([1, 1, np.inf, np.inf], np.float32))
        self.action_space = gym.spaces.Box(LOW, HIGH)
        self.state = np.zeros(2)

    def _obs(self) -> np.ndarray:
        return np.concatenate([np.tanh(self.state), 5.0 * self.state + [20.0, -7.0]]).astype(
            np.float32
        )

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-1.0, 1.0, 2)
        return self._obs(), {}

    def step(self, action):
        unit = (np.asarray(action, np.float64) - (HIGH + LOW) / 2) / ((HIGH - LOW) / 2)
        self.state = 0.9 * self.state + 0.1 * unit
        return self._obs(), -float(np.square(self.state).sum()), False, False, {}


if ASYM_ID not in gym.registry:
    gym.register(id=ASYM_ID, entry_point=AsymmetricEnv, max_episode_steps=50)


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Tiny SAC, PPO and Beta-policy PPO runs (PPO with observation normalization) on the
    asymmetric env."""
    root = tmp_path_factory.mktemp("export")
    common = dict(preset=None, progress=False, tensorboard=False, eval_episodes=1, threads=1)
    sac = helmsman.train("sac", ASYM_ID, steps=300, learning_starts=100, hidden=(32, 32),
                         eval_every=300, run_dir=str(root / "sac"), **common)
    ppo = helmsman.train("ppo", ASYM_ID, steps=256, n_steps=64, hidden=(32, 32), norm_obs=True,
                         eval_every=256, run_dir=str(root / "ppo"), **common)
    ppo_beta = helmsman.train("ppo", ASYM_ID, steps=256, n_steps=64, hidden=(32, 32), norm_obs=True,
                              dist="beta", eval_every=256, run_dir=str(root / "ppo-beta"), **common)
    return {"sac": Path(sac.run_dir), "ppo": Path(ppo.run_dir), "ppo-beta": Path(ppo_beta.run_dir)}


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory) -> Path:
    """A tiny TD3 run on Pendulum-v1 trained with --action-filter ratelimit:0.05 (stored in its
    config)."""
    root = tmp_path_factory.mktemp("export-filter")
    run = helmsman.train("td3", "Pendulum-v1", steps=200, run_dir=str(root / "td3"),
                         action_filter="ratelimit:0.05", preset=None, learning_starts=50,
                         hidden=(16, 16), batch_size=32, eval_every=200, eval_episodes=1,
                         tensorboard=False, threads=1, progress=False)
    return Path(run.run_dir)


def independent_runner(path: Path, fmt: str):
    """The exported file as a deployment would load it (not through helmsman.tools.export)."""
    if fmt == "onnx":
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        assert [i.name for i in session.get_inputs()] == ["obs"]
        assert [o.name for o in session.get_outputs()] == ["action"]
        return lambda obs: session.run(None, {"obs": obs})[0]
    loaded = torch.jit.load(str(path))
    return lambda obs: loaded(torch.from_numpy(obs)).detach().numpy()


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
@pytest.mark.parametrize("algo", ["sac", "ppo", "ppo-beta"])
def test_export_matches_python_policy(runs, algo, fmt, tmp_path):
    out = tmp_path / f"{algo}.{fmt}"
    result = export_policy(runs[algo], fmt, out=out, checkpoint="last")
    assert result.ok and result.path == out and out.stat().st_size > 0
    assert result.max_abs_diff < TOL and result.in_bounds

    policy = helmsman.load(runs[algo], "last").policy
    space = AsymmetricEnv().observation_space
    obs = sample_observations(
        space, policy, 256, seed=1
    )  # a different batch than the export's check
    extreme = obs[-64:]
    assert (np.abs(extreme[:, 2:]) == 1e6).all() and (np.abs(extreme[:, :2]) == 1.0).all()
    run = independent_runner(out, fmt)
    exported = run(obs)
    with torch.no_grad():
        reference = policy.deterministic_action(torch.from_numpy(obs)).numpy()
    diff = float(np.abs(exported - reference).max())
    print(f"{algo} {fmt}: max |exported - Python| = {diff:.3g} on 256 observations")
    assert exported.shape == (256, 2) and exported.dtype == np.float32
    assert diff < TOL
    assert ((exported >= LOW) & (exported <= HIGH)).all()
    if algo == "sac":  # tanh saturates on the huge observations: actions sit on the bounds
        on_bound = np.isclose(exported[-64:], LOW, atol=1e-6) | np.isclose(
            exported[-64:], HIGH, atol=1e-6
        )
        assert on_bound.mean() > 0.5
    else:  # the normalizer is baked in: it clips huge observations to +-10 standard deviations
        assert policy.obs_norm.enabled and abs(float(policy.obs_norm.mean[2]) - 20.0) < 10.0
    if (
        algo == "ppo-beta"
    ):  # the Beta's mean lies strictly inside the bounds, even on extreme inputs
        assert type(policy).__name__ == "BetaActor"
        assert ((exported > LOW) & (exported < HIGH)).all()
    for batch in (1, 37):  # the batch axis is dynamic
        assert run(obs[:batch]).shape == (batch, 2)
        np.testing.assert_allclose(run(obs[:batch]), reference[:batch], rtol=0, atol=TOL)


def test_default_path_and_sidecar(runs):
    result = export_policy(runs["ppo"], "onnx")
    assert (
        result.path == default_path(runs["ppo"], "onnx") == runs["ppo"] / "export" / "policy.onnx"
    )
    # one self-contained file (no external .data weights) and its contract
    assert sorted(p.name for p in result.path.parent.iterdir()) == [
        "policy.onnx",
        "policy.onnx.json",
    ]
    contract = json.loads(sidecar_path(result.path).read_text())
    assert contract["obs_dim"] == 4 and contract["action_dim"] == 2
    assert contract["low"] == LOW.tolist() and contract["high"] == HIGH.tolist()
    assert (
        contract["env_id"] == ASYM_ID and contract["algo"] == "ppo" and contract["format"] == "onnx"
    )
    assert contract["input"]["name"] == "obs" and contract["output"]["name"] == "action"
    assert contract["input"]["shape"] == ["batch", 4] and contract["obs_normalization"] is True
    # a run trained without --action-filter exports the bare policy by default
    assert contract["action_filter"] is None
    assert contract["inputs"] == [contract["input"]] and contract["outputs"] == [contract["output"]]
    assert contract["check"]["max_abs_diff"] < TOL and contract["check"]["in_bounds"] is True


class GridPolicy(nn.Module):
    """What a DQN-grid policy looks like to export: an argmax over per-dimension action grids."""

    def __init__(self) -> None:
        super().__init__()
        self.q = nn.Linear(4, 2 * 5)
        self.register_buffer(
            "grid", torch.stack([torch.linspace(-1, 3, 5), torch.linspace(0.5, 2, 5)])
        )

    def deterministic_action(self, obs: torch.Tensor) -> torch.Tensor:
        q = self.q(obs).view(obs.shape[0], 2, 5)  # [B, A, bins]
        index = q.argmax(-1, keepdim=True)  # [B, A, 1]
        return torch.gather(self.grid.expand(obs.shape[0], 2, 5), 2, index).squeeze(-1)


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_argmax_gather_policy_exports(fmt, tmp_path):
    torch.manual_seed(0)
    policy = GridPolicy().eval()
    module = DeployedPolicy(policy, LOW, HIGH).eval()
    obs = sample_observations(AsymmetricEnv().observation_space, policy, 64)
    path = tmp_path / f"grid.{fmt}"
    (export_onnx if fmt == "onnx" else export_torchscript)(module, torch.from_numpy(obs[:4]), path)
    with torch.no_grad():
        reference = policy.deterministic_action(torch.from_numpy(obs)).numpy()
    run = load_exported(path, fmt)
    np.testing.assert_array_equal(run(obs), reference)
    assert run(obs[:1]).shape == (1, 2)


def test_missing_onnx_names_the_extra(runs, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # `import onnxruntime` now fails
    with pytest.raises(HelmsmanError, match=r"helmsman\[export\]"):
        export_policy(runs["sac"], "onnx")


def test_cli_export(runs, tmp_path, capsys):
    out = tmp_path / "cli" / "policy.pt"
    assert main(["export", str(runs["sac"]), "--format", "torchscript", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "max |exported - Python|" in printed and "inside [low, high]" in printed
    assert out.exists() and sidecar_path(out).exists()
    assert main(["export", str(tmp_path / "no-such-run")]) == 1
    assert main(["export", str(runs["sac"]), "--out", str(tmp_path)]) == 1  # a folder, not a file
    assert "is a folder" in capsys.readouterr().err


def test_cli_missing_run_dir_is_one_line(tmp_path):
    proc = run_cli("export", str(tmp_path / "missing"), "--format", "onnx")
    assert_clean_error(proc, "does not exist", code=1)
    assert len(proc.stderr.strip().splitlines()) == 1


# -- deployment filters in the graph ---------------------------------------------------------------


def filtered_runner(path: Path, fmt: str):
    """A filtered export as a deployment would load it: (obs, prev_action, episode_start) ->
    (action, raw_action)."""
    if fmt == "onnx":
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        assert [i.name for i in session.get_inputs()] == ["obs", "prev_action", "episode_start"]
        assert [o.name for o in session.get_outputs()] == ["action", "raw_action"]
        return lambda obs, prev, start: tuple(
            session.run(None, {"obs": obs, "prev_action": prev, "episode_start": start})
        )
    loaded = torch.jit.load(str(path))
    return lambda obs, prev, start: tuple(
        t.detach().numpy() for t in loaded(*(torch.from_numpy(x) for x in (obs, prev, start)))
    )


@pytest.mark.parametrize(
    ("fmt", "spec"),
    [("onnx", "ratelimit:0.1"), ("torchscript", "ratelimit:0.1"), ("torchscript", "lowpass:0.3")],
)
def test_filtered_export_matches_a_float64_filter_on_asymmetric_bounds(runs, fmt, spec, tmp_path):
    out = tmp_path / f"filtered.{fmt}"
    result = export_policy(runs["sac"], fmt, out=out, checkpoint="last", action_filter=spec)
    assert result.ok and result.action_filter == spec
    contract = json.loads(sidecar_path(out).read_text())
    assert contract["action_filter"]["spec"] == spec and contract["check"]["max_abs_diff"] < TOL
    assert [t["name"] for t in contract["inputs"]] == ["obs", "prev_action", "episode_start"]
    assert [t["name"] for t in contract["outputs"]] == ["action", "raw_action"]

    policy = helmsman.load(runs["sac"], "last").policy
    obs = sample_observations(
        AsymmetricEnv().observation_space, policy, 256, seed=1
    )  # not the export's batch
    with torch.no_grad():
        raw = policy.deterministic_action(torch.from_numpy(obs)).numpy()
    prev, start = sample_filter_inputs(gym.spaces.Box(LOW, HIGH), raw, seed=1)
    at_bounds = ((prev == LOW) | (prev == HIGH)).all(axis=1)
    assert at_bounds.sum() >= 60 and start.sum() == 64

    # the reference, computed here in float64 on the [-1, 1] scale as filters.py documents it
    loc, scale = (HIGH.astype(np.float64) + LOW) / 2, (HIGH.astype(np.float64) - LOW) / 2
    kind, value = parse_filter(spec)
    u, p = (raw - loc) / scale, (prev - loc) / scale
    y = value * u + (1 - value) * p if kind == "lowpass" else p + np.clip(u - p, -value, value)
    want = np.where(start > 0.5, raw, np.clip(loc + scale * y, LOW, HIGH))

    action, raw_action = filtered_runner(out, fmt)(obs, prev, start)
    assert action.shape == raw_action.shape == (256, 2) and action.dtype == np.float32
    np.testing.assert_allclose(raw_action, raw, rtol=0, atol=TOL)
    np.testing.assert_allclose(action, want, rtol=0, atol=TOL)
    assert ((action >= LOW) & (action <= HIGH)).all()
    np.testing.assert_array_equal(
        action[start[:, 0] > 0.5], raw_action[start[:, 0] > 0.5]
    )  # a start passes as is
    moved = np.abs((action - prev) / scale)[start[:, 0] < 0.5]
    if kind == "ratelimit":
        assert (
            moved.max() <= value + 1e-5 and np.isclose(moved, value, atol=1e-5).mean() > 0.3
        )  # the limit binds
    else:
        assert np.abs(action - raw)[start[:, 0] < 0.5].max() > 0.1  # the low-pass holds back
    for batch in (1, 37):  # the batch axis is dynamic on all three inputs
        got = load_exported(out, fmt)(obs[:batch], prev[:batch], start[:batch])
        np.testing.assert_allclose(got, want[:batch], rtol=0, atol=TOL)


class ActionLog(gym.Wrapper):
    """Keeps every action the env below it receives."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.seen: list[np.ndarray] = []

    def step(self, action):
        self.seen.append(np.array(action, np.float32))
        return self.env.step(action)


@pytest.mark.parametrize("spec", [None, "lowpass:0.3"])  # None: the run's own ratelimit:0.05
def test_an_onnx_filter_fed_its_own_output_rolls_an_episode_like_the_action_filter(
    pendulum, spec, tmp_path
):
    out = tmp_path / "policy.onnx"
    result = export_policy(pendulum, "onnx", out=out, action_filter=spec)
    used = spec or "ratelimit:0.05"
    assert result.ok and result.action_filter == used
    assert json.loads(sidecar_path(out).read_text())["action_filter"]["spec"] == used

    # evaluate's rollout, through the ActionFilter wrapper, recording what Pendulum received
    policy = helmsman.load(pendulum).policy
    logged = ActionLog(gym.make("Pendulum-v1"))
    evaluated = evaluate_policy(policy, ActionFilter(logged, used), episodes=1, seed=0)
    want = np.array(logged.seen)

    # the exported graph alone on the bare env, as the contract says: its own output fed back
    run = filtered_runner(out, "onnx")
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    prev, start = np.zeros((1, 1), np.float32), np.ones((1, 1), np.float32)
    got, raws, total, done = [], [], 0.0, False
    while not done:
        action, raw = run(obs[None].astype(np.float32), prev, start)
        obs, reward, terminated, truncated, _ = env.step(action[0])
        got.append(action[0])
        raws.append(raw[0])
        total += float(reward)
        prev, start, done = action, np.zeros((1, 1), np.float32), terminated or truncated
    got, raws = np.array(got), np.array(raws)
    assert got.shape == want.shape == (200, 1)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)  # step by step
    assert abs(total - evaluated["mean_return"]) < 1e-3
    assert (
        got[0] == raws[0] and np.abs(got - raws).max() > 0.05
    )  # the first step passes; then the filter acts
    if used.startswith("ratelimit"):
        assert (
            np.abs(np.diff(got[:, 0])).max() <= 0.05 * 2.0 + 1e-5
        )  # MAX_DELTA times Pendulum's half-range


def test_export_action_filter_none_exports_the_bare_policy(pendulum, tmp_path):
    out = tmp_path / "bare.pt"
    result = export_policy(pendulum, "torchscript", out=out, action_filter="none")
    contract = json.loads(sidecar_path(out).read_text())
    assert result.ok and result.action_filter == "" and contract["action_filter"] is None
    assert [t["name"] for t in contract["inputs"]] == ["obs"]
    obs = np.zeros((3, 3), np.float32)
    with torch.no_grad():
        policy = helmsman.load(pendulum).policy
        np.testing.assert_allclose(load_exported(out, "torchscript")(obs),
                                   policy.deterministic_action(torch.from_numpy(obs)).numpy(),
                                   rtol=0, atol=TOL)


def test_cli_export_action_filter(pendulum, tmp_path, capsys):
    out = tmp_path / "f.pt"
    argv = ["export", str(pendulum), "--format", "torchscript", "--out", str(out)]
    assert main([*argv, "--action-filter", "lowpass:0.5"]) == 0
    printed = capsys.readouterr().out
    assert "with the action filter lowpass:0.5" in printed and "prev_action" in printed
    assert "max |exported - Python|" in printed and "inside [low, high]" in printed
    assert main(argv) == 0 and "ratelimit:0.05" in capsys.readouterr().out  # the run's own
    assert main([*argv, "--action-filter", "lowpass:2"]) == 1
    err = capsys.readouterr().err
    assert "ALPHA must lie in (0, 1]" in err and len(err.strip().splitlines()) == 1


def test_a_path_that_cannot_be_written_is_named(runs, tmp_path, monkeypatch, capsys):
    """Issue 42, item 12: the advice names the path and its fix, not the other --format."""
    from helmsman.tools import export as export_module

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    out = blocker / "policy.pt"  # its folder would have to be made inside a file
    assert main(["export", str(runs["sac"]), "--format", "torchscript", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"cannot make the folder {str(blocker)!r} for the export" in err
    assert "give --out a file in a folder you can write" in err and "--format" not in err
    assert blocker.read_text() == "not a folder"

    def unwritable(module, example, path):
        denied = PermissionError(13, "Permission denied")
        raise RuntimeError("the exporter could not save") from denied

    monkeypatch.setattr(export_module, "export_torchscript", unwritable)
    target = tmp_path / "ro" / "policy.pt"
    assert main(["export", str(runs["sac"]), "--format", "torchscript", "--out", str(target)]) == 1
    err = capsys.readouterr().err
    assert f"cannot write the export to {str(target)!r} (Permission denied)" in err
    assert "try the other --format" not in err
