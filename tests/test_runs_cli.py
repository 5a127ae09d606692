"""Training runs end to end: resume, run folder, checkpoints, bad input, the CLI and Ctrl-C."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import (
    BAD_STEP,
    INF_BOUNDS_ID,
    INF_OBS_ID,
    INF_REWARD_ID,
    NAN_BOUNDS_ID,
    NAN_OBS_ID,
    NAN_REWARD_ID,
    NO_RENDER_MODE_ID,
    assert_clean_error,
    run_cli,
    small_config,
)

import helmsman
import helmsman.training.checkpoints
from helmsman import load
from helmsman import train as api_train
from helmsman.algos.sac import SPEC as SAC
from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import load_checkpoint, save_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import RunDir, write_config


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    """Run in a scratch folder: MuJoCo writes MUJOCO_LOG.TXT into the working directory."""
    monkeypatch.chdir(tmp_path)


REQUIRED_METRICS = [
    "train/critic_loss", "train/alpha", "train/entropy", "train/log_std_mean",
    "train/saturation", "rollout/ep_return", "eval/return", "eval/action_jerk",
]


def without_time(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if not k.startswith("time/")}


def tb_scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(RunDir(run_dir).tb), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def assert_tb_matches_csv(run_dir: Path) -> None:
    csv = without_time(read_metrics(run_dir))
    tb = without_time(tb_scalars(run_dir))
    assert set(tb) == set(csv)
    for tag, rows in csv.items():
        assert [s for s, _ in tb[tag]] == [s for s, _ in rows], tag
        np.testing.assert_allclose(
            [v for _, v in tb[tag]], [v for _, v in rows], rtol=1e-6, atol=1e-6, err_msg=tag
        )


# -- resume equals an uninterrupted run -----------------------------------------------------------
_PAIRS: dict[tuple[str, int], tuple[Path, Path, dict]] = {}


def resume_pair(
    env: str, root: Path, cut: int = 300, tensorboard: bool = False
) -> tuple[Path, Path, dict]:
    """Run A: 600 steps straight. Run B: ``cut`` steps, then a resumed session to 600."""
    key = (env, cut)
    if key not in _PAIRS:
        a, b = root / f"{env}-a", root / f"{env}-b{cut}"
        if not a.exists():
            SAC.train(small_config(env, a, steps=600, tensorboard=tensorboard))
        first = SAC.train(small_config(env, b, steps=600, tensorboard=tensorboard), stop_at=cut)
        assert first.step == cut and first.interrupted
        ckpt = load_checkpoint(RunDir(b).last)
        second = SAC.train(SAC.config_from_run(b), resume=True)
        assert second.step == 600 and not second.interrupted
        _PAIRS[key] = (a, b, ckpt)
    return _PAIRS[key]


@pytest.fixture(scope="module")
def pairs_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("resume")


@pytest.mark.parametrize("env,cut", [
    ("Pendulum-v1", 300),
    ("HalfCheetah-v5", 300),
    ("Pendulum-v1", 250),  # between log rows, with updates under way: the accumulator is mid-sum
])
def test_resume_equals_uninterrupted(env, cut, pairs_root):
    a, b, ckpt = resume_pair(env, pairs_root, cut, tensorboard=env == "Pendulum-v1")
    assert ckpt["loop"]["step"] == cut
    assert (
        ckpt["envs"] is not None and len(ckpt["envs"]) == 1
    )  # the env itself was snapshotted mid-episode
    # Pendulum episodes are 200 steps, HalfCheetah ones 1000: the cut falls inside an episode
    assert ckpt["loop"]["ep_length"] == cut % {"Pendulum-v1": 200, "HalfCheetah-v5": 1000}[env] > 0
    if cut % 100:
        assert set(ckpt["accumulator"]["counts"].values()) == {cut % 100}
    ma, mb = without_time(read_metrics(a)), without_time(read_metrics(b))
    assert {"train/critic_loss", "eval/return"} <= set(ma)
    assert [s for s, _ in ma["eval/return"]] == [300, 600]
    assert ma == mb
    # the final networks are the same too
    la, lb = load_checkpoint(RunDir(a).last), load_checkpoint(RunDir(b).last)
    for k, v in la["agent"].items():
        assert torch.equal(v, lb["agent"][k]), k
    assert json.loads(RunDir(b).config.read_text())["config"]["steps"] == 600


def test_resumed_run_tensorboard_matches_csv(pairs_root):
    _, b, _ = resume_pair("Pendulum-v1", pairs_root, 300, tensorboard=True)
    assert_tb_matches_csv(b)


def test_python_api_is_exported():
    import helmsman.api

    assert helmsman.train is helmsman.api.train and helmsman.load is helmsman.api.load


# -- the run folder -------------------------------------------------------------------------------
def test_run_folder_contents(pendulum_run):
    run = RunDir(pendulum_run)
    payload = json.loads(run.config.read_text())
    assert payload["algo"] == "sac"
    assert payload["config"]["env"] == "Pendulum-v1"
    assert payload["config"]["steps"] == 400 and payload["config"]["hidden"] == [32, 32]
    assert run.metrics.read_text().splitlines()[0] == "step,wall_time,metric,value"
    metrics = read_metrics(pendulum_run)
    for name in REQUIRED_METRICS:
        assert metrics.get(name), name
    assert [s for s, _ in metrics["eval/return"]] == [300, 400]
    assert [s for s, _ in metrics["rollout/ep_return"]] == [200, 400]
    assert [s for s, _ in metrics["train/critic_loss"]] == [200, 300, 400]
    assert all(np.isfinite(v) for rows in metrics.values() for _, v in rows)
    assert list(run.tb.glob("events.out.tfevents.*"))
    assert run.last.is_file() and run.best.is_file()
    assert load_checkpoint(run.last, algo="sac", env_id="Pendulum-v1")["loop"]["step"] == 400


def test_tensorboard_events_match_the_csv(pendulum_run):
    tb = tb_scalars(pendulum_run)
    csv = read_metrics(pendulum_run)
    assert [s for s, _ in tb["eval/return"]] == [s for s, _ in csv["eval/return"]]
    np.testing.assert_allclose(
        [v for _, v in tb["eval/return"]], [v for _, v in csv["eval/return"]], rtol=1e-6
    )
    assert_tb_matches_csv(pendulum_run)


def test_save_load_gives_identical_actions(pendulum_trained, pendulum_run):
    obs = np.random.default_rng(0).normal(size=(64, 3)).astype(np.float32) * 2
    loaded = load(pendulum_run, "last")
    assert loaded.algo == "sac" and loaded.env_id == "Pendulum-v1" and loaded.step == 400
    np.testing.assert_array_equal(loaded.act(obs), pendulum_trained.act(obs))
    for o in obs[:5]:
        np.testing.assert_array_equal(loaded.act(o), pendulum_trained.act(o))
    torch.manual_seed(7)
    s1 = loaded.act(obs, deterministic=False)
    torch.manual_seed(7)
    s2 = pendulum_trained.act(obs, deterministic=False)
    np.testing.assert_array_equal(s1, s2)
    # the default checkpoint is the best evaluation
    evals = read_metrics(pendulum_run)["eval/return"]
    best_step = max(evals, key=lambda sv: sv[1])[0]
    assert load(pendulum_run).step == best_step
    result = loaded.evaluate(episodes=1)
    assert result["episodes"] == 1 and np.isfinite(result["mean_return"])


def test_api_train_returns_a_usable_run(pendulum_trained):
    assert pendulum_trained.step == 400 and not pendulum_trained.interrupted
    a = pendulum_trained.act(np.zeros(3))
    assert a.shape == (1,) and -2.0 <= a[0] <= 2.0


# -- checkpoints ----------------------------------------------------------------------------------
def test_checkpoint_write_is_atomic(pendulum_copy, monkeypatch):
    run = RunDir(pendulum_copy)
    before = run.last.read_bytes()
    before_best = run.best.read_bytes()

    def failing_save(obj, f, *args, **kwargs):
        f.write(b"half a checkpoint")
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(torch, "save", failing_save)
    assert helmsman.training.checkpoints.torch.save is failing_save
    with pytest.raises(OSError, match="simulated"):
        save_checkpoint(run.last, {"algo": "sac"})
    assert run.last.read_bytes() == before
    assert sorted(p.name for p in run.checkpoints.iterdir()) == ["best.pt", "last.pt"]

    # and from inside a training session: the old files survive the failed write, said in one
    # sentence
    with pytest.raises(
        HelmsmanError, match="could not write the checkpoint .*simulated.*previous one is intact"
    ):
        SAC.train(SAC.config_from_run(pendulum_copy, steps=500), resume=True)
    monkeypatch.undo()
    assert run.last.read_bytes() == before and run.best.read_bytes() == before_best
    assert sorted(p.name for p in run.checkpoints.iterdir()) == ["best.pt", "last.pt"]
    assert load_checkpoint(run.last)["loop"]["step"] == 400
    assert load(pendulum_copy, "last").step == 400


def test_training_into_an_existing_run_without_resume_raises(pendulum_copy):
    run = RunDir(pendulum_copy)
    before = {p.name: p.read_bytes() for p in [run.config, run.metrics, run.last]}
    with pytest.raises(HelmsmanError, match="already holds a run") as info:
        SAC.train(small_config("Pendulum-v1", pendulum_copy, steps=300))
    assert "--resume" in str(info.value)
    assert {p.name: p.read_bytes() for p in [run.config, run.metrics, run.last]} == before
    with pytest.raises(HelmsmanError, match="run_dir"):
        api_train("sac", "Pendulum-v1", resume=True)


def test_resume_extends_a_finished_run(pendulum_copy):
    old = read_metrics(pendulum_copy)
    result = SAC.train(SAC.config_from_run(pendulum_copy, steps=500), resume=True)
    assert result.step == 500 and not result.interrupted
    new = read_metrics(pendulum_copy)
    assert [s for s, _ in new["eval/return"]] == [300, 400, 500]
    for name, rows in old.items():  # history kept as it was
        assert new[name][: len(rows)] == rows, name


def write_checkpoint_variant(run_dir: Path, kind: str) -> None:
    last = RunDir(run_dir).last
    if kind == "missing":
        shutil.rmtree(RunDir(run_dir).checkpoints)
    elif kind == "truncated":
        data = last.read_bytes()
        last.write_bytes(data[: len(data) // 2])
    elif kind == "corrupt":
        last.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "other-algo":
        ckpt = torch.load(last, weights_only=True)
        ckpt["algo"] = "td3"
        torch.save(ckpt, last)
    if kind != "missing":
        RunDir(run_dir).best.unlink()  # so that load() and evaluate read last.pt


CHECKPOINT_ERRORS = {
    "missing": ["does not exist"],
    "truncated": ["corrupt or truncated"],
    "corrupt": ["corrupt or truncated"],
    "other-algo": ["td3"],
}


@pytest.mark.parametrize("kind", list(CHECKPOINT_ERRORS))
def test_bad_checkpoint_is_a_clear_error(pendulum_copy, kind):
    write_checkpoint_variant(pendulum_copy, kind)
    with pytest.raises(HelmsmanError) as info:
        load(pendulum_copy, "last")
    for word in CHECKPOINT_ERRORS[kind]:
        assert word in str(info.value)
    with pytest.raises(HelmsmanError) as info:
        SAC.train(SAC.config_from_run(pendulum_copy, steps=500), resume=True)
    for word in CHECKPOINT_ERRORS[kind]:
        assert word in str(info.value)
    if kind == "other-algo":
        assert "not 'sac'" in str(info.value)


def test_load_of_a_missing_folder_or_file(tmp_path):
    with pytest.raises(HelmsmanError, match="does not exist"):
        load(tmp_path / "nowhere")
    (tmp_path / "plain").mkdir()
    with pytest.raises(HelmsmanError, match="config.json"):
        load(tmp_path / "plain")


def test_checkpoint_from_another_env_is_refused_on_resume(pendulum_run, tmp_path):
    cheetah = tmp_path / "cheetah"
    run = RunDir(cheetah).create()
    write_config(run, "sac", small_config("HalfCheetah-v5", cheetah, steps=600))
    shutil.copy(RunDir(pendulum_run).last, run.last)
    with pytest.raises(HelmsmanError) as info:
        SAC.train(SAC.config_from_run(cheetah), resume=True)
    message = str(info.value)
    assert "Pendulum-v1" in message and "HalfCheetah-v5" in message


# -- bad input through the Python API -------------------------------------------------------------
@pytest.mark.parametrize("env_id,words", [
    ("CartPole-v1", ["Discrete(2)", "Box", "SAC"]),
    (INF_BOUNDS_ID, ["infinite", "ClipAction"]),
    (NAN_BOUNDS_ID, ["NaN"]),
    ("Pendulm-v1", ["unknown environment", "'Pendulum-v1'"]),
])
def test_unsuitable_env_is_a_clear_error(env_id, words, tmp_path):
    with pytest.raises(HelmsmanError) as info:
        SAC.train(small_config(env_id, tmp_path / "run", steps=300))
    for word in words:
        assert word in str(info.value), (word, str(info.value))
    assert not (tmp_path / "run").exists()  # no half-made run folder left behind


def test_env_without_render_mode_argument_trains(tmp_path):
    import gymnasium as gym

    from helmsman.training.envs import make_env

    gym.make(NO_RENDER_MODE_ID).close()  # Gymnasium itself is fine with it
    make_env(NO_RENDER_MODE_ID).close()
    result = SAC.train(
        small_config(NO_RENDER_MODE_ID, tmp_path / "run", steps=50, learning_starts=20,
                     batch_size=16, eval_every=50)
    )
    assert result.step == 50


def test_unknown_preset_and_setting():
    with pytest.raises(HelmsmanError, match="unknown preset 'foo'"):
        SAC.make_config("Pendulum-v1", "foo")
    with pytest.raises(HelmsmanError, match="stpes"):
        SAC.make_config("Pendulum-v1", None, stpes=3)
    with pytest.raises(HelmsmanError, match="unknown algorithm 'td4'"):
        api_train("td4", "Pendulum-v1", steps=10)


@pytest.mark.parametrize("env_id,what", [
    (NAN_OBS_ID, "observation"), (INF_OBS_ID, "observation"),
    (NAN_REWARD_ID, "reward"), (INF_REWARD_ID, "reward"),
])
def test_non_finite_env_output_stops_with_a_checkpoint(env_id, what, tmp_path):
    run_dir = tmp_path / "run"
    cfg = small_config(env_id, run_dir, steps=200, learning_starts=20, batch_size=16, log_every=10)
    with pytest.raises(HelmsmanError) as info:
        SAC.train(cfg)
    message = str(info.value)
    assert what in message and f"step {BAD_STEP}" in message and env_id in message
    ckpt = load_checkpoint(RunDir(run_dir).last, algo="sac", env_id=env_id)
    assert ckpt["loop"]["step"] == BAD_STEP - 1
    assert torch.isfinite(ckpt["loop"]["obs"]).all()
    assert ckpt["buffer"]["size"] == BAD_STEP - 1
    assert (
        torch.isfinite(ckpt["buffer"]["next_obs"]).all()
        and torch.isfinite(ckpt["buffer"]["reward"]).all()
    )
    assert load(run_dir, "last").step == BAD_STEP - 1
    assert max(s for rows in read_metrics(run_dir).values() for s, _ in rows) <= BAD_STEP - 1


# -- the CLI --------------------------------------------------------------------------------------
TRAIN_FLAGS = [
    "--steps",
    "300",
    "--learning-starts",
    "100",
    "--eval-every",
    "300",
    "--eval-episodes",
    "1",
    "--hidden",
    "32",
    "32",
    "--batch-size",
    "32",
    "--no-progress",
]


@pytest.fixture(scope="module")
def cli_errors(
    pendulum_run, tmp_path_factory
) -> dict[str, tuple[subprocess.CompletedProcess, Path]]:
    """Every bad-input CLI call, run a few at a time (they are independent)."""
    root = tmp_path_factory.mktemp("cli-errors")
    for kind in CHECKPOINT_ERRORS:
        shutil.copytree(pendulum_run, root / kind)
        write_checkpoint_variant(root / kind, kind)
    cases = {
        "discrete": (
            ["train", "sac", "--env", "CartPole-v1", "--run-dir", "r1", *TRAIN_FLAGS],
            False,
        ),
        "unknown-env": (
            ["train", "sac", "--env", "Pendulm-v1", "--run-dir", "r2", *TRAIN_FLAGS],
            False,
        ),
        "unknown-flag": (["train", "sac", "--env", "Pendulum-v1", "--stpes", "3"], False),
        "unknown-preset": (["train", "sac", "--env", "Pendulum-v1", "--preset", "foo"], False),
        "inf-bounds": (
            ["train", "sac", "--env", INF_BOUNDS_ID, "--run-dir", "r3", *TRAIN_FLAGS],
            True,
        ),
        "nan-bounds": (
            ["train", "sac", "--env", NAN_BOUNDS_ID, "--run-dir", "r4", *TRAIN_FLAGS],
            True,
        ),
        "nan-obs": (
            [
                "train",
                "sac",
                "--env",
                NAN_OBS_ID,
                "--run-dir",
                "nan-obs",
                "--steps",
                "200",
                "--learning-starts",
                "20",
                "--batch-size",
                "16",
                "--hidden",
                "32",
                "32",
                "--no-progress",
                "--no-tensorboard",
            ],
            True,
        ),
        "no-folder": (["evaluate", str(root / "nowhere"), "--episodes", "1"], False),
        "resume-missing": (["train", "--resume", str(root / "missing"), "--no-progress"], False),
        **{
            f"evaluate-{kind}": (
                ["evaluate", str(root / kind), "--checkpoint", "last", "--episodes", "1"],
                False,
            )
            for kind in CHECKPOINT_ERRORS
        },
        "resume-truncated": (
            ["train", "--resume", str(root / "truncated"), "--steps", "500", "--no-progress"],
            False,
        ),
    }
    def call(item):
        name, (args, test_envs) = item
        return name, (run_cli(*args, cwd=root, test_envs=test_envs, timeout=180), root)

    with ThreadPoolExecutor(max_workers=4) as pool:  # independent processes; bounded memory
        results = dict(pool.map(call, cases.items()))
    return results


CLI_ERRORS = {
    "discrete": (1, ["Box", "Discrete(2)"]),
    "unknown-env": (1, ["unknown environment", "'Pendulum-v1'"]),
    "unknown-flag": (2, ["--stpes"]),
    "unknown-preset": (1, ["unknown preset 'foo'"]),
    "inf-bounds": (1, ["infinite"]),
    "nan-bounds": (1, ["NaN"]),
    "nan-obs": (1, ["observation", f"step {BAD_STEP}", "checkpoint"]),
    "no-folder": (1, ["does not exist"]),
    "resume-missing": (1, ["does not exist"]),
    "evaluate-missing": (1, ["does not exist"]),
    "evaluate-truncated": (1, ["corrupt or truncated"]),
    "evaluate-corrupt": (1, ["corrupt or truncated"]),
    "evaluate-other-algo": (1, ["td3"]),
    "resume-truncated": (1, ["corrupt or truncated"]),
}


@pytest.mark.parametrize("name", list(CLI_ERRORS))
def test_cli_bad_input_is_one_clean_message(cli_errors, name):
    proc, root = cli_errors[name]
    code, words = CLI_ERRORS[name]
    assert_clean_error(proc, *words, code=code)
    if code == 1:
        assert proc.stderr.startswith("error: ")
    if name in ("discrete", "unknown-env", "inf-bounds", "nan-bounds"):
        assert not any((root / d).exists() for d in ("r1", "r2", "r3", "r4"))
    if name == "nan-obs":
        assert load_checkpoint(RunDir(root / "nan-obs").last)["loop"]["step"] == BAD_STEP - 1


def test_cli_train_evaluate_resume(tmp_path):
    run_dir = tmp_path / "run"
    proc = run_cli("train", "sac", "--env", "Pendulum-v1", *TRAIN_FLAGS, "--run-dir", str(run_dir),
                   cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert load_checkpoint(RunDir(run_dir).last)["loop"]["step"] == 300
    cfg = json.loads(RunDir(run_dir).config.read_text())["config"]
    assert (cfg["steps"], cfg["batch_size"], cfg["hidden"], cfg["learning_starts"]) == (
        300,
        32,
        [32, 32],
        100,
    )
    assert cfg["actor_lr"] == 1e-3  # the pendulum preset, under the flags

    proc = run_cli("evaluate", str(run_dir), "--episodes", "2", "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    assert len(lines) == 1
    result = json.loads(lines[0])
    assert result["episodes"] == 2 and len(result["returns"]) == 2
    assert result["mean_return"] == pytest.approx(np.mean(result["returns"]))
    assert result["std_return"] == pytest.approx(np.std(result["returns"]))
    assert result["algo"] == "sac" and result["env_id"] == "Pendulum-v1"

    before = read_metrics(run_dir)
    proc = run_cli(
        "train", "--resume", str(run_dir), "--steps", "400", "--no-progress", cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    after = read_metrics(run_dir)
    assert any(s == 400 for s, _ in after["eval/return"])
    assert max(s for rows in after.values() for s, _ in rows) == 400
    for name, rows in before.items():
        assert after[name][: len(rows)] == rows
    assert load_checkpoint(RunDir(run_dir).last)["loop"]["step"] == 400


CTRL_C_FLAGS = {
    "sac": ["--learning-starts", "100", "--batch-size", "32"],
    "ppo": ["--n-steps", "64", "--batch-size", "32", "--n-epochs", "2", "--num-envs", "2"],
}


@pytest.mark.parametrize("algo", sorted(CTRL_C_FLAGS))
def test_cli_ctrl_c_checkpoints_and_resumes(tmp_path, algo):
    run_dir = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "helmsman.tools.cli",
        "train",
        algo,
        "--env",
        "Pendulum-v1",
        "--steps",
        "100000",
        "--eval-every",
        "100000",
        "--eval-episodes",
        "1",
        "--log-every",
        "100",
        "--hidden",
        "32",
        "32",
        "--run-dir",
        str(run_dir),
        "--no-progress",
        "--no-tensorboard",
        *CTRL_C_FLAGS[algo],
    ]
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    metrics = RunDir(run_dir).metrics
    deadline = time.monotonic() + 90
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if metrics.is_file() and "rollout/ep_return" in metrics.read_text():
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert f"helmsman train --resume {run_dir}" in err
    step = load_checkpoint(RunDir(run_dir).last)["loop"]["step"]
    assert 200 <= step < 100_000
    assert f"Stopped at step {step:,}" in err

    done = run_cli(
        "train", "--resume", str(run_dir), "--steps", str(step + 128), "--no-progress", cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    assert f"for {step + 128:,} steps" in done.stdout
    assert load_checkpoint(RunDir(run_dir).last)["loop"]["step"] == step + 128
    assert read_metrics(run_dir)["eval/return"][-1][0] == step + 128


def test_load_refuses_a_checkpoint_from_another_env(tmp_path):
    # A Pendulum checkpoint copied into a HalfCheetah run folder must not evaluate silently.
    from helmsman.errors import HelmsmanError

    pend = tmp_path / "pend"
    helmsman.train("sac", "Pendulum-v1", steps=50, run_dir=str(pend), learning_starts=10,
                   hidden=(8,), batch_size=8, eval_every=50, eval_episodes=1, tensorboard=False)
    cheetah = tmp_path / "cheetah"
    helmsman.train("sac", "HalfCheetah-v5", steps=20, run_dir=str(cheetah), learning_starts=10,
                   hidden=(8,), batch_size=8, eval_every=10**6, eval_episodes=1, tensorboard=False)
    shutil.copy(pend / "checkpoints" / "last.pt", cheetah / "checkpoints" / "last.pt")
    with pytest.raises(HelmsmanError, match="Pendulum-v1"):
        helmsman.load(cheetah, "last")
