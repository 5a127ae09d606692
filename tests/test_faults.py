"""Faults a careless or hostile user causes, as tests that could fail: two processes on one run
folder, kill -9 and SIGTERM, write limits, folders that are files, damaged and foreign files,
poisoned env snapshots, and the numerics found by comparing with Stable-Baselines3 and torch."""

from __future__ import annotations

import csv
import io
import json
import os
import pickle
import resource
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import SMALL, assert_clean_error, run_cli, small_config

import helmsman
from helmsman.algos import ALGORITHMS
from helmsman.core.distributions import DiagGaussian
from helmsman.core.nets import SquashedGaussianActor
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.tools.report import report
from helmsman.tools.sweep import run_trial
from helmsman.training.checkpoints import load_checkpoint, save_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import RunDir

SAC = ALGORITHMS["sac"]
# A CLI run small enough to start in a few seconds, with a checkpoint every 100 steps.
CLI_RUN = [
    "--env",
    "Pendulum-v1",
    "--preset",
    "none",
    "--learning-starts",
    "100",
    "--hidden",
    "16",
    "16",
    "--batch-size",
    "32",
    "--buffer-size",
    "2000",
    "--eval-every",
    "200",
    "--eval-episodes",
    "1",
    "--log-every",
    "50",
    "--checkpoint-every",
    "100",
    "--no-progress",
    "--no-tensorboard",
    "--threads",
    "1",
]


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def cli_process(*args: str, preexec=None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "helmsman.tools.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=preexec)


def wait_for(predicate, timeout: float = 60.0) -> None:
    t0 = time.time()
    while not predicate():
        if time.time() - t0 > timeout:
            raise AssertionError("timed out")
        time.sleep(0.05)


def metric_rows(run_dir: Path) -> list[tuple[str, str, str]]:
    """``(step, metric, value)`` rows without wall times and speeds: what must match exactly."""
    with RunDir(run_dir).metrics.open(newline="") as f:
        return [
            (r["step"], r["metric"], r["value"])
            for r in csv.DictReader(f)
            if not r["metric"].startswith("time/")
        ]


# -- one process per run folder
# ---------------------------------------------------------------------
def test_a_second_process_on_a_run_folder_is_refused_and_sigterm_checkpoints(tmp_path):
    run = RunDir(tmp_path / "run")
    first = cli_process("train", "sac", *CLI_RUN, "--steps", "100000", "--run-dir", str(run.path))
    try:
        wait_for(lambda: run.last.exists())  # a checkpoint: the first process is well under way
        assert run.lock.read_text() == str(first.pid)
        for second in (
            run_cli("train", "td3", *CLI_RUN, "--steps", "300", "--run-dir", str(run.path)),
            run_cli("train", "--resume", str(run.path), "--no-progress"),
        ):
            assert_clean_error(second, "in use by another helmsman process", f"pid {first.pid}")
        first.send_signal(signal.SIGTERM)  # what schedulers, timeout, Docker and Ray send
        out, err = first.communicate(timeout=60)
    finally:
        first.kill()
    assert first.returncode == 130, err
    assert "Traceback" not in err and f"helmsman train --resume {run.path}" in err
    ckpt = load_checkpoint(run.last)
    steps = [int(s) for s, _, _ in metric_rows(run.path)]
    assert ckpt["loop"]["step"] >= max(steps)  # the final checkpoint covers every logged row
    # the lock went with the process: the run resumes
    resumed = run_cli("train", "--resume", str(run.path), "--steps", str(ckpt["loop"]["step"] + 50),
                      "--no-progress")
    assert resumed.returncode == 0, resumed.stderr


def test_kill_9_at_random_moments_then_resume_equals_an_uninterrupted_run(tmp_path):
    steps = 600
    straight = run_cli(
        "train", "sac", *CLI_RUN, "--steps", str(steps), "--run-dir", str(tmp_path / "a")
    )
    assert straight.returncode == 0, straight.stderr
    b = RunDir(tmp_path / "b")
    rng = np.random.default_rng(0)
    proc = cli_process("train", "sac", *CLI_RUN, "--steps", str(steps), "--run-dir", str(b.path))
    for _ in range(2):
        wait_for(lambda p=proc: b.last.exists() or p.poll() is not None)
        time.sleep(float(rng.uniform(0.0, 1.5)))
        proc.kill()
        proc.wait()
        if b.last.exists():
            proc = cli_process("train", "--resume", str(b.path), "--no-progress")
    proc.wait(timeout=120)
    while load_checkpoint(b.last)["loop"]["step"] < steps:  # killed at the end: resume once more
        assert run_cli("train", "--resume", str(b.path), "--no-progress").returncode == 0
    assert metric_rows(tmp_path / "a") == metric_rows(b.path)
    assert not list(b.checkpoints.glob(".*.tmp"))  # orphans of killed writes are cleared on resume


# -- write limits: nothing is lost
# ------------------------------------------------------------------
def file_size_limit(n_bytes: int):
    def preexec() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (n_bytes, n_bytes))

    return preexec


def test_a_file_size_limit_during_a_checkpoint_or_the_metrics_rewrite_loses_nothing(tmp_path):
    run = RunDir(tmp_path / "run")
    first = run_cli("train", "sac", *CLI_RUN, "--steps", "200", "--run-dir", str(run.path))
    assert first.returncode == 0, first.stderr
    last, metrics = run.last.read_bytes(), run.metrics.read_bytes()
    # A limit above metrics.csv but below a checkpoint: the resume fails at its first checkpoint.
    limit = (len(metrics) + len(last)) // 2
    assert len(metrics) * 2 < limit < len(last)
    proc = cli_process("train", "--resume", str(run.path), "--steps", "400", "--no-progress",
                       preexec=file_size_limit(limit))
    _, err = proc.communicate(timeout=120)
    assert (
        proc.returncode == 1 and "Traceback" not in err and "could not write the checkpoint" in err
    ), err
    assert "previous one is intact" in err
    assert run.last.read_bytes() == last  # the previous checkpoint, untouched
    assert not list(run.checkpoints.glob(".*.tmp"))
    # A limit below metrics.csv: the rewrite on resume fails and the file is kept whole (with the
    # rows the failed session logged past the checkpoint, which the next resume drops).
    metrics = run.metrics.read_bytes()
    proc = cli_process("train", "--resume", str(run.path), "--steps", "400", "--no-progress",
                       preexec=file_size_limit(len(metrics) // 2))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "Traceback" not in err and "file-size limit" in err, err
    assert run.metrics.read_bytes() == metrics
    # and with no limit the run goes on from the intact checkpoint
    assert (
        run_cli("train", "--resume", str(run.path), "--steps", "400", "--no-progress").returncode
        == 0
    )
    assert load_checkpoint(run.last)["loop"]["step"] == 400
    evals = [int(s) for s, m, _ in metric_rows(run.path) if m == "eval/return"]
    assert evals == [200, 400]  # nothing logged twice, nothing lost


def test_a_row_cut_mid_number_is_dropped_on_resume_and_skipped_by_readers(pendulum_copy, tmp_path):
    with RunDir(pendulum_copy).metrics.open("a") as f:
        f.write("399,12.5,train/critic_loss,0.12")  # cut mid-row: no newline, and ...
        f.write("\n3")  # ... a row with one field
    assert "train/critic_loss" in read_metrics(pendulum_copy)  # readers skip what they cannot read
    SAC.train(SAC.config_from_run(pendulum_copy, steps=450), resume=True)
    with RunDir(pendulum_copy).metrics.open(newline="") as f:
        rows = list(csv.reader(f))[1:]
    assert all(len(r) == 4 for r in rows) and ["3"] not in rows


# -- folders and files that are not what they should be
# ---------------------------------------------
def test_run_dir_naming_a_file_is_refused_before_anything_is_written(tmp_path):
    (tmp_path / "taken").write_text("mine")
    result = run_cli(
        "train", "sac", *CLI_RUN, "--steps", "10", "--run-dir", str(tmp_path / "taken")
    )
    assert_clean_error(result, "is a file, not a folder")
    assert (tmp_path / "taken").read_text() == "mine"
    result = run_cli(
        "train", "sac", *CLI_RUN, "--steps", "10", "--run-dir", str(tmp_path / "taken" / "run")
    )
    assert_clean_error(result, "taken")


def test_a_folder_with_run_files_but_no_checkpoint_is_refused(tmp_path):
    run = RunDir(tmp_path / "run").create()
    run.metrics.write_text("step,wall_time,metric,value\n1,0,eval/return,5\n")
    with pytest.raises(
        HelmsmanError, match="already holds run files .*metrics.csv.* no checkpoint"
    ):
        SAC.train(small_config("Pendulum-v1", run.path, steps=50))
    assert run.metrics.read_text().count("\n") == 2


def test_a_failed_start_leaves_no_half_made_folder(tmp_path):
    from conftest import INF_BOUNDS_ID

    with pytest.raises(HelmsmanError, match="infinite"):
        SAC.train(small_config(INF_BOUNDS_ID, tmp_path / "run", steps=50))
    assert not (tmp_path / "run").exists()
    assert_clean_error(
        run_cli(
            "train", "sac", "--env", "Pendulum-v1", "--seed", "-1", "--run-dir", str(tmp_path / "s")
        ),
        "seed must be 0 or more",
    )
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize(
    "error",
    [
        PermissionError(13, "Permission denied", "/data/runs/x"),
        OSError(28, "No space left on device", "/data/runs/x/metrics.csv"),
    ],
)
def test_os_errors_are_one_sentence_naming_the_path(error, monkeypatch, capsys):
    def refuse(*args, **kwargs):
        raise error

    monkeypatch.setattr("helmsman.training.lifecycle.RunLock.acquire", refuse)
    assert main(["train", "sac", "--env", "Pendulum-v1", "--steps", "10", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and error.filename in err and error.strerror in err
    assert "permissions" in err or "disk is full" in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_one_sentence(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir(mode=0o500)
    assert_clean_error(
        run_cli("train", "sac", *CLI_RUN, "--steps", "10", "--run-dir", str(folder / "run")),
        "permission",
    )


def test_a_corrupt_last_checkpoint_gives_advice_that_works(pendulum_copy):
    run = RunDir(pendulum_copy)
    run.last.write_bytes(run.last.read_bytes()[:1000])
    with pytest.raises(HelmsmanError) as info:
        SAC.train(SAC.config_from_run(pendulum_copy, steps=500), resume=True)
    assert "corrupt or truncated" in str(info.value) and "cannot resume" in str(info.value)
    assert "use the other checkpoint" not in str(info.value)
    helmsman.load(pendulum_copy, "best")  # the advice holds: best.pt still loads for evaluation


def test_a_stable_baselines3_zip_is_named(tmp_path):
    path = tmp_path / "model.zip"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("data", "{}")
        z.writestr("policy.pth", b"")
    with pytest.raises(HelmsmanError, match="Stable-Baselines3 model"):
        helmsman.load(path)


class HugeRewardEnv(gym.Env):
    """Finite rewards of 1e38: the squared Bellman error overflows float32."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 1e38, False, False, {}


def test_an_infinite_loss_with_finite_parameters_is_reported(tmp_path):
    gym.register("HelmsmanTestHugeReward-v0", entry_point=HugeRewardEnv, max_episode_steps=50)
    with pytest.raises(HelmsmanError, match="diverged by env step .*no checkpoint was written yet"):
        SAC.train(
            small_config(
                "HelmsmanTestHugeReward-v0", tmp_path / "run", steps=400, checkpoint_every=1000
            )
        )


# -- pickles are unpickled only on a resume that asks for them
# ---------------------------------------
class Poison:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def poison(run_dir: Path, marker: Path) -> None:
    run = RunDir(run_dir)
    ckpt = load_checkpoint(run.last)
    ckpt["envs"] = [pickle.dumps(Poison(marker))]  # the off-policy loop keeps one snapshot per env
    save_checkpoint(run.last, {k: v for k, v in ckpt.items() if k != "format"})


def test_a_poisoned_env_snapshot_runs_on_no_command_that_did_not_ask(pendulum_copy, tmp_path):
    marker = tmp_path / "ran"
    poison(pendulum_copy, marker)
    assert main(["evaluate", str(pendulum_copy), "--checkpoint", "last", "--episodes", "1"]) == 0
    assert (
        main(
            [
                "export",
                str(pendulum_copy),
                "--format",
                "torchscript",
                "--checkpoint",
                "last",
                "--out",
                str(tmp_path / "p.pt"),
            ]
        )
        == 0
    )
    report([pendulum_copy], tmp_path / "report")
    SAC.train(SAC.config_from_run(pendulum_copy, steps=450), resume=True, env_snapshot=False)
    poison(pendulum_copy, marker)
    overrides = {**SMALL, "steps": 500}
    # a sweep re-run
    outcome = run_trial("sac", "Pendulum-v1", None, overrides, str(pendulum_copy), 1)
    assert outcome["status"] == "complete" and outcome["resumed"], outcome
    assert not marker.exists()
    # the one command that asks for it: a trusted resume
    poison(pendulum_copy, marker)
    with pytest.raises(Exception):  # noqa: B017 - the poison is a file object, not an env
        SAC.train(SAC.config_from_run(pendulum_copy, steps=550), resume=True)
    assert marker.exists()


# -- numerics -------------------------------------------------------------------------------------
def test_saturated_actions_stay_inside_asymmetric_bounds():
    rng = np.random.default_rng(0)
    low = rng.uniform(-3.0, 1.0, (4000, 1)).astype(np.float32)
    high = (low + rng.uniform(1e-3, 4.0, (4000, 1))).astype(np.float32)
    outside = 0
    for lo, hi in zip(low, high, strict=True):
        actor = SquashedGaussianActor(2, 1, lo, hi, (4,))
        unit = torch.tensor([[-1.0], [1.0]])
        action = actor.to_env(unit).numpy()
        box = gym.spaces.Box(lo, hi, dtype=np.float32)
        outside += sum(not box.contains(a) for a in action)
        assert action[0, 0] == lo[0] or action[0, 0] > lo[0]
    assert outside == 0


def test_kl_of_nearly_equal_gaussians_is_never_negative():
    torch.manual_seed(0)
    mean = torch.randn(10_000, 3)
    log_std = torch.randn(10_000, 3) * 0.5
    kl = DiagGaussian(mean, log_std).kl(
        DiagGaussian(mean + 1e-4 * torch.randn_like(mean), log_std + 1e-6)
    )
    assert (kl >= 0).all()
    ref = DiagGaussian(mean.double(), log_std.double()).kl(
        DiagGaussian(mean.double() + 0.3, log_std.double() - 0.2)
    )
    got = DiagGaussian(mean, log_std).kl(DiagGaussian(mean + 0.3, log_std - 0.2))
    torch.testing.assert_close(got.double(), ref, rtol=1e-5, atol=1e-6)


# -- housekeeping ---------------------------------------------------------------------------------
def test_run_files_follow_the_umask_and_orphans_are_removed(tmp_path):
    old = os.umask(0o022)
    try:
        run = RunDir(tmp_path / "run")
        SAC.train(small_config("Pendulum-v1", run.path, steps=250, eval_every=250))
    finally:
        os.umask(old)
    for path in (run.config, run.metrics, run.last, run.best):
        assert path.stat().st_mode & 0o777 == 0o644, path
    orphan = run.checkpoints / ".last.pt.abc123.tmp"
    orphan.write_bytes(b"half")
    SAC.train(SAC.config_from_run(run.path, steps=300), resume=True)
    assert not orphan.exists()


def test_export_of_a_loose_checkpoint_writes_beside_it(pendulum_run, tmp_path):
    loose = tmp_path / "dir" / "x.pt"
    loose.parent.mkdir()
    loose.write_bytes(RunDir(pendulum_run).best.read_bytes())
    assert main(["export", str(loose), "--format", "torchscript"]) == 0
    assert (tmp_path / "dir" / "export" / "policy.pt").is_file()
    assert not (tmp_path / "export").exists()


def test_a_report_skips_a_run_with_a_malformed_row_and_says_which(pendulum_run, tmp_path):
    import shutil

    good, bad = tmp_path / "good", tmp_path / "bad"
    shutil.copytree(pendulum_run, good)
    shutil.copytree(pendulum_run, bad)
    with RunDir(bad).metrics.open("a") as f:
        f.write("400,oops,eval/return,1\n")
    result = report([good, bad], tmp_path / "report")
    assert [r["run_dir"] for s in result.settings for r in s["runs"]] == [str(good.resolve())]
    assert any("malformed" in n and "bad" in n for n in result.notes)


def test_warnings_and_notes_for_settings_that_do_not_mean_what_they_say(tmp_path, capsys):
    SAC.train(
        small_config("Pendulum-v1", tmp_path / "r", steps=150, learning_starts=200, batch_size=64,
                     buffer_size=32)
    )
    err = capsys.readouterr().err
    assert "no update will happen" in err and "every batch repeats transitions" in err
    ppo = ALGORITHMS["ppo"]
    cfg = ppo.make_config("Pendulum-v1", None, run_dir=str(tmp_path / "p"), steps=128, n_steps=64,
                          hidden=(8,), eval_every=128, eval_episodes=1, progress=False,
                          tensorboard=False)
    ppo.train(cfg)
    ppo.train(ppo.config_from_run(tmp_path / "p", steps=256), resume=True)
    assert "learning rate anneals" in capsys.readouterr().err


def test_checkpoints_carry_the_spaces_so_loading_needs_no_env(pendulum_run):
    ckpt = load_checkpoint(RunDir(pendulum_run).last)
    assert torch.equal(ckpt["action_low"], torch.tensor([-2.0], dtype=torch.float64))
    assert ckpt["obs_high"].tolist() == [1.0, 1.0, 8.0]
    buffer = io.BytesIO()
    torch.save(ckpt, buffer)  # plain tensors and values: loads with weights_only
    assert torch.load(io.BytesIO(buffer.getvalue()), weights_only=True)["env_id"] == "Pendulum-v1"
    assert json.loads(RunDir(pendulum_run).config.read_text())["algo"] == "sac"
