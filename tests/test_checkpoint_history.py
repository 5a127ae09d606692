"""Checkpoint history: ``--keep-checkpoints N`` keeps the policy of the N newest history steps as
``checkpoints/step-NNNNNNNNN.pt``, and evaluate/export/enjoy/load take ``--checkpoint step-K``."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from conftest import assert_clean_error, run_cli

import helmsman
from helmsman.algos.sac import SPEC
from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.history import history, history_path
from helmsman.training.runs import RunDir

SMALL = dict(preset=None, learning_starts=50, hidden=(16, 16), batch_size=32, eval_every=100,
             eval_episodes=1, log_every=50, checkpoint_every=100, tensorboard=False, threads=1)


def _train(run_dir, steps, **overrides):
    return helmsman.train("sac", "Pendulum-v1", steps=steps, run_dir=str(run_dir),
                          **{**SMALL, **overrides})


def _actor(path):
    return load_checkpoint(path)["actor"]


def _same(a, b) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def history_run(tmp_path_factory):
    """300 steps, a history every 100 steps, all three kept."""
    run = _train(tmp_path_factory.mktemp("history") / "run", 300, keep_checkpoints=3)
    return RunDir(run.run_dir)


@pytest.fixture(scope="module")
def stopped_at_200(tmp_path_factory):
    """The same run's config, its session stopped at step 200 (the reference of step-200)."""
    cfg = SPEC.make_config("Pendulum-v1", None, steps=300, progress=False,
                           run_dir=str(tmp_path_factory.mktemp("ref") / "run"),
                           **{k: v for k, v in SMALL.items() if k != "preset"})
    SPEC.train(cfg, stop_at=200)
    return RunDir(cfg.run_dir)


def test_rotation_keeps_exactly_the_n_newest_steps(tmp_path):
    run = RunDir(_train(tmp_path / "r", 500, keep_checkpoints=2).run_dir)
    assert list(history(run)) == [400, 500]
    assert sorted(p.name for p in run.checkpoints.glob("step-*.pt")) == [
        "step-000000400.pt", "step-000000500.pt"]
    for step, path in history(run).items():
        ckpt = load_checkpoint(path)
        assert ckpt["step"] == step and "optimizers" not in ckpt and "buffer" not in ckpt


def test_no_history_by_default(tmp_path):
    run = RunDir(_train(tmp_path / "r", 200).run_dir)
    assert history(run) == {} and run.last.is_file()


def test_history_every_is_its_own_cadence(tmp_path):
    run = RunDir(_train(tmp_path / "r", 400, keep_checkpoints=10, history_every=150,
                        checkpoint_every=250).run_dir)
    assert list(history(run)) == [150, 300]


def test_step_k_is_the_policy_of_a_run_stopped_at_k(history_run, stopped_at_200):
    assert list(history(history_run)) == [100, 200, 300]
    assert _same(_actor(history_path(history_run, 200)), _actor(stopped_at_200.last))
    loaded = helmsman.load(history_run.path, "step-200")
    reference = helmsman.load(stopped_at_200.path, "last")
    assert loaded.step == 200 and loaded.run_dir == history_run.path
    obs = np.random.default_rng(0).uniform(-1, 1, (16, 3)).astype(np.float32)
    np.testing.assert_array_equal(loaded.act(obs), reference.act(obs))
    assert helmsman.load(history_run.path, "step-000000200.pt").step == 200


def test_evaluate_and_export_take_a_step_of_the_history(history_run, stopped_at_200, tmp_path):
    proc = run_cli("evaluate", str(history_run.path), "--checkpoint", "step-200", "--episodes",
                   "2", "--json")
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout)
    expected = helmsman.load(stopped_at_200.path, "last").evaluate(episodes=2)
    assert found["step"] == 200 and found["returns"] == expected["returns"]

    from helmsman.tools.export import export_policy, load_exported

    out = tmp_path / "policy.pt"
    result = export_policy(history_run.path, "torchscript", out, checkpoint="step-200")
    assert result.ok and result.step == 200
    assert json.loads(result.sidecar.read_text())["checkpoint"] == "step-200"
    obs = np.random.default_rng(1).uniform(-1, 1, (8, 3)).astype(np.float32)
    exported = load_exported(out, "torchscript")(obs)
    reference = helmsman.load(stopped_at_200.path, "last").act(obs)
    np.testing.assert_allclose(np.asarray(exported).reshape(reference.shape), reference,
                               atol=1e-6)


def test_a_step_the_history_lacks_is_refused_with_the_names_it_has(history_run):
    with pytest.raises(HelmsmanError) as info:
        helmsman.load(history_run.path, "step-150")
    message = str(info.value)
    assert "no checkpoint of step 150" in message
    assert "best, last, step-100, step-200, step-300" in message
    proc = run_cli("evaluate", str(history_run.path), "--checkpoint", "step-150")
    assert_clean_error(proc, "no checkpoint of step 150", "step-100, step-200, step-300", code=1)
    proc = run_cli("enjoy", str(history_run.path), "--checkpoint", "middle")
    assert_clean_error(proc, "unknown checkpoint 'middle'", "step-300", code=1)


def test_negative_keep_checkpoints_is_refused_in_one_sentence(tmp_path):
    with pytest.raises(HelmsmanError, match=r"keep_checkpoints must be 0 \(no history\) or more"):
        _train(tmp_path / "r", 100, keep_checkpoints=-1)
    proc = run_cli("train", "sac", "--steps", "100", "--keep-checkpoints", "-1", "--run-dir",
                   str(tmp_path / "cli"), "--no-progress")
    assert_clean_error(proc, "keep_checkpoints must be 0", "--keep-checkpoints N", code=1)
    assert proc.stderr.count(". ") == 0 and not (tmp_path / "cli").exists()


def test_resume_keeps_the_rotation(tmp_path, history_run):
    """A resume goes on rotating; one from a last.pt older than the newest history file (a crash
    between the two writes) rewrites that step's file with the same policy: no duplicate, none
    lost."""
    run = RunDir(tmp_path / "r")
    shutil.copytree(history_run.path, run.path)
    earlier = {}

    class Keep:  # last.pt as it was at step 200
        def on_checkpoint(self, step, path):
            if step == 200:
                earlier["last"] = path.read_bytes()

    _train(tmp_path / "again", 300, keep_checkpoints=3, callbacks=[Keep()])
    run.last.write_bytes(earlier["last"])  # the crash: step-300.pt written, last.pt of step 200
    original_300 = _actor(history_path(run, 300))
    resumed = helmsman.train("sac", resume=True, run_dir=str(run.path), steps=500)
    assert resumed.step == 500
    assert list(history(run)) == [300, 400, 500]
    assert len(list(run.checkpoints.glob("step-*.pt"))) == 3
    assert _same(_actor(history_path(run, 300)), original_300)


def test_history_switched_on_at_a_resume_keeps_the_cadence(tmp_path):
    run = _train(tmp_path / "r", 250)  # no history; last.pt at 250
    proc = run_cli("train", "--resume", str(run.run_dir), "--steps", "450", "--keep-checkpoints",
                   "5", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert list(history(RunDir(run.run_dir))) == [300, 400]
    config = json.loads(RunDir(run.run_dir).config.read_text())["config"]
    assert config["keep_checkpoints"] == 5
