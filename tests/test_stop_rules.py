"""Stop rules: ``--stop-return``, ``--stop-success``, ``--stop-no-improvement`` and the
``helmsman.StopOn*`` callbacks end a run on its evaluations, resumably, saying why."""

from __future__ import annotations

import json
import math

import pytest
import torch
from conftest import assert_clean_error, run_cli

import helmsman
from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import RunDir

SMALL = dict(preset=None, learning_starts=50, hidden=(16, 16), batch_size=32, eval_every=100,
             eval_episodes=1, log_every=50, checkpoint_every=100, tensorboard=False, threads=1)
ALWAYS = -1e9  # a return every evaluation reaches
NEVER = 1e9


def _train(run_dir, steps, **overrides):
    return helmsman.train("sac", "Pendulum-v1", steps=steps, run_dir=str(run_dir),
                          **{**SMALL, **overrides})


def _stopped(run_dir):
    return json.loads(RunDir(run_dir).config.read_text()).get("stopped")


def test_stop_return_stops_at_the_first_evaluation_that_reaches_it(tmp_path):
    run = _train(tmp_path / "r", 400, stop_return=ALWAYS)
    assert run.interrupted and run.step == 100
    assert run.stopped_by == "StopOnReturn.on_evaluation"
    assert "reached --stop-return -1e+09" in run.stop_reason
    assert load_checkpoint(RunDir(run.run_dir).last)["loop"]["step"] == 100
    stopped = _stopped(run.run_dir)
    assert stopped == {"step": 100, "by": run.stopped_by, "reason": run.stop_reason}
    never = _train(tmp_path / "n", 200, stop_return=NEVER)
    assert not never.interrupted and never.step == 200 and never.stop_reason is None


def test_a_stopped_run_resumes_and_its_rule_is_judged_again(tmp_path, capsys):
    run = _train(tmp_path / "r", 400, stop_return=ALWAYS)
    # the rule still on: not stopped for the stale reason at once, but at the next evaluation
    again = helmsman.train("sac", resume=True, run_dir=str(run.run_dir))
    assert again.step == 200 and again.stopped_by == "StopOnReturn.on_evaluation"
    assert "had stopped at step 100" in capsys.readouterr().err
    evals = [step for step, _ in read_metrics(run.run_dir)["eval/return"]]
    assert evals == [100, 200]
    # the rule dropped: the run trains to its end, and config.json no longer says it stopped
    done = helmsman.train("sac", resume=True, run_dir=str(run.run_dir), stop_return=None)
    assert done.step == 400 and not done.interrupted and _stopped(run.run_dir) is None


def test_a_rule_stop_resumes_bit_exactly(tmp_path):
    """A run stopped by a rule, resumed without it, equals one that never had the rule."""
    straight = _train(tmp_path / "straight", 300)
    stopped = _train(tmp_path / "split", 300, stop_return=ALWAYS)
    resumed = helmsman.train("sac", resume=True, run_dir=str(stopped.run_dir), stop_return=None)
    assert stopped.step == 100 and resumed.step == 300
    a = load_checkpoint(RunDir(straight.run_dir).last)["agent"]
    b = load_checkpoint(RunDir(resumed.run_dir).last)["agent"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_no_improvement_counts_from_the_stored_best_across_a_resume(tmp_path):
    """The same rule stops a run split in two sessions at the very step it stops it unsplit: the
    resumed session counts from the best evaluation of the first (not from its own start)."""
    patience = 200
    rule = dict(stop_no_improvement=patience, eval_every=50)
    straight = _train(tmp_path / "straight", 3000, **rule)
    assert straight.stopped_by == "StopOnNoImprovement.on_evaluation", "never stopped: no test"
    returns = read_metrics(straight.run_dir)["eval/return"]
    best_step = max(returns, key=lambda row: (row[1], -row[0]))[0]
    assert straight.step - best_step >= patience and f"(step {best_step:,})" in (
        straight.stop_reason)
    split_at = straight.step - 50
    assert split_at > best_step  # the first session ends after its best, inside the patience

    class SplitAt:
        def on_evaluation(self, step, result):
            return step >= split_at

    first = _train(tmp_path / "split", 3000, callbacks=[SplitAt()], **rule)
    assert first.step == split_at
    resumed = helmsman.train("sac", resume=True, run_dir=str(first.run_dir))
    assert resumed.step == straight.step and resumed.stop_reason == straight.stop_reason


def test_the_api_classes_are_the_cli_rules(tmp_path):
    run = _train(tmp_path / "r", 300, callbacks=[helmsman.StopOnReturn(ALWAYS)])
    assert run.step == 100 and run.stop_reason.startswith("eval/return ")
    assert run.stop_reason.endswith(" reached StopOnReturn(-1e+09)")
    rule = helmsman.StopOnSuccess(0.5)
    assert not rule.on_evaluation(100, {"success_rate": 0.4})
    assert rule.on_evaluation(200, {"success_rate": 0.5}) and "0.5" in rule.reason
    late = helmsman.StopOnNoImprovement(100)
    assert not late.on_evaluation(100, {"mean_return": -5.0})
    assert not late.on_evaluation(150, {"mean_return": -6.0})
    assert late.on_evaluation(200, {"mean_return": -5.0})  # equal is no improvement


def test_stop_success_on_an_env_without_is_success_is_refused(tmp_path):
    with pytest.raises(HelmsmanError, match=r"info\['is_success'\], which Pendulum-v1 does not "
                                            "report"):
        _train(tmp_path / "api", 200, stop_success=0.9)
    assert not (tmp_path / "api").exists()
    with pytest.raises(HelmsmanError, match=r"StopOnSuccess\(0.9\) judges"):
        _train(tmp_path / "cls", 200, callbacks=[helmsman.StopOnSuccess(0.9)])
    proc = run_cli("train", "sac", "--steps", "200", "--stop-success", "0.9", "--run-dir",
                   str(tmp_path / "cli"), "--no-progress")
    assert_clean_error(proc, "--stop-success 0.9 judges", "drop it", code=1)
    assert not (tmp_path / "cli").exists()


def test_stop_success_is_judged_on_an_env_that_reports_it(tmp_path):
    import custom_envs  # noqa: F401  (registers HelmsmanReach-v0)

    seen = []

    class Seen:
        def on_evaluation(self, step, result):
            seen.append(result["success_rate"])

    run = helmsman.train("sac", "HelmsmanReach-v0", steps=200, run_dir=str(tmp_path / "r"),
                         stop_success=1.0, callbacks=[Seen()], **{**SMALL, "eval_episodes": 2})
    assert len(seen) == 2 and all(0.0 <= s <= 1.0 for s in seen)
    assert (run.step < 200) == (max(seen) >= 1.0)


def test_bad_rule_values_are_refused_in_one_sentence(tmp_path):
    for given, words in [(dict(stop_success=1.5), "stop_success must be a success rate in (0, 1]"),
                         (dict(stop_no_improvement=-1), "stop_no_improvement must be 0 (off)"),
                         (dict(stop_return=math.inf), "stop_return must be a finite number")]:
        with pytest.raises(HelmsmanError, match=words.replace("(", r"\(").replace(")", r"\)")
                           .replace("]", r"\]").replace("[", r"\[")):
            _train(tmp_path / "r", 100, **given)


def test_cli_stop_rule_prints_why_and_resumes(tmp_path, capsys):
    from helmsman.tools.cli import main

    run_dir = tmp_path / "r"
    flags = ["--steps", "300", "--learning-starts", "50", "--hidden", "16", "16",
             "--batch-size", "32", "--eval-every", "100", "--eval-episodes", "1", "--threads", "1",
             "--no-tensorboard", "--no-progress", "--run-dir", str(run_dir), "--preset", "none"]
    assert main(["train", "sac", *flags, "--stop-return", "-1e9"]) == 0
    out = capsys.readouterr().out
    assert "Stopped at step 100 of 300: eval/return" in out
    assert "reached --stop-return -1e+09" in out
    assert f"helmsman train --resume {run_dir}" in out
    assert _stopped(run_dir)["step"] == 100
    assert main(["train", "--resume", str(run_dir), "--stop-return", "none", "--no-progress"]) == 0
    assert "Trained Pendulum-v1 for 300 steps" in capsys.readouterr().out
    assert json.loads(RunDir(run_dir).config.read_text())["config"]["stop_return"] is None
    assert main(["train", "--resume", str(run_dir), "--stop-return", "high"]) == 1
    err = capsys.readouterr().err
    assert err == "error: --stop-return takes a number or 'none', not 'high'.\n"
