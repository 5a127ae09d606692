"""The tune and sweep drivers under faults (issue 42, items 2 to 5): one driver per folder, no
pickle of Ray Tune's state loaded unasked, SIGTERM handled as Ctrl-C, and a tune killed with -9
and run again ending as the uninterrupted tune ends."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import helmsman.tools.sweep
import helmsman.tools.tune
from helmsman.tools.cli import main
from helmsman.tools.sweep import sigterm_as_ctrl_c

SRC = str(Path(helmsman.tools.tune.__file__).resolve().parents[2])
FIXED = ["hidden=16x16", "learning_starts=50", "eval_every=100", "eval_episodes=1",
         "tensorboard=false"]
TUNE = ["tune", "sac", "--env", "Pendulum-v1", "--steps", "400", "--reduction-factor", "2",
        "--grace-period", "100", "--no-default-space", "--space", "lr=loguniform:1e-4:1e-2",
        *[a for s in FIXED for a in ("--set", s)]]
SWEEP = ["sweep", "sac", "--env", "Pendulum-v1", "--seeds", "0-1", "--steps", "400",
         *[a for s in FIXED for a in ("--set", s)]]


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def _cli(args: list[str], env: dict[str, str] | None = None, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "helmsman.tools.cli", *args],
        env={**os.environ, "PYTHONPATH": SRC, **(env or {})},
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw,
    )


def _wait_for(file: Path, ready, proc: subprocess.Popen, timeout: float = 120.0) -> dict:
    """The JSON in ``file`` once ``ready(state)`` holds (the driver still running)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, proc.communicate()
        try:
            state = json.loads(file.read_text())
        except (OSError, ValueError):
            state = None
        if state is not None and ready(state):
            return state
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"{file} never got ready")


# -- item 4: one driver per tune or sweep folder ------------------------------------------------
@pytest.mark.parametrize("command", ["tune", "sweep"])
def test_a_second_driver_on_a_folder_is_refused_naming_the_holder(command, tmp_path, monkeypatch,
                                                                  capsys):
    pytest.importorskip("ray.tune")
    pytest.importorskip("optuna")
    out = tmp_path / "out"
    args = [*(TUNE if command == "tune" else SWEEP), "--out", str(out)]
    seen = {}

    def second(*a, **k):  # while the first driver runs its trials, the same command again
        seen["rc"] = main(args)
        seen["err"] = capsys.readouterr().err

    name = "_fit" if command == "tune" else "_run_on_ray"
    monkeypatch.setattr(getattr(helmsman.tools, command), name, second)
    main(args)
    assert seen["rc"] == 1
    assert (
        f"{command} folder {str(out)!r} is in use by another helmsman process (pid {os.getpid()})"
        in seen["err"]
        and "--out" in seen["err"]
        and seen["err"].count("\n") == 1
    )
    # the lock goes with its holder: the same command now runs
    seen.clear()
    monkeypatch.setattr(getattr(helmsman.tools, command), name, lambda *a, **k: None)
    main(args)
    assert "in use" not in capsys.readouterr().err


def test_a_tune_folder_held_by_another_process_names_its_pid(tmp_path, capsys):
    pytest.importorskip("ray.tune")
    pytest.importorskip("optuna")
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time; from pathlib import Path; from helmsman.tools.sweep import "
         "lock_folder; lock_folder(Path(sys.argv[1]), 'tune'); print('held', flush=True); "
         "time.sleep(60)", str(out)],
        env={**os.environ, "PYTHONPATH": SRC}, stdout=subprocess.PIPE, text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        assert main([*TUNE, "--out", str(out)]) == 1
        err = capsys.readouterr().err
        assert f"is in use by another helmsman process (pid {holder.pid})" in err
    finally:
        holder.kill()
        holder.wait()
    assert not (out / "tune.json").exists()  # the refused tune wrote nothing


# -- item 2: Ray Tune's state is a pickle, loaded only when trusted ----------------------------
class _Canary:
    def __reduce__(self):
        return (Path.touch, (Path("CANARY"),))


def test_an_interrupted_tune_is_not_restored_from_ray_state_unless_trusted(
    tmp_path, monkeypatch, capsys
):
    pytest.importorskip("ray.tune")
    pytest.importorskip("optuna")
    out = tmp_path / "out"

    def interrupted(plan, out, *a, **k):  # a tune cut before any trial ended
        (out / "ray").mkdir()
        (out / "ray" / "tuner.pkl").write_bytes(pickle.dumps(_Canary()))

    monkeypatch.setattr(helmsman.tools.tune, "_fit", interrupted)
    assert main([*TUNE, "--out", str(out)]) == 130
    capsys.readouterr()

    def restored(plan, out, restore, *a, **k):
        raise AssertionError("an untrusted Ray Tune state was restored")

    monkeypatch.setattr(helmsman.tools.tune, "_fit", restored)
    assert main([*TUNE, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "--trust-snapshots" in err and "--force" in err and err.count("\n") == 1
    assert not Path("CANARY").exists()
    calls = []
    monkeypatch.setattr(helmsman.tools.tune, "_fit", lambda plan, out, restore, *a: calls.append(
        restore))
    main([*TUNE, "--out", str(out), "--trust-snapshots"])
    assert calls == [True]


# -- item 5: SIGTERM does what Ctrl-C does --------------------------------------------------------
def test_sigterm_calls_the_sigint_handler_of_the_moment():
    with pytest.raises(KeyboardInterrupt), sigterm_as_ctrl_c():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
    seen = []
    previous = signal.signal(signal.SIGINT, lambda s, f: seen.append(s))
    try:
        with sigterm_as_ctrl_c():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.1)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert seen == [signal.SIGINT]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


@pytest.mark.slow  # a local Ray Tune cut by SIGTERM: 10-20 s on two shared cores
@pytest.mark.parametrize("command", ["tune", "sweep"])
def test_sigterm_stops_the_driver_saves_honest_statuses_and_says_rerun(command, tmp_path):
    pytest.importorskip("ray.tune")
    pytest.importorskip("optuna")
    out = tmp_path / "out"
    if command == "tune":
        args = [*TUNE, "--trials", "2", "--concurrent", "1", "--steps", "4000", "--out", str(out)]
    else:
        args = [*SWEEP, "--steps", "4000", "--out", str(out)]
    proc = _cli(args)
    file = out / f"{command}.json"
    _wait_for(file, lambda s: any(t["status"] == "running" for t in s["trials"].values()), proc)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode not in (0, 134, -signal.SIGTERM), (stdout, stderr)
    assert "run the same command again" in stdout + stderr
    assert "Traceback" not in stderr and "abort" not in stderr.lower(), stderr
    statuses = {t["status"] for t in json.loads(file.read_text())["trials"].values()}
    assert "running" not in statuses and "interrupted" in statuses


# -- item 3: a tune killed with -9 and run again ends as the uninterrupted one ------------------
@pytest.mark.slow  # three tunes of three trials on a local Ray Tune: 40-90 s on two shared cores
def test_a_tune_killed_mid_way_and_rerun_ends_as_the_uninterrupted_one(tmp_path):
    pytest.importorskip("ray.tune")
    pytest.importorskip("optuna")
    args = [*TUNE, "--trials", "3", "--concurrent", "1"]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main([*args, "--out", str(whole)]) in (0, 1)
    expected = json.loads((whole / "tune.json").read_text())["trials"]
    if not any(t["status"] == "stopped" for t in expected.values()):
        pytest.skip("ASHA stopped no trial of this tune")
    # Ray Tune saves its own state once, at the start: the kill leaves it behind tune.json, as a
    # kill -9 between two of its saves does.
    proc = _cli([*args, "--out", str(cut)], env={"TUNE_GLOBAL_CHECKPOINT_S": "600"},
                start_new_session=True)
    _wait_for(cut / "tune.json",
              lambda s: any(t["status"] == "stopped" for t in s["trials"].values()), proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    assert main([*args, "--out", str(cut), "--trust-snapshots"]) in (0, 1)
    got = json.loads((cut / "tune.json").read_text())
    assert got["finished"]
    assert {n: (t["status"], t["step"]) for n, t in got["trials"].items()} == {
        n: (t["status"], t["step"]) for n, t in expected.items()
    }
    assert {n: t["params"] for n, t in got["trials"].items()} == {
        n: t["params"] for n, t in expected.items()
    }
