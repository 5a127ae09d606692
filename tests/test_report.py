"""Reports: the IQM and bootstrap by hand, report numbers against the runs' CSVs, TensorBoard."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from helmsman.algos.sac import SPEC as SAC
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.tools.report import (
    bootstrap_ci,
    find_runs,
    group_runs,
    iqm,
    load_run,
    report,
)
from helmsman.tools.stats import Bootstrap, aggregate_interval
from helmsman.training.metrics import MetricsLogger
from helmsman.training.runs import RunDir, write_config


# -- IQM ------------------------------------------------------------------------------------------
def test_iqm_of_eight_values_is_the_mean_of_the_middle_four():
    values = [8, 1, 7, 2, 6, 3, 5, 100]  # sorted: 1 2 3 5 6 7 8 100
    assert iqm(values) == pytest.approx((3 + 5 + 6 + 7) / 4)


def test_iqm_drops_whole_runs_as_rliable_does():
    # n = 10: int(2.5) = 2 runs dropped from each end, the 3rd to 8th kept whole.
    values = [512, 1, 2, 4, 8, 16, 32, 64, 128, 256]
    assert iqm(values) == pytest.approx((4 + 8 + 16 + 32 + 64 + 128) / 6)  # 42
    # n = 5: one run dropped from each end; n = 3: none (int(0.75) = 0).
    assert iqm([100, 3, 1, 10, 2]) == pytest.approx((2 + 3 + 10) / 3)
    assert iqm([30, 0, 3]) == pytest.approx(11.0)
    assert iqm([7.0]) == 7.0


def test_iqm_matches_scipy_trim_mean_and_works_along_an_axis():
    from scipy.stats import trim_mean

    rng = np.random.default_rng(1)
    for n in (5, 10, 12, 13):
        x = rng.normal(size=(5, n))
        np.testing.assert_allclose(iqm(x, axis=1), trim_mean(x, 0.25, axis=1), rtol=0, atol=0)
        np.testing.assert_allclose(iqm(x.T, axis=0), trim_mean(x, 0.25, axis=1), rtol=1e-15)


# -- bootstrap ------------------------------------------------------------------------------------
def test_bootstrap_ci_holds_the_estimate_shrinks_with_data_and_is_reproducible():
    rng = np.random.default_rng(3)
    small, large = rng.normal(size=10), rng.normal(size=400)
    for statistic in (np.mean, iqm):
        lo, hi = bootstrap_ci(small, statistic)
        assert lo <= statistic(small, axis=0) <= hi
        lo2, hi2 = bootstrap_ci(large, statistic)
        assert lo2 <= statistic(large, axis=0) <= hi2
        assert hi2 - lo2 < 0.5 * (hi - lo)
    assert bootstrap_ci(small, iqm, seed=0) == bootstrap_ci(small, iqm, seed=0)
    assert bootstrap_ci(small, iqm, seed=0) != bootstrap_ci(small, iqm, seed=1)
    assert bootstrap_ci([4.0], iqm) == (4.0, 4.0)


def test_bootstrap_resamples_within_strata_and_over_curves():
    # Every stratified resample keeps three runs of each stratum, so the mean never moves.
    lo, hi = bootstrap_ci([0, 0, 0, 10, 10, 10], np.mean, strata=["a", "a", "a", "b", "b", "b"])
    assert lo == pytest.approx(5.0) and hi == pytest.approx(5.0)
    assert bootstrap_ci([0, 0, 0, 10, 10, 10], np.mean)[0] < 5.0
    curves = np.random.default_rng(4).normal(size=(6, 7))  # [runs, points]
    low, high = bootstrap_ci(curves, np.mean, reps=500)
    assert low.shape == high.shape == (7,)
    assert np.all(low <= curves.mean(0)) and np.all(curves.mean(0) <= high)
    # Each point's interval is the one of that point alone (the same resamples).
    assert (low[3], high[3]) == pytest.approx(bootstrap_ci(curves[:, 3], np.mean, reps=500))


# -- the report against the CSVs ------------------------------------------------------------------
def fake_run(path: Path, seed: int, lr: float, evals: list[tuple[int, float]], steps: int = 300,
             jerks: list[float] | None = None) -> Path:
    """A run folder as training writes it (config.json, metrics.csv), with the given evaluations
    (and ``eval/action_jerk`` at each, where ``jerks`` are given)."""
    cfg = SAC.make_config("Pendulum-v1", None, steps=steps, seed=seed, run_dir=str(path),
                      actor_lr=lr, critic_lr=lr, alpha_lr=lr)
    run = RunDir(path).create()
    write_config(run, "sac", cfg)
    logger = MetricsLogger(run, tensorboard=False)
    for i, (step, value) in enumerate(evals):
        logger.log(step - 50, {"rollout/ep_return": value - 1.0})
        logger.log(
            step,
            {
                "eval/return": value,
                "eval/return_std": 0.0,
                **({"eval/action_jerk": jerks[i]} if jerks else {}),
            },
        )
    logger.close()
    return path


@pytest.fixture
def fake_sweep(tmp_path) -> Path:
    rng = np.random.default_rng(5)
    root = tmp_path / "sweep"
    for lr in (1e-3, 3e-4):
        for seed in range(5):
            values = rng.normal(-500 if lr == 3e-4 else -200, 80, size=3)
            fake_run(root / f"lr={lr!r}" / f"seed-{seed}", seed, lr,
                     list(zip([100, 200, 300], values, strict=True)))
    # One run of lr=1e-3 stopped at step 200: kept at its last evaluation, and named.
    fake_run(root / "lr=0.001" / "seed-5", 5, 1e-3, [(100, -300.0), (200, -250.0)])
    return root


def csv_finals(root: Path) -> dict[float, list[float]]:
    """The last eval/return of every run under ``root``, by actor_lr, read with the csv module."""
    out: dict[float, list[float]] = {}
    for config in sorted(root.rglob("config.json")):
        lr = json.loads(config.read_text())["config"]["actor_lr"]
        with (config.parent / "metrics.csv").open(newline="") as f:
            rows = [r for r in csv.DictReader(f) if r["metric"] == "eval/return"]
        out.setdefault(lr, []).append(float(rows[-1]["value"]))
    return out


def test_report_numbers_match_a_recomputation_from_metrics_csv(fake_sweep, tmp_path):
    result = report([fake_sweep], tmp_path / "out")
    finals = csv_finals(fake_sweep)
    by_label = {s["label"]: s for s in result.settings}
    assert set(by_label) == {
        "lr=0.001",
        "lr=0.0003",
    }  # three learning rates moving together: one alias
    for lr, values in finals.items():
        s = by_label[f"lr={lr!r}"]
        x = np.array(values)
        assert s["n"] == len(x) == (6 if lr == 1e-3 else 5)
        assert s["mean"] == pytest.approx(x.mean())
        assert s["median"] == pytest.approx(np.median(x))
        cut = len(x) // 4  # whole runs trimmed from each end, as rliable's IQM
        assert s["iqm"] == pytest.approx(np.sort(x)[cut:len(x) - cut].mean())
        assert s["iqm_ci"][0] <= s["iqm"] <= s["iqm_ci"][1]
        assert s["mean_ci"][0] <= s["mean"] <= s["mean_ci"][1]
        in_order = np.array([r["final"] for r in s["runs"]])  # the report's run order: by seed
        assert sorted(in_order) == sorted(x)
        est = aggregate_interval(in_order[:, None], Bootstrap(10_000, 0))
        assert s["iqm_ci"] == [est.low[0], est.high[0]]
    assert any("stopped at step 200 of 300" in n for n in result.notes)
    for name in ("learning_curves.png", "report.md", "report.json"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["settings"] == json.loads(json.dumps(result.settings))
    assert "| lr=0.0003 | 5 |" in (tmp_path / "out" / "report.md").read_text()
    # Reproducible: a second report gives the same intervals.
    assert report([fake_sweep], tmp_path / "again").settings == result.settings


def test_bootstrap_intervals_do_not_depend_on_run_order(fake_sweep, tmp_path):
    runs = [load_run(p, "eval/return", "steps") for p in find_runs([fake_sweep])]
    forward = [s.summary() for s in group_runs(runs)]
    backward = [s.summary() for s in group_runs(runs[::-1])]
    assert [s["iqm_ci"] for s in forward] == [s["iqm_ci"] for s in backward]


def test_curves_are_interpolated_only_where_every_run_has_data(fake_sweep):
    runs = [load_run(p, "eval/return", "steps") for p in find_runs([fake_sweep / "lr=0.001"])]
    (setting,) = group_runs(runs)
    grid, mean, low, high = setting.curve()
    np.testing.assert_array_equal(grid, [100, 200])  # the stopped run ends at 200
    at_200 = [r.y[list(r.steps).index(200)] for r in runs]
    assert mean[1] == pytest.approx(np.mean(at_200))
    assert np.all(low <= mean) and np.all(mean <= high)


def test_wall_time_axis_and_the_cli(fake_sweep, tmp_path, capsys):
    assert (
        main(["report", str(fake_sweep), "--out", str(tmp_path / "wall"), "--x", "wall_time"]) == 0
    )
    printed = capsys.readouterr().out
    assert "| setting | runs |" in printed and "lr=0.0003" in printed
    runs = [load_run(p, "eval/return", "wall_time") for p in find_runs([fake_sweep])]
    assert all(r.x[0] >= 0 and np.all(np.diff(r.x) >= 0) for r in runs)


def test_the_table_gives_the_mean_jerk_at_the_final_evaluation_where_every_run_logged_it(tmp_path):
    root = tmp_path / "runs"
    fake_run(root / "a0", 0, 1e-3, [(100, -300.0), (200, -200.0)], jerks=[0.5, 0.25])
    fake_run(root / "a1", 1, 1e-3, [(100, -320.0), (200, -210.0)], jerks=[0.4, 0.75])
    fake_run(root / "b0", 0, 3e-4, [(100, -400.0), (200, -350.0)], jerks=[0.1, 0.02])
    result = report([root], tmp_path / "out")
    by_lr = {s["fields"]["lr"]: s for s in result.settings}
    assert by_lr[1e-3]["action_jerk"] == pytest.approx(0.5) and by_lr[3e-4][
        "action_jerk"
    ] == pytest.approx(0.02)
    assert sorted(r["action_jerk"] for r in by_lr[1e-3]["runs"]) == [
        0.25,
        0.75,
    ]  # the last evaluation's, not the mean
    header, _, *rows = result.table.splitlines()
    assert header.endswith("| mean eval/action_jerk |") and all(
        row.count("|") == header.count("|") for row in rows
    )
    assert any(row.endswith("| 0.02 |") for row in rows) and any(
        row.endswith("| 0.5 |") for row in rows
    )
    # one run without it: the setting has no mean jerk, and the table no such column
    fake_run(root / "b1", 1, 3e-4, [(100, -390.0), (200, -340.0)])
    again = report([root], tmp_path / "again")
    assert {s["fields"]["lr"]: s["action_jerk"] for s in again.settings}[3e-4] is None
    assert "action_jerk" not in again.table
    # a report of the jerk itself has no second jerk column
    assert (
        report([root / "a0"], tmp_path / "jerk", metric="eval/action_jerk").table.count(
            "action_jerk"
        )
        == 1
    )


def test_report_errors_are_one_sentence(tmp_path, capsys):
    assert main(["report", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 1
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    with pytest.raises(HelmsmanError, match="no run folders"):
        report([tmp_path / "empty"], tmp_path / "o")


# -- TensorBoard ----------------------------------------------------------------------------------
def test_tensorboard_events_hold_the_csv_eval_returns(pendulum_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(RunDir(pendulum_run).tb), size_guidance={"scalars": 0})
    acc.Reload()
    tb = [(e.step, e.value) for e in acc.Scalars("eval/return")]
    with RunDir(pendulum_run).metrics.open(newline="") as f:
        rows = [
            (int(r["step"]), float(r["value"]))
            for r in csv.DictReader(f)
            if r["metric"] == "eval/return"
        ]
    assert len(rows) >= 2 and [s for s, _ in tb] == [s for s, _ in rows]
    np.testing.assert_allclose(
        [v for _, v in tb], [v for _, v in rows], rtol=1e-6
    )  # TB stores float32


def test_a_report_of_mixed_runs_labels_each_by_algorithm_env_and_what_differs(tmp_path):
    """Runs of several algorithms on two envs: labels stay short (no field of another algorithm)
    and every env gets its own panel."""
    from helmsman.algos import ALGORITHMS

    rng = np.random.default_rng(0)
    runs = []
    for algo, env, extra in (
        ("sac", "Pendulum-v1", {}),
        ("td3", "Pendulum-v1", {}),
        ("td3", "Pendulum-v1", {"tau": 0.01}),
        ("ppo", "InvertedPendulum-v5", {}),
        ("ppo", "InvertedPendulum-v5", {"lr": 1e-3}),
    ):
        cfg = ALGORITHMS[algo].make_config(env, None, steps=300, run_dir="", **extra)
        for seed in (0, 1):
            run = RunDir(tmp_path / f"{algo}-{env}-{len(runs)}-s{seed}").create()
            write_config(run, algo, cfg)
            logger = MetricsLogger(run, tensorboard=False)
            for step in (100, 200, 300):
                logger.log(
                    step,
                    {"eval/return": float(rng.normal(-300 if env == "Pendulum-v1" else 500, 50))},
                )
            logger.close()
        runs.append(algo)
    result = report([tmp_path], tmp_path / "report")
    labels = sorted(s["label"] for s in result.settings)
    assert labels == [
        "PPO InvertedPendulum-v5 lr=0.0003",
        "PPO InvertedPendulum-v5 lr=0.001",
        "SAC Pendulum-v1",
        "TD3 Pendulum-v1 tau=0.005",
        "TD3 Pendulum-v1 tau=0.01",
    ], labels
    assert (tmp_path / "report" / "learning_curves.png").stat().st_size > 0
