"""The studies: the gradient estimators against closed forms, the report helpers, and every
study's ``--quick`` run end to end."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
import torch
from conftest import NAN_OBS_ID

from helmsman.algos import ALGORITHMS
from helmsman.errors import HelmsmanError
from helmsman.studies import STUDIES, _report, main, study
from helmsman.studies import entropy_collapse as ec
from helmsman.studies import gradient_variance as gv
from helmsman.studies._store import ResultStore
from helmsman.training.metrics import read_metrics


def setup(family: str, dim: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    objective = gv.FAMILIES[family](dim, gen)
    mean, log_std = gv.policy_params(dim, gen)
    return objective, mean, log_std, gen


# -- closed forms --------------------------------------------------------------------------------
@pytest.mark.parametrize("family", list(gv.FAMILIES))
@pytest.mark.parametrize("dim", [1, 3, 17])
def test_closed_form_gradient_is_the_gradient_of_the_closed_form_expectation(family, dim):
    objective, mean, log_std, _ = setup(family, dim)
    m, s = mean.clone().requires_grad_(True), log_std.clone().requires_grad_(True)
    g_mean, g_log_std = torch.autograd.grad(objective.expected_value(m, s), (m, s))
    torch.testing.assert_close(
        objective.expected_grad(mean, log_std), torch.cat([g_mean, g_log_std])
    )


@pytest.mark.parametrize("family", list(gv.FAMILIES))
def test_closed_form_expectation_matches_monte_carlo(family):
    objective, mean, log_std, gen = setup(family, 6)
    a = mean + torch.exp(log_std) * torch.randn(200_000, 6, dtype=torch.float64, generator=gen)
    q = objective.value(a)
    se = q.std() / math.sqrt(len(q))
    assert abs(q.mean() - objective.expected_value(mean, log_std)) < 4 * se


def test_quadratic_is_what_its_docstring_says():
    q = gv.Quadratic(
        torch.tensor([1.0, -1.0], dtype=torch.float64), torch.eye(2, dtype=torch.float64) * 2, 3.0
    )
    assert float(q.value(torch.tensor([1.0, -1.0], dtype=torch.float64))) == 3.0
    assert float(q.value(torch.tensor([2.0, -1.0], dtype=torch.float64))) == 1.0
    # E[Q] at mu = a*: -sum_i H_ii sigma_i^2 + c = -2 * 2 * 0.25 + 3
    zero_log_std = torch.full((2,), math.log(0.5), dtype=torch.float64)
    assert float(q.expected_value(q.target, zero_log_std)) == pytest.approx(2.0)


# -- the estimators -------------------------------------------------------------------------------
@pytest.mark.parametrize("family", list(gv.FAMILIES))
def test_every_estimator_is_unbiased(family):
    objective, mean, log_std, gen = setup(family, 6, seed=1)
    true_grad = objective.expected_grad(mean, log_std)
    est = gv.draw_estimates(objective, mean, log_std, batch=16, reps=4_000, generator=gen)
    assert set(est) == set(gv.ESTIMATORS)
    for name, e in est.items():
        assert e.shape == (4_000, 12) and e.dtype == torch.float64
        stats = gv.summarize(e, true_grad)
        assert stats.max_z < 4.0, (name, stats)
        assert stats.bias < 4.0 * stats.bias_se, (name, stats)


def test_the_bias_check_has_power():
    # Subtracting the batch mean *including* the sample itself scales the leave-one-out
    # estimator by (B - 1) / B: a biased estimator the check must catch at B = 2.
    objective, mean, log_std, gen = setup("quadratic", 6, seed=2)
    est = gv.draw_estimates(objective, mean, log_std, batch=2, reps=4_000, generator=gen)
    biased = gv.summarize(est["score-loo"] / 2, objective.expected_grad(mean, log_std))
    assert biased.max_z > 6.0


def test_pathwise_has_lower_variance_than_score_on_the_quadratic():
    for dim in (1, 6, 17):
        objective, mean, log_std, gen = setup("quadratic", dim, seed=3)
        est = gv.draw_estimates(objective, mean, log_std, batch=16, reps=2_000, generator=gen)
        var = {name: float(e.var(0).sum()) for name, e in est.items()}
        assert var["pathwise"] < var["score-loo"] < var["score"], (dim, var)
        assert var["pathwise"] < var["score-oracle"], (dim, var)


def test_variance_falls_as_one_over_batch_size():
    objective, mean, log_std, gen = setup("sines k=1", 6)
    per_sample = []
    for batch in (4, 64):
        est = gv.draw_estimates(objective, mean, log_std, batch, reps=3_000, generator=gen)
        per_sample.append(batch * float(est["pathwise"].var(0).sum()))
    assert per_sample[0] == pytest.approx(per_sample[1], rel=0.15)


def test_leave_one_out_needs_two_samples_and_a_partial_chunk_counts(monkeypatch):
    objective, mean, log_std, gen = setup("quadratic", 3)
    assert "score-loo" not in gv.draw_estimates(objective, mean, log_std, 1, 10, gen)
    monkeypatch.setattr(gv, "CHUNK_ELEMENTS", 8 * 3 * 7)  # 7 repetitions per chunk, the last of 1
    est = gv.draw_estimates(objective, mean, log_std, 8, 2_003, gen)
    true_grad = objective.expected_grad(mean, log_std)
    for name, e in est.items():
        assert e.shape == (2_003, 6)
        assert gv.summarize(e, true_grad).max_z < 4.0, name


# -- report helpers -------------------------------------------------------------------------------
def test_markdown_table_aligns_numbers_right():
    table = _report.markdown_table(["name", "value"], [["a", 1.5], ["bb", 12345.6], ["c", None]])
    lines = table.splitlines()
    assert lines[0] == "| name |  value |"
    assert lines[1] == "|------|-------:|"
    assert lines[3] == "| bb   | 12,346 |" and lines[4].endswith("\u2014 |")
    with pytest.raises(ValueError, match="cells"):
        _report.markdown_table(["a", "b"], [[1]])
    # a pipe inside a cell is escaped, so every row keeps its two cells
    piped = _report.markdown_table(["mean |u|", "v"], [["|u| 41", 2]]).splitlines()
    assert all(len(line.replace("\\|", "").split("|")) == 4 for line in piped)
    assert piped[2].startswith("| \\|u\\| 41")


def test_fmt():
    assert [_report.fmt(x) for x in (0.000123, 0.5, 3, 1234.5, float("nan"), "x", 0.0)] == [
        "1.23e-04",
        "0.5",
        "3",
        "1,234",
        "nan",
        "x",
        "0",
    ]
    assert _report.mean_std([1.0, 3.0]) == "2 \u00b1 1"
    assert _report.mean_std([1.0, float("nan")]) == "1 (1 of 2)"
    assert _report.mean_std([None]) == "\u2014"


def test_write_report_says_how_it_was_made(tmp_path):
    fig, axes = _report.figure(1, 2)
    axes[0, 1].plot([0, 1], [1, 0])
    png = _report.save_figure(fig, tmp_path / "plot.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    path = _report.write_report(
        tmp_path,
        "Title",
        [("Table", "| a |\n|---|\n| 1 |"), ("Plot", _report.image(png, "a plot"))],
        measured="The thing.",
        command="helmsman study x --out y --seed 0",
    )
    text = path.read_text()
    for part in (
        "# Title",
        "## What was measured",
        "The thing.",
        "`helmsman study x --out y --seed 0`",
        "torch",
        "## Table",
        "![a plot](plot.png)",
    ):
        assert part in text, part


def test_run_outcome_reports_non_finite_steps():
    o = _report.RunOutcome("x", "Pendulum-v1", 0, Path("."),
                           {"a": [(1, 0.0), (2, float("-inf"))], "b": [(3, float("nan"))]}, None,
                           None, 0.0)
    assert o.first_non_finite(["a", "b"]) == 2 and o.first_non_finite(["b"]) == 3
    assert (
        o.first_non_finite(["c"]) is None and o.last("a") == float("-inf") and o.last("c") is None
    )


def test_first_difference_between_twin_runs():
    def stored(curves):
        return {"curves": {k: [[s for s, _ in v], [x for _, x in v]] for k, v in curves.items()}}

    a = stored({"m": [(1, 1.0), (2, "nan")]})
    assert ec.first_difference(a, stored({"m": [(1, 1.0), (2, "nan")]})) is None
    assert ec.first_difference(a, stored({"m": [(1, 1.0), (2, 2.0)]})) == 2
    assert ec.first_difference(a, stored({"m": [(1, 1.0)]})) == 2  # stopped earlier


# -- training runs that break -------------------------------------------------------------------
def test_a_run_that_breaks_is_recorded_not_raised(tmp_path):
    o = _report.train_run(
        tmp_path, "sac", "broken", NAN_OBS_ID, 0, _report.sac_settings(quick=True)
    )
    assert o.policy is None and "non-finite" in o.error
    assert o.metrics == {} or max(s for pairs in o.metrics.values() for s, _ in pairs) <= 50


def test_a_rerun_replaces_the_study_s_run(tmp_path):
    settings = {**_report.sac_settings(quick=True), "steps": 250, "learning_starts": 200}
    first = _report.train_run(tmp_path, "sac", "again", "Pendulum-v1", 0, settings)
    second = _report.train_run(tmp_path, "sac", "again", "Pendulum-v1", 0, settings)
    assert first.error is None and second.error is None
    assert second.metrics["eval/return"] == first.metrics["eval/return"]


class StopAtCheckpoint:
    """Stops a run at its first checkpoint, as a study killed there would leave it."""

    def on_checkpoint(self, step, path):
        return True


def wall_times(run_dir: Path, upto: int) -> list[str]:
    return [
        line.split(",")[1]
        for line in (run_dir / "metrics.csv").read_text().splitlines()[1:]
        if int(line.split(",")[0]) <= upto
    ]


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_a_cut_study_run_resumes_exactly_where_it_was_cut(tmp_path, monkeypatch, algo):
    import helmsman
    from helmsman.studies import smoothness

    quick = smoothness.settings(algo, "Pendulum-v1", quick=True)
    steps = quick["steps"]
    settings = {**quick, "threads": 1, "eval_every": steps // 2}
    whole = _report.train_run(
        tmp_path / "whole", algo, "cut", "Pendulum-v1", 0, {**settings, "checkpoint_every": steps}
    )
    settings["checkpoint_every"] = steps // 2  # the study's: a checkpoint at every evaluation
    run_dir = tmp_path / "cut" / "runs" / "cut-Pendulum-v1-s0"
    cut = helmsman.train(algo, "Pendulum-v1", seed=0, run_dir=str(run_dir),
                         callbacks=[StopAtCheckpoint()], **settings)
    assert cut.interrupted and cut.step < steps
    assert _report.cut_run(run_dir, algo, "Pendulum-v1", 0, settings)
    assert not _report.cut_run(
        run_dir, algo, "Pendulum-v1", 1, settings
    )  # another seed is another training
    monkeypatch.chdir(
        tmp_path
    )  # the same folder named relative to the working directory is the same run
    assert _report.cut_run(Path("cut/runs/cut-Pendulum-v1-s0"), algo, "Pendulum-v1", 0, settings)
    before = wall_times(run_dir, cut.step)
    resumed = _report.train_run(
        tmp_path / "cut", algo, "cut", "Pendulum-v1", 0, settings, resume_cut=True
    )
    assert resumed.error is None
    assert wall_times(run_dir, cut.step) == before  # continued, not trained again
    # the same evaluations as the run that was never cut (nor checkpointed on the way)
    assert resumed.metrics["eval/return"] == whole.metrics["eval/return"]
    assert resumed.metrics["eval/action_jerk"] == whole.metrics["eval/action_jerk"]
    assert not _report.cut_run(
        run_dir, algo, "Pendulum-v1", 0, settings
    )  # finished: nothing to resume


def test_a_cut_run_written_before_a_field_or_a_default_changed_still_resumes(tmp_path):
    """A run cut by an older helmsman, whose config.json lacks a field added since (at its off
    value) or holds the precision that ``auto`` now resolves to, is the same training: it is
    resumed, not deleted and trained again."""
    import json

    import helmsman
    from helmsman.training.runs import RunDir

    settings = {**_report.sac_settings(quick=True), "checkpoint_every": 300}
    run_dir = tmp_path / "runs" / "old-Pendulum-v1-s0"
    helmsman.train("sac", "Pendulum-v1", seed=0, run_dir=str(run_dir),
                   callbacks=[StopAtCheckpoint()], **settings)
    config = RunDir(run_dir).config
    payload = json.loads(config.read_text())
    del payload["config"]["obs_mask"]  # as written before --obs-mask existed
    payload["config"]["precision"] = "float32"  # as written before auto was the default
    config.write_text(json.dumps(payload))
    assert _report.cut_run(run_dir, "sac", "Pendulum-v1", 0, settings)
    payload["config"]["precision"] = "bf16"  # another arithmetic is another training
    config.write_text(json.dumps(payload))
    assert not _report.cut_run(run_dir, "sac", "Pendulum-v1", 0, settings)


def test_a_cut_run_of_other_settings_is_trained_afresh_and_a_busy_one_refused(tmp_path):
    import helmsman
    from helmsman.training.runs import RunDir, RunLock

    settings = {**_report.sac_settings(quick=True), "checkpoint_every": 300}
    run_dir = tmp_path / "runs" / "other-Pendulum-v1-s0"
    helmsman.train("sac", "Pendulum-v1", seed=0, run_dir=str(run_dir),
                   callbacks=[StopAtCheckpoint()], **settings)
    before = wall_times(run_dir, 300)
    other = {**settings, "batch_size": 32}
    assert not _report.cut_run(run_dir, "sac", "Pendulum-v1", 0, other)
    o = _report.train_run(tmp_path, "sac", "other", "Pendulum-v1", 0, other, resume_cut=True)
    assert o.error is None and o.metrics["eval/return"][-1][0] == 600
    assert wall_times(run_dir, 300) != before
    lock = RunLock(RunDir(run_dir)).acquire()
    try:
        with pytest.raises(HelmsmanError, match="in use by another helmsman process"):
            _report.train_run(tmp_path, "sac", "other", "Pendulum-v1", 0, other, resume_cut=True)
        assert (run_dir / "metrics.csv").exists()  # and nothing of it removed
    finally:
        lock.release()


def test_an_invalid_setting_is_the_study_s_bug(tmp_path):
    with pytest.raises(HelmsmanError, match="batch_size"):
        _report.train_run(tmp_path, "sac", "bad", "Pendulum-v1", 0,
                          {**_report.sac_settings(True), "batch_size": 0})


# -- the command and the quick runs --------------------------------------------------------------
def test_registry_and_unknown_study():
    assert {"gradient-variance", "missing-jacobian", "entropy-collapse"} <= set(STUDIES)
    for module in STUDIES.values():
        assert module.__doc__ and callable(module.run)
    with pytest.raises(HelmsmanError, match="unknown study 'nope'.*gradient-variance"):
        main(["nope", "--out", "x"])
    with pytest.raises(HelmsmanError, match="entropy-collapse"):
        study("gradient_variance")


def test_gradient_variance_quick_run(tmp_path, capsys):
    out = tmp_path / "gv"
    assert main(["gradient-variance", "--out", str(out), "--quick", "--seed", "3"]) == 0
    printed = capsys.readouterr().out
    for name in gv.ESTIMATORS:
        assert f"var {name}" in printed
    report = (out / "report.md").read_text()
    assert "--quick --seed 3" in report and "score/path" in report and "Bias" in report
    assert {"variance.png", "ratio.png"} <= {p.name for p in out.glob("*.png")}
    # the answer: a verdict per synthetic family and estimator, decided from the measured ratios
    answer = report.split("## The answer")[1].split("\n## ")[0]
    rows = [line for line in answer.splitlines() if line.startswith("| synthetic")]
    assert len(rows) == 2 * len(gv.FAMILIES)
    assert all(("| holds " in r) != ("| does not hold " in r) for r in rows)


def test_an_answer_names_each_part_where_locomotion_differs_and_quotes_why(tmp_path):
    from helmsman.studies._suite import Part, answer_section

    parts = [Part("Pendulum-v1", "u pushed out", "41", True),
             Part("HalfCheetah-v5", "u pushed out", "89", True),
             Part("Pendulum-v1", "training freezes", "no", False),
             Part("HalfCheetah-v5", "training freezes", "yes", True),
             Part("Hopper-v5", "training freezes", "-", None)]
    text = answer_section(parts, tmp_path, "rule")
    differ = [line for line in text.splitlines() if line.startswith("- ")]
    assert differ == ["- training freezes: holds on HalfCheetah-v5; does not hold on Pendulum-v1."]
    assert "| Hopper-v5 " in text and "not measured yet" in text
    assert "Not written yet" in text
    (tmp_path / "discussion.md").write_text("The cheetah's longer budget.\n")
    assert "**Why.** The cheetah's longer budget." in answer_section(parts, tmp_path, "rule")
    same = [p for p in parts if p.part == "u pushed out"]
    assert "Nowhere among the parts" in answer_section(same, tmp_path, "rule")
    small_only = [p for p in parts if p.env == "Pendulum-v1"]
    assert "no locomotion training" in answer_section(small_only, tmp_path, "rule")


def test_missing_jacobian_quick_run(tmp_path):
    table = STUDIES["missing-jacobian"].run(tmp_path, quick=True)
    rows = [line for line in table.splitlines() if line.startswith("| Pendulum-v1")]
    assert len(rows) == 3 and "| exact " in rows[0] and "| epsilon " in rows[1]
    assert "| none " in rows[2] and "1 of 1" in rows[2]
    assert (tmp_path / "report.md").exists() and (tmp_path / "curves-Pendulum-v1.png").exists()
    stored = json.loads((tmp_path / "results.json").read_text())["trainings"]
    assert set(stored) == {"SAC-Pendulum-v1-s0", "SAC-jacobian-epsilon-Pendulum-v1-s0",
                           "SAC-jacobian-none-Pendulum-v1-s0"}
    assert {"dadu", "entropy_exact", "trace"} <= set(stored["SAC-Pendulum-v1-s0"]["probe"])
    # the answer's verdicts follow the stored numbers by the rule the report states
    from helmsman.studies import missing_jacobian as mj

    todo = mj.tasks(("Pendulum-v1",), [0], True)
    parts = {p.part: p for p in mj.answer_parts(ResultStore(tmp_path), todo, ("Pendulum-v1",))}
    u_none = stored["SAC-jacobian-none-Pendulum-v1-s0"]["final"]["train/u_abs_mean"]
    u_exact = stored["SAC-Pendulum-v1-s0"]["final"]["train/u_abs_mean"]
    assert parts["u pushed to extremes"].holds == (u_none >= 3 and u_none >= 3 * u_exact)
    dadu = stored["SAC-jacobian-none-Pendulum-v1-s0"]["probe"]["dadu"]
    assert parts["gradients saturate"].holds == (dadu < 0.05)
    assert parts["training freezes"].holds is not None
    assert "## The answer" in (tmp_path / "report.md").read_text()
    # the report regenerates from the results file alone, training nothing
    (tmp_path / "report.md").unlink()
    assert STUDIES["missing-jacobian"].run(tmp_path, quick=True, report_only=True) == table


@pytest.mark.slow  # about 10 s: four SAC runs
def test_entropy_collapse_quick_run(tmp_path):
    table = STUDIES["entropy-collapse"].run(tmp_path, quick=True)
    for label in ec.VARIANTS:
        assert f"| {label} " in table
    assert (tmp_path / "report.md").exists() and (tmp_path / "curves-Pendulum-v1.png").exists()
    todo = ec.tasks(("Pendulum-v1",), [0], True)
    parts = ec.answer_parts(ResultStore(tmp_path), todo, ("Pendulum-v1",))
    assert len(parts) == 4 and all(p.holds is not None for p in parts)
    assert "## The answer" in (tmp_path / "report.md").read_text()


@pytest.mark.slow  # about 20 s: eight short runs on two envs
def test_discretization_quick_run(tmp_path):
    from helmsman.studies import discretization as dz

    table = STUDIES["discretization"].run(tmp_path, quick=True)
    rows = [line for line in table.splitlines() if line.startswith("| ")][1:]  # after the header
    assert len(rows) == len(dz.SMALL) * len(dz.VARIANTS)
    assert any("Reacher-v5" in r and "| 121 " in r for r in rows)  # 11 bins on 2 dims: 11^2
    report = (tmp_path / "report.md").read_text()
    # the count table marks the seed's 7-joint arm at 11 bins refused, 3 bins trainable
    pusher = next(line for line in report.splitlines() if line.startswith("| Pusher"))
    assert "2,187" in pusher and "19,487,171" in pusher and "refused" in pusher
    assert {"action-traces.png", "curves-Pendulum-v1.png", "curves-Reacher-v5.png"} <= {
        p.name for p in tmp_path.glob("*.png")
    }
    parts = dz.answer_parts(ResultStore(tmp_path), dz.tasks(dz.SMALL, [0], True), dz.SMALL)
    counts = {p.env: p.holds for p in parts if p.part == "K^m explodes"}
    assert counts == {"Pendulum-v1": False, "Reacher-v5": False}  # 11 and 121 joint actions
    assert all(p.holds is not None for p in parts)


def test_discretization_counts_match_dqn_grid_refusal():
    from helmsman.algos import dqn_grid
    from helmsman.studies import discretization as dz

    for m in dz.SUITE.values():
        for k in dz.GRID_BINS:
            refused = "refused" in dz.count_table().split(f"{k**m:,} (")[1].split(")")[0]
            if refused:
                with pytest.raises(HelmsmanError):
                    dqn_grid.check_grid(k, m, 256, 256, dz.MAX_ACTIONS, "env")
            else:
                assert dqn_grid.check_grid(k, m, 256, 256, dz.MAX_ACTIONS, "env") == k**m


@pytest.mark.slow  # about 15 s: ten short runs and two SB3 peers on Pendulum, two at a time
def test_smoothness_quick_run(tmp_path, monkeypatch):
    from helmsman.studies import smoothness as sm

    table = STUDIES["smoothness"].run(tmp_path, quick=True, jobs=2)  # two worker processes
    rows = {
        line.split("|")[2].strip(): line
        for line in table.splitlines()
        if line.startswith("| Pendulum-v1")
    }
    assert {v.label for v in sm.VARIANTS} <= set(rows)
    # the filtered policy is the plain one evaluated behind the filter: no run of its own
    assert not any("lowpass" in p.name for p in (tmp_path / "runs").iterdir())
    assert all(
        rows[label].split("|")[5].strip() == "" for label in ("TD3", "SAC", "PPO")
    )  # no change vs itself
    assert rows["SAC + CAPS"].split("|")[5].strip().endswith("%")
    # each training's result keeps its second-half means beside its final evaluation
    # all in one results file, none in the per-training files of the old layout
    assert (tmp_path / "results.json").is_file() and not (tmp_path / "results").exists()
    stored = ResultStore(tmp_path).get("TD3-Pendulum-v1-s0")
    history = [
        v for _, v in read_metrics(tmp_path / "runs" / "TD3-Pendulum-v1-s0")["eval/action_jerk"]
    ]
    assert (
        stored["late/action_jerk"] == pytest.approx(history[-1]) and "jerk, 2nd-half evals" in table
    )
    # and the code it came from, which the report counts per env
    from helmsman.studies._report import code_version

    assert stored["code"] == code_version() and code_version()
    assert stored["seconds"] > 0  # what the estimate of the training left goes by
    assert f"Pendulum-v1: {code_version()} (" in table
    # and the CPU it ran on: another CPU's kernels round differently, so it is another draw
    from helmsman.studies._report import cpu_model

    assert (
        stored["cpu"] == cpu_model()
        and f"CPUs of the results: Pendulum-v1: {cpu_model()} (" in table
    )
    # the SB3 peers train only where Stable-Baselines3 is installed (the 'bench' extra, not 'dev');
    # without it the report counts them as missing and says how to get them
    n_trainings, peers = len(sm.plan(("Pendulum-v1",), [0])), len(sm.PEERS)
    if sm.sb3_installed():
        assert f"Trainings stored: Pendulum-v1: {n_trainings} of {n_trainings}." in table
    else:
        assert f"Trainings stored: Pendulum-v1: {n_trainings - peers} of {n_trainings} " in table
        assert (
            f"The {peers} SB3 peer trainings need Stable-Baselines3, which is not installed"
            in table
        )
        assert not any(line.startswith("| Pendulum-v1 | SB3") for line in table.splitlines())
        assert "Training left" not in table  # nothing this machine can train is left
    assert (tmp_path / "report.md").exists() and (tmp_path / "return-vs-jerk.png").exists()
    grid = (tmp_path / "report.md").read_text().split("## CAPS weights")[1]
    for algo, weights in sm.CAPS_GRIDS[
        "Pendulum-v1"
    ].items():  # plain (0), --caps's default and the grid's weights, per algorithm
        found = {
            line.split("|")[3].strip()
            for line in grid.splitlines()
            if [c.strip() for c in line.split("|")[1:3]] == ["Pendulum-v1", algo.upper()]
        }
        default = ALGORITHMS[algo].config.caps_default  # the '+ CAPS' runs
        assert found == {f"{w:g}" for w in (0.0, default, *weights)}, (algo, found)
    # one best weight per algorithm (the plain one always qualifies)
    rows = [line for line in grid.splitlines() if line.startswith("| ")]
    assert sum(line.split("|")[-2].strip() == "best" for line in rows) == len(
        sm.CAPS_GRIDS["Pendulum-v1"]
    )

    # a rerun (as after a cut) reads the finished runs instead of training them again
    def no_training(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    real_train_run = sm.train_run
    monkeypatch.setattr(sm, "train_run", no_training)
    # the SB3 peers' results are stored too (without SB3 a rerun asks for them again, and gets none)
    monkeypatch.setattr(
        sm, "sb3_peer", no_training if sm.sb3_installed() else lambda *a, **kw: None
    )
    again = STUDIES["smoothness"].run(tmp_path, quick=True)
    assert again == table
    # a study folder of the old layout (a JSON file per training in results/) is read, and moved
    # into the one file
    store = ResultStore(tmp_path)
    (tmp_path / "results" / "superseded").mkdir(parents=True)
    for name in store:
        (tmp_path / "results" / f"{name}.json").write_text(json.dumps(store.get(name), indent=1))
    (tmp_path / "results" / "superseded" / "old-recipe1.json").write_text('{"eval/return": -1.0}')
    (tmp_path / "results.json").unlink()
    assert STUDIES["smoothness"].run(tmp_path, quick=True) == table
    assert not (tmp_path / "results").exists() and ResultStore(tmp_path).get(name) == store.get(
        name
    )
    assert ResultStore(tmp_path).superseded("old-recipe1") == {"eval/return": -1.0}
    # the filter rows' results are stored: the results file alone (no runs) gives the same table
    shutil.rmtree(tmp_path / "runs")
    assert STUDIES["smoothness"].run(tmp_path, quick=True) == table
    # a filter row with neither its result nor its plain run's checkpoint trains that plain run,
    # and only it
    ResultStore(tmp_path).pop(f"TD3-{sm.slug(sm.FILTER)}-Pendulum-v1-s0")
    trained = []
    monkeypatch.setattr(
        sm,
        "train_run",
        lambda out, algo, label, *a, **kw: (
            trained.append(label) or real_train_run(out, algo, label, *a, **kw)
        ),
    )
    STUDIES["smoothness"].run(tmp_path, quick=True)
    assert trained == ["TD3"]
    assert f"TD3-{sm.slug(sm.FILTER)}-Pendulum-v1-s0" in ResultStore(tmp_path)
    # storing a plain run trained again drops the filter result that measured the policy it replaces
    sac_filter, sac = (
        f"SAC-{sm.slug(sm.FILTER)}-Pendulum-v1-s0",
        sm.Task("Pendulum-v1", 0, "SAC", "sac"),
    )
    assert sac_filter in ResultStore(tmp_path)
    sm.store_result(ResultStore(tmp_path), sac, sm.perform(tmp_path, sac, quick=True))
    assert sac_filter not in ResultStore(tmp_path)
    # --report-only beside a study still training: a plain run without its final checkpoint yet
    # (its checkpoints folder made) leaves its filter row out instead of failing to load it
    ResultStore(tmp_path).pop(f"PPO-{sm.slug(sm.FILTER)}-Pendulum-v1-s0")
    shutil.rmtree(tmp_path / "runs" / "PPO-Pendulum-v1-s0", ignore_errors=True)
    (tmp_path / "runs" / "PPO-Pendulum-v1-s0" / "checkpoints").mkdir(parents=True)
    monkeypatch.setattr(sm, "train_run", no_training)
    labels = {
        line.split("|")[2].strip()
        for line in STUDIES["smoothness"].run(tmp_path, quick=True, report_only=True).splitlines()
        if line.startswith("| Pendulum-v1")
    }
    assert f"PPO + {sm.FILTER}" not in labels and "PPO" in labels
    # --report-only trains nothing: a missing result leaves its row out
    ResultStore(tmp_path).pop("SAC-CAPS-Pendulum-v1-s0")
    monkeypatch.setattr(sm, "train_run", no_training)
    partial = STUDIES["smoothness"].run(tmp_path, quick=True, report_only=True)
    labels = {
        line.split("|")[2].strip()
        for line in partial.splitlines()
        if line.startswith("| Pendulum-v1")
    }
    assert "SAC + CAPS" not in labels and "SAC" in labels and f"SAC + {sm.FILTER}" in labels
    stored = n_trainings - 1 - (0 if sm.sb3_installed() else peers)
    assert f"Pendulum-v1: {stored} of {n_trainings} (seed 0 {stored}/{n_trainings})." in partial
    assert (
        "Training left: 1 training, about " in partial and "no stored run" not in partial
    )  # SAC's other runs go by


@pytest.fixture
def plain_study(monkeypatch):
    """A study that takes none of the optional flags (its run has only out, quick, seed)."""
    import types

    from helmsman import studies

    module = types.ModuleType("plain", "A study of nothing.")
    module.run = lambda out, quick=False, seed=0: "| table |"
    monkeypatch.setitem(studies.STUDIES, "plain", module)
    return "plain"


@pytest.mark.parametrize("flags, match", [
    (["--report-only"], "stores no runs to report on; drop --report-only"),
    (["--hours", "1"], "stores no runs to resume after a stop; drop --hours"),
    (["--envs", "Hopper-v5"], "runs its own envs; drop --envs"),
    (["--seeds", "2"], "sets its own seeds; drop --seeds"),
    (["--jobs", "2"], "trains one run at a time; drop --jobs"),
])
def test_flags_are_refused_by_a_study_that_does_not_take_them(tmp_path, plain_study, flags,
                                                               match):
    with pytest.raises(HelmsmanError, match=match):
        main([plain_study, "--out", str(tmp_path), *flags])
    assert main([plain_study, "--out", str(tmp_path)]) == 0


@pytest.mark.parametrize("flags, match", [(["--hours", "0"], "--hours must be more than 0, got 0"),
                                          (["--seeds", "0"], "--seeds must be 1 or more, got 0")])
def test_hours_and_seeds_are_refused_when_not_positive(tmp_path, flags, match):
    with pytest.raises(HelmsmanError, match=match):
        main(["missing-jacobian", "--out", str(tmp_path), "--quick", *flags])


def test_a_run_stopped_at_its_deadline_checkpoints_and_resumes_exactly(tmp_path):
    import time

    settings = {**_report.sac_settings(quick=True), "log_every": 50}
    whole = _report.train_run(tmp_path / "whole", "sac", "late", "Pendulum-v1", 0, settings)
    cut = _report.train_run(
        tmp_path, "sac", "late", "Pendulum-v1", 0, settings,
        callbacks=_report.deadlines(time.time())
    )
    assert cut.cut and cut.error is None and cut.policy is None
    assert _report.cut_run(
        cut.run_dir, "sac", "Pendulum-v1", 0, settings
    )  # a checkpoint short of its steps
    resumed = _report.train_run(tmp_path, "sac", "late", "Pendulum-v1", 0, settings,
                                resume_cut=True,
                                callbacks=_report.deadlines(time.time() + 3600))
    assert not resumed.cut and resumed.policy is not None
    assert resumed.metrics["eval/return"] == whole.metrics["eval/return"]


def test_smoothness_hours_keep_what_cannot_resume_from_running_past_the_deadline(
    tmp_path, monkeypatch
):
    from helmsman.studies import smoothness as sm

    envs, started = ("Pendulum-v1",), []
    tasks = sm.plan(envs, [0])
    peers = [i for i, t in enumerate(tasks) if t.peer]
    guess = {
        peers[0]: 2000.0,
        peers[1]: 3000.0,
    }  # 1.5 x 2000 s fits in an hour, 1.5 x 3000 s does not
    long, cut = (
        next(i for i, t in enumerate(tasks) if t.name == name)
        for name in ("TD3-Pendulum-v1-s0", "SAC-Pendulum-v1-s0")
    )
    guess[long] = guess[cut] = 5000.0  # does not fit: but the cut run has only a fifth of that left
    steps = sm.settings("sac", "Pendulum-v1", quick=True)["steps"]
    (tmp_path / "runs" / tasks[cut].name).mkdir(parents=True)
    (tmp_path / "runs" / tasks[cut].name / "metrics.csv").write_text(
        f"step,wall_time,metric,value\n{steps // 2},1.0,eval/return,-1\n"
        f"{steps * 4 // 5},2.0,eval/return,-1\n"
    )
    assert sm.done_share(tmp_path, tasks[cut], quick=True) == pytest.approx(0.8)
    monkeypatch.setattr(
        sm,
        "estimates",
        lambda out, tasks, results: [guess.get(i, 600.0) for i in range(len(tasks))],
    )

    def perform(out, task, quick, deadline=None):
        started.append(task.name)
        assert deadline is not None and deadline > 3000 + __import__("time").time()
        return None  # as a training cut at its deadline returns

    monkeypatch.setattr(sm, "perform", perform)
    sm.run(tmp_path, quick=True, envs=envs, hours=1.0)
    assert tasks[peers[0]].name in started and tasks[peers[1]].name not in started
    assert tasks[cut].name in started and tasks[long].name not in started
    assert len(started) == len(tasks) - 2  # the rest fit
    started.clear()
    sm.run(tmp_path, quick=True, envs=envs, hours=1e-9)  # past its deadline at once: nothing starts
    assert started == []
    with pytest.raises(HelmsmanError, match="--hours must be more than 0"):
        sm.run(tmp_path, quick=True, envs=envs, hours=0.0)


@pytest.mark.parametrize("took, all_start", [(100.0, True), (1000.0, False)])
def test_smoothness_hours_scale_the_estimates_by_how_fast_this_machine_trains(
    tmp_path, monkeypatch, took, all_start
):
    from helmsman.studies import smoothness as sm

    envs, started = ("Pendulum-v1",), []
    tasks = sm.plan(envs, [0])
    first = next(i for i, t in enumerate(tasks) if t.name == "SAC-Pendulum-v1-s0")
    # 1000 s fits in an hour, 5000 s does not; a peer's 1.5 x 3000 s neither, scaled or not (it
    # cannot stop at the deadline)
    guess = {
        i: (1000.0 if i == first else 3000.0 if t.peer else 5000.0) for i, t in enumerate(tasks)
    }
    monkeypatch.setattr(
        sm, "estimates", lambda out, tasks, results: [guess.get(i) for i in range(len(tasks))]
    )

    def perform(out, task, quick, deadline=None):
        started.append(task.name)
        return {
            **{k: -1.0 for k in sm.METRICS},
            "seconds": took,
        }  # 1000 s were guessed for the first

    monkeypatch.setattr(sm, "perform", perform)
    sm.run(tmp_path, quick=True, envs=envs, hours=1.0)
    assert started[0] == tasks[first].name
    # at a tenth of the stored times, 5000 s become 500 s: every helmsman training fits; at the
    # stored times none
    assert (
        sorted(started) == sorted(t.name for t in tasks if not t.peer)
        if all_start
        else started == [tasks[first].name]
    )
    assert sm.pace([1000.0, None, 400.0], {0: 100.0, 2: 100.0}) == pytest.approx((0.1 + 0.25) / 2)
    assert sm.pace([1000.0], {}) == 1.0


def test_smoothness_late_metrics_average_the_second_half_of_a_finished_run(tmp_path):
    from helmsman.studies import smoothness as sm

    rows = ["step,time,metric,value"]
    for step, ret, jerk in (
        (100, -900.0, 0.9),
        (200, -300.0, 1.2),
        (300, -200.0, 0.1),
        (400, -150.0, 0.2),
    ):
        rows += [f"{step},0,eval/return,{ret}", f"{step},0,eval/action_jerk,{jerk}"]
    (tmp_path / "metrics.csv").write_text("\n".join(rows) + "\n")
    late = sm.late_metrics(tmp_path, 400, -150.0)
    assert late == pytest.approx(
        {"late/return": -175.0, "late/action_jerk": 0.15}
    )  # steps 300 and 400
    assert sm.late_metrics(tmp_path, 500, -150.0) is None  # not finished
    assert sm.late_metrics(tmp_path, 400, -151.0) is None  # another run's result (a stale folder)


def test_smoothness_results_follow_their_caps_weights_when_a_default_moves(tmp_path, monkeypatch):
    from helmsman.studies import smoothness as sm

    store, envs = ResultStore(tmp_path), ("Pendulum-v1",)

    def put(name, value, **extra):
        store.put(name, {"eval/return": value, **extra})

    sac_default = ALGORITHMS["sac"].config.caps_default
    put(
        "SAC-CAPS-Pendulum-v1-s0", -1.0, caps_weights=[sac_default] * 2
    )  # '+ CAPS' at the default of its time
    (tmp_path / "runs" / "SAC-CAPS-Pendulum-v1-s0").mkdir(parents=True)
    new = next(w for w in sm.CAPS_GRIDS["Pendulum-v1"]["sac"] if w != sac_default)
    old_name, new_name = (
        f"SAC-CAPSx{sm.slug(f'{w:g}')}-Pendulum-v1-s0" for w in (sac_default, new)
    )
    put(new_name, -3.0)  # a grid weight: explicit, needs no record
    assert (
        sm.rehome(store, sm.plan(envs, [0]), envs, [0]) == []
    )  # nothing moves at today's defaults
    assert store.get("SAC-CAPS-Pendulum-v1-s0")["eval/return"] == -1.0
    put("TD3-CAPS-Pendulum-v1-s0", -5.0, caps_weights=[0.5, 0.5])  # a weight no task trains now
    (tmp_path / "runs" / "TD3-CAPS-Pendulum-v1-s0").mkdir()

    monkeypatch.setattr(
        ALGORITHMS["sac"].config, "caps_default", new
    )  # the default moves to a grid weight
    tasks = sm.plan(envs, [0])
    assert new_name not in {t.name for t in tasks} and old_name in {t.name for t in tasks}
    moves = sm.rehome(store, tasks, envs, [0])
    read = ResultStore(tmp_path).sections["trainings"]  # as written to the file
    assert read[old_name] == {"eval/return": -1.0, "caps_weights": [sac_default] * 2}
    assert read["SAC-CAPS-Pendulum-v1-s0"] == {"eval/return": -3.0, "caps_weights": [new] * 2}
    assert (tmp_path / "runs" / old_name).is_dir() and new_name not in read
    assert "TD3-CAPS-Pendulum-v1-s0" not in read  # trained anew, its result kept aside
    assert (
        ResultStore(tmp_path).superseded("TD3-CAPS-Pendulum-v1-s0-caps0.5-0.5")["eval/return"]
        == -5.0
    )
    assert (
        tmp_path / "runs" / "superseded" / "TD3-CAPS-Pendulum-v1-s0-caps0.5-0.5"
    ).is_dir()  # its run, aside too
    assert not (
        tmp_path / "runs" / "TD3-CAPS-Pendulum-v1-s0"
    ).exists()  # so that it trains in a fresh folder
    assert len(moves) == 3 and sm.rehome(store, tasks, envs, [0]) == []  # settled
    # a training records the weights its name meant
    assert sm.Task("Pendulum-v1", 0, "SAC + CAPS", "sac", {"caps": True}).caps_weights == [new] * 2
    assert sm.Task("Pendulum-v1", 0, "SAC", "sac", {"noise": "pink"}).caps_weights == [0.0, 0.0]


def test_smoothness_peer_results_of_an_older_recipe_are_set_aside_and_trained_again(
    tmp_path, monkeypatch
):
    from helmsman.studies import smoothness as sm

    envs = ("Pendulum-v1",)
    tasks = sm.plan(envs, [0])
    sac, ppo = (next(t for t in tasks if t.peer and t.algo == algo) for algo in ("sac", "ppo"))
    store = ResultStore(tmp_path)
    store.put(sac.name, {"eval/return": -170.0})  # no recipe recorded: version 1
    store.put(ppo.name, {"eval/return": -1500.0})
    moves = sm.old_peers_aside(store, tasks)
    assert sm.PEER_RECIPES == {"sac": 1, "ppo": 2} and len(moves) == 1 and ppo.name in moves[0]
    assert sac.name in ResultStore(tmp_path) and ppo.name not in ResultStore(tmp_path)
    kept = ResultStore(tmp_path).superseded(f"{ppo.name}-recipe1")
    assert kept["eval/return"] == -1500.0  # kept, not deleted
    assert sm.old_peers_aside(store, tasks) == []  # settled
    # a peer trained now records its recipe, so it stays
    monkeypatch.setattr(sm, "sb3_peer", lambda *a: {k: 0.0 for k in sm.METRICS})
    result = sm.perform(tmp_path, ppo, quick=True)
    assert result["peer_recipe"] == 2
    sm.store_result(store, ppo, result)
    assert sm.old_peers_aside(store, tasks) == []


def test_smoothness_ppo_peer_trains_with_helmsmans_normalization_schedule_and_gsde_settings(
    monkeypatch,
):
    """SB3's PPO gets what helmsman's plain PPO preset trains with (VecNormalize of observations
    and rewards, the annealed learning rate) and helmsman's gSDE draw frequency and initial noise
    std; its evaluation sees the observations normalized by the statistics it trained with."""
    pytest.importorskip("stable_baselines3")
    import numpy as np
    import stable_baselines3
    from stable_baselines3.common.vec_env import VecNormalize

    from helmsman.studies import smoothness as sm

    made, seen = {}, []

    class SpyPPO:
        def __init__(self, policy, env, **kwargs):
            made.update(kwargs, env=env)

        def learn(self, total_timesteps):
            made["steps"] = total_timesteps
            env = made["env"]
            env.reset()
            for _ in range(30):
                env.step(np.stack([env.action_space.sample() for _ in range(env.num_envs)]))
            env.obs_rms.mean[:], env.obs_rms.var[:] = (
                1e3,
                1.0,
            )  # statistics that push every input to the clip

        def predict(self, obs, deterministic=True):
            seen.append(obs)
            return np.zeros(made["env"].action_space.shape, np.float32), None

    monkeypatch.setattr(stable_baselines3, "PPO", SpyPPO)
    base = sm.settings("ppo", "Reacher-v5", quick=True)
    cfg = ALGORITHMS["ppo"].make_config("Reacher-v5", seed=0, **base)
    assert cfg.norm_obs and cfg.norm_reward and cfg.anneal_lr  # what the MuJoCo preset trains with
    final = sm.sb3_peer("ppo", "Reacher-v5", 0, base, quick=True)
    env = made["env"]
    assert (
        isinstance(env, VecNormalize)
        and env.norm_obs
        and env.norm_reward
        and env.gamma == cfg.gamma
    )
    assert (
        env.num_envs == cfg.num_envs and not env.training
    )  # evaluation does not move the statistics
    assert made["learning_rate"](1.0) == pytest.approx(cfg.lr) and made["learning_rate"](
        0.25
    ) == pytest.approx(cfg.lr / 4)
    assert made["use_sde"] and made["sde_sample_freq"] == cfg.gsde_sample_freq == 4
    assert made["policy_kwargs"]["log_std_init"] == pytest.approx(
        cfg.init_log_std - 0.5 * math.log(cfg.hidden[-1])
    )
    assert (
        made["n_steps"],
        made["batch_size"],
        made["n_epochs"],
        made["clip_range"],
        made["steps"],
    ) == (cfg.n_steps, cfg.batch_size, cfg.n_epochs, cfg.clip_coef, cfg.steps)
    # the policy saw the observations normalized by those statistics, not the raw ones
    assert seen and all(np.all(o == -env.clip_obs) for o in seen)
    assert np.isfinite(final["eval/return"]) and "eval/action_jerk" in final


def test_smoothness_estimates_the_training_left_from_the_stored_runs(tmp_path):
    from helmsman.studies import smoothness as sm

    tasks = sm.plan(("Pendulum-v1", "Hopper-v5"), [0, 1])
    seconds = {
        t.label: 60.0 * (i + 1)
        for i, t in enumerate(tasks)
        if (t.env, t.seed) == ("Pendulum-v1", 0)
    }
    results = [
        {"seconds": seconds[t.label]} if (t.env, t.seed) == ("Pendulum-v1", 0) else None
        for t in tasks
    ]
    # a result from before results kept their time: the span of its run folder's metrics.csv
    first = next(i for i, t in enumerate(tasks) if t.name == "TD3-Pendulum-v1-s0")
    (tmp_path / "runs" / "TD3-Pendulum-v1-s0").mkdir(parents=True)
    (tmp_path / "runs" / "TD3-Pendulum-v1-s0" / "metrics.csv").write_text(
        "step,wall_time,metric,value\n1000,100.0,a,1\n2000,190.0,a,2\n3000,700.0,eval/return,3\n"
    )
    results[first] = {}
    assert sm.run_seconds(tmp_path, tasks[first], results[first]) == 600.0
    seconds["TD3"] = 600.0
    pendulum_seed1 = [i for i, t in enumerate(tasks) if (t.env, t.seed) == ("Pendulum-v1", 1)]
    store = ResultStore(tmp_path)
    line = sm.time_left_line(store, tasks, results, 2, pendulum_seed1)
    assert line == (
        f"Training left: {len(pendulum_seed1)} trainings, "
        f"about {sum(seconds.values()) / 2 / 3600:.1f} h at 2 jobs "
        "(from the times of the stored runs of the same env and recipe, else algorithm, "
        "else of another env at the same budget)."
    )
    # Hopper's trainings have no run of their env or budget (Pendulum's are shorter) to go by
    everything = sm.time_left_line(store, tasks, results, 1)
    n_hopper = sum(t.env == "Hopper-v5" for t in tasks)
    assert everything.endswith(
        f", for {len(pendulum_seed1)} of them); {n_hopper} with no stored run of their algorithm "
        "at their budget to go by."
    )
    assert (
        f"Training left: {len(pendulum_seed1) + n_hopper} trainings, "
        f"about {sum(seconds.values()) / 3600:.1f} h at 1 job " in everything
    )
    # a study of HalfCheetah alone goes by the stored Hopper runs (the same budget); its peers by
    # helmsman's
    hopper_sac = sm.Task("Hopper-v5", 0, "SAC", "sac")
    store.put(hopper_sac.name, {"seconds": 1234.0})
    cheetah = sm.plan(("HalfCheetah-v5",), [0])
    guesses = dict(
        zip((t.label for t in cheetah), sm.estimates(store, cheetah, [None] * len(cheetah)),
            strict=True)
    )
    assert guesses["SAC"] == guesses["SAC + CAPS"] == guesses["SB3 SAC + gSDE"] == 1234.0
    assert (
        guesses["TD3"] is None and guesses["SB3 PPO + gSDE"] is None
    )  # nothing of theirs stored at that budget


def frozen_ppid_follow_parent(parent: int) -> None:
    """follow_parent as on Windows, where a child's getppid keeps a dead parent's id."""
    import os

    from helmsman.studies.smoothness import follow_parent

    os.getppid = lambda: parent
    follow_parent(parent)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states from /proc")
@pytest.mark.parametrize("initializer", ["follow_parent", "frozen_ppid_follow_parent"])
def test_smoothness_workers_exit_when_the_study_process_is_killed(tmp_path, initializer):
    import os
    import signal
    import subprocess
    import sys
    import time

    # the study's pool, in a process of its own that the test kills as a user would (kill -9);
    # with getppid frozen, only multiprocessing's parent sentinel can tell the worker
    source = "helmsman.studies.smoothness" if initializer == "follow_parent" else "test_studies"
    script = (
        "import multiprocessing, os, sys, time\n"
        "from concurrent.futures import ProcessPoolExecutor\n"
        f"from {source} import {initializer} as initializer\n"
        "if __name__ == '__main__':\n"
        "    pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context('spawn'),\n"
        "                               initializer=initializer, initargs=(os.getpid(),))\n"
        "    print(pool.submit(os.getpid).result(), flush=True)\n"
        "    pool.submit(time.sleep, 120)\n"
        "    time.sleep(120)\n"
    )
    (tmp_path / "study.py").write_text(script)
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]),
    )
    parent = subprocess.Popen(
        [sys.executable, str(tmp_path / "study.py")], stdout=subprocess.PIPE, text=True, env=env
    )
    worker = int(parent.stdout.readline())

    def alive(pid: int) -> bool:
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False

    assert alive(worker)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 20
    while alive(worker) and time.monotonic() < deadline:
        time.sleep(0.2)
    try:
        assert not alive(worker), "a worker trained on after the study's process was killed"
    finally:
        if alive(worker):
            os.kill(worker, signal.SIGKILL)


def test_smoothness_compares_a_row_with_plain_on_the_same_seeds():
    from helmsman.studies import smoothness as sm

    def result(ret, jerk, late_ret=None, late_jerk=None):
        return {
            "eval/return": ret,
            "eval/action_jerk": jerk,
            "eval/sign_flip_rate": 0.0,
            "eval/high_freq_power": 0.0,
            "late/return": late_ret,
            "late/action_jerk": late_jerk,
        }

    # plain's seed 2 is a failure; the CAPS row lacks seed 2, so it is compared on seeds 0 and 1
    plain = {
        0: result(-100.0, 1.0, -110.0, 1.0),
        1: result(-120.0, 1.0, -130.0, 1.0),
        2: result(-1000.0, 0.1, -900.0, 0.1),
    }
    caps = {0: result(-105.0, 0.5, -150.0, 0.4), 1: result(-120.0, 0.5, -150.0, 0.4)}
    change = sm.against_plain(caps, plain, "eval/return", "eval/action_jerk")
    assert (
        change.change == pytest.approx(100 * (-112.5 + 110.0) / 110.0)
        and change.jerk == 0.5
        and change.smoother
        and change.in_band
    )
    late = sm.against_plain(caps, plain, *sm.LATE)
    assert (
        late.change == pytest.approx(100 * (-150.0 + 120.0) / 120.0)
        and not late.smoother
        and not late.in_band
    )  # 25% below
    assert (
        sm.against_plain(caps, {2: plain[2]}, "eval/return", "eval/action_jerk") is None
    )  # no seed shared
    rows = {
        line.split("|")[2].strip(): [c.strip() for c in line.split("|")[1:-1]]
        for line in sm.results_table(
            {("E", "TD3"): plain, ("E", "TD3 + CAPS"): caps}, ("E",)
        ).splitlines()
        if line.startswith("| E")
    }
    # +- the standard error of the difference of the two seed means (Welch):
    # sqrt(112.5 / 2 + 200 / 2) of 110
    assert change.se == pytest.approx(100 * 12.5 / 110.0) and change.seeds == 2
    assert rows["TD3 + CAPS"][4] == "-2.3% \u00b1 11.4" and rows["TD3 + CAPS"][8] == "yes"
    assert rows["TD3 + CAPS"][11] == "-25.0% \u00b1 8.3" and rows["TD3 + CAPS"][12] == "no"
    assert rows["TD3"][4] == "" and rows["TD3"][12] == ""
    # a seed whose run folder kept no second-half means drops out of that comparison only, and
    # says so
    caps[1]["late/return"] = None
    row = next(
        line
        for line in sm.results_table(
            {("E", "TD3"): plain, ("E", "TD3 + CAPS"): caps}, ("E",)
        ).splitlines()
        if line.startswith("| E ") and "CAPS" in line
    )
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert (
        cells[4] == "-2.3% \u00b1 11.4"
        and cells[11] == f"{100 * (-150.0 + 110.0) / 110.0:+.1f}% (1 of 2 seeds)"
    )  # no SE of 1


def test_a_study_s_results_file_is_written_whole_and_moves_the_old_layout_in(tmp_path, monkeypatch):
    import os

    (tmp_path / "results" / "superseded").mkdir(parents=True)
    (tmp_path / "results" / "a-s0.json").write_text(json.dumps({"eval/return": -1.5}))
    (tmp_path / "results" / "superseded" / "a-s0-recipe1.json").write_text(
        json.dumps({"eval/return": -2.0})
    )
    (tmp_path / "results" / "notes.txt").write_text("mine")  # not a result: left where it is
    store = ResultStore(tmp_path)
    assert store.get("a-s0") == {"eval/return": -1.5} and store.superseded("a-s0-recipe1") == {
        "eval/return": -2.0
    }
    assert [p.name for p in store.migrated] == ["a-s0.json", "a-s0-recipe1.json"]
    assert sorted(p.name for p in (tmp_path / "results").iterdir()) == ["notes.txt"]
    assert json.loads((tmp_path / "results.json").read_text())["trainings"] == {
        "a-s0": {"eval/return": -1.5}
    }
    store.put("b-s0", {"eval/return": 3.0, "caps_weights": [0.3, 0.3]})
    lines = (tmp_path / "results.json").read_text().splitlines()
    assert (
        '  "b-s0": {"eval/return": 3.0, "caps_weights": [0.3, 0.3]}' in lines
    )  # one result a line
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "results",
        "results.json",
    ]  # no temporary left
    # a write that fails midway leaves the previous file whole
    before = (tmp_path / "results.json").read_text()
    monkeypatch.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(OSError("cut")))
    with pytest.raises(OSError, match="cut"):
        store.put("c-s0", {"eval/return": 0.0})
    assert (tmp_path / "results.json").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results", "results.json"]
    monkeypatch.undo()
    assert ResultStore(tmp_path).pop("a-s0") == {"eval/return": -1.5} and "a-s0" not in ResultStore(
        tmp_path
    )
