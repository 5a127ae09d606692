"""A run folder is untrusted input: no env code its ``config.json`` or checkpoint names (an env
factory, a ``module:EnvId``'s module, an env spec's entry point) is imported or called unless the
user says so (``--trust-env-code``, the same ``--env`` again, ``trust_env_code=True``); ``load()``
and ``export`` never build an env."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
import torch
from conftest import SMALL, TESTS_DIR, assert_clean_error, run_cli

import helmsman
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.tools.export import export_policy
from helmsman.training.runs import RunDir

MODULE = "helmsman_poison_env"
"""A module that writes a marker file when imported (then registers nothing: Pendulum-v1 is
Gymnasium's own), as an arbitrary installed module named by a run folder could do anything."""


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("trust") / "pendulum"
    helmsman.train("sac", "Pendulum-v1", steps=300, preset=None, run_dir=str(run_dir),
                   **{**SMALL, "learning_starts": 100, "eval_every": 150, "threads": 1})
    return run_dir


FILES = ("config.json", "best.pt", "last.pt")


def poison(run: Path, values: dict, files: tuple[str, ...] = FILES) -> None:
    """Set ``values`` in the config that ``files`` of ``run`` hold (and the env id beside a
    checkpoint's)."""
    dirs = RunDir(run)
    if "config.json" in files:
        payload = json.loads(dirs.config.read_text())
        payload["config"].update(values)
        dirs.config.write_text(json.dumps(payload))
    for path in (dirs.best, dirs.last):
        if path.name in files:
            ckpt = torch.load(path, weights_only=True)
            ckpt["config"].update(values)
            ckpt["env_id"] = values.get("env", ckpt["env_id"])
            torch.save(ckpt, path)


def kinds(marker: Path) -> dict[str, dict]:
    """Three ways a config can name code: each would create ``marker`` if it ran."""
    command = f"touch {marker}"
    spec = {"id": "Pendulum-v1", "entry_point": "os:system", "kwargs": {"command": command},
            "additional_wrappers": [], "max_episode_steps": 200}
    return {
        "factory": {"env_factory": "os:system", "env_kwargs": [f"command={command!r}"]},
        "module": {"env": f"{MODULE}:Pendulum-v1"},
        "spec": {"env_spec": json.dumps(spec)},
    }


@pytest.fixture
def marker(tmp_path, monkeypatch) -> Path:
    """The marker file, and the marking module on ``sys.path`` (imported afresh by each test)."""
    path = tmp_path / "marker"
    (tmp_path / f"{MODULE}.py").write_text(f"open({str(path)!r}, 'w').close()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, MODULE, raising=False)
    return path


@pytest.fixture
def run(trained, tmp_path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(trained, dst)
    return dst


@pytest.mark.parametrize("kind", ["factory", "module", "spec"])
def test_no_command_runs_the_code_a_run_folder_names(run, marker, kind, tmp_path, capsys):
    values = kinds(marker)[kind]
    poison(run, values)
    named = {"factory": "'os:system'", "module": repr(MODULE), "spec": "'os:system'"}[kind]
    refused = {
        "evaluate": ["evaluate", str(run), "--episodes", "1"],
        "enjoy": ["enjoy", str(run)],
        "resume": ["train", "--resume", str(run), "--steps", "400", "--no-progress",
                   "--no-env-snapshot"],
    }
    for name, argv in refused.items():
        capsys.readouterr()
        assert main(argv) == 1, name
        err = capsys.readouterr().err
        assert named in err and "--trust-env-code" in err and "Traceback" not in err, (name, err)
        assert len(err.strip().splitlines()) == 1, err
        assert not marker.exists(), name
    # export and report build no env: they work, and run nothing
    assert main(["export", str(run), "--format", "torchscript"]) == 0
    assert main(["report", str(run), "--out", str(tmp_path / "report")]) == 0
    loaded = helmsman.load(run)
    with pytest.raises(HelmsmanError, match="trust_env_code=True"):
        loaded.evaluate(episodes=1)
    with pytest.raises(HelmsmanError, match="trust_env_code=True"):
        helmsman.train("sac", resume=True, run_dir=str(run), steps=400, env_snapshot=False)
    assert not marker.exists()
    assert RunDir(run).last.exists() and json.loads(RunDir(run).config.read_text())["config"][
        "steps"] == 300  # a refused resume changed nothing


def test_a_poisoned_best_pt_alone_is_refused_in_a_fresh_process(run, marker):
    """The issue's case: only ``best.pt``'s config dict (which weights-only loading accepts)
    names ``os:system``, and ``helmsman evaluate`` ran it."""
    poison(run, kinds(marker)["factory"], files=("best.pt",))
    result = run_cli("evaluate", str(run), "--episodes", "1", cwd=TESTS_DIR)
    assert_clean_error(result, "env factory 'os:system'", "--trust-env-code")
    assert not marker.exists()


def test_load_and_export_never_build_an_env(run, marker):
    """Without the observation bounds in the checkpoint, ``load`` and ``export`` used to build
    the env (running its factory) to read them; now ``load`` leaves them unknown and ``export``
    says what to do."""
    poison(run, kinds(marker)["factory"], files=("best.pt",))
    ckpt = torch.load(RunDir(run).best, weights_only=True)
    for key in ("obs_low", "obs_high"):
        del ckpt[key]
    torch.save(ckpt, RunDir(run).best)
    loaded = helmsman.load(run)
    assert loaded.spaces is None and not marker.exists()
    with pytest.raises(HelmsmanError, match="observation bounds.*--resume"):
        export_policy(run, "torchscript")
    result = run_cli("export", str(run), "--format", "torchscript", cwd=TESTS_DIR)
    assert_clean_error(result, "observation bounds", "helmsman train --resume")
    assert not marker.exists()


def test_the_opt_in_runs_it(run, marker, capsys):
    poison(run, kinds(marker)["module"])
    assert main(["evaluate", str(run), "--episodes", "1", "--trust-env-code"]) == 0
    assert marker.exists()
    marker.unlink()
    del sys.modules[MODULE]
    # the same --env again trusts that module, and only it
    assert main(["enjoy", str(run), "--env", f"{MODULE}:Pendulum-v1"]) == 0
    assert marker.exists()
    capsys.readouterr()
    assert main(["evaluate", str(run), "--env", "other:Pendulum-v1"]) == 1
    assert "is not the env of" in capsys.readouterr().err
    # Python: at load, or at evaluate
    assert helmsman.load(run, trust_env_code=True).evaluate(episodes=1)["episodes"] == 1
    assert helmsman.load(run).evaluate(episodes=1, trust_env_code=True)["episodes"] == 1
    resumed = helmsman.train("sac", resume=True, run_dir=str(run), steps=400, env_snapshot=False,
                             trust_env_code=True)
    assert resumed.step == 400
    assert main(["train", "--resume", str(run), "--steps", "500", "--no-progress",
                 "--trust-env-code"]) == 0


def test_a_factory_is_called_once_trusted(run):
    poison(run, {"env_factory": "gymnasium:make", "env_kwargs": ["id='Pendulum-v1'"]})
    assert main(["evaluate", str(run), "--episodes", "1"]) == 1
    assert main(["evaluate", str(run), "--episodes", "1", "--trust-env-code"]) == 0


def test_a_registered_id_and_gymnasium_wrappers_need_no_trust(run, capsys):
    import gymnasium as gym

    spec = gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), -2.0, 2.0).spec.to_json()
    poison(run, {"env_spec": spec})
    assert main(["evaluate", str(run), "--episodes", "1"]) == 0
    assert main(["train", "--resume", str(run), "--steps", "400", "--no-progress"]) == 0


def test_a_rerun_sweep_resumes_a_trial_only_with_the_env_of_its_command(run, marker):
    from helmsman.tools.sweep import run_trial

    poison(run, kinds(marker)["factory"])
    outcome = run_trial("sac", "Pendulum-v1", None, {"steps": 400, "progress": False}, str(run),
                        threads=1)
    assert outcome["status"] == "failed" and "'os:system'" in outcome["error"]
    assert not marker.exists()
