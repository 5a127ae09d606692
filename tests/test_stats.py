"""rliable's statistics: the estimators by hand and on rliable's published example, helmsman's
implementation against rliable's on the same inputs and seed, and the report that uses them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from helmsman.algos import ALGORITHMS
from helmsman.errors import HelmsmanError
from helmsman.tools import stats
from helmsman.tools.cli import main
from helmsman.tools.report import report
from helmsman.tools.stats import Bootstrap
from helmsman.training.metrics import MetricsLogger
from helmsman.training.runs import RunDir, write_config


def rliable():
    """rliable's ``(library, metrics)``, or skip where it does not import."""
    modules = stats.rliable_modules()
    if modules is None:
        pytest.skip("rliable is not installed (pip install 'helmsman[stats]')")
    return modules


SHAPES = [(10, 1), (5, 16), (7, 3), (4, 2), (3, 5)]


def scores(shape, seed=0):
    return np.random.default_rng(seed).normal(size=shape)


# -- the estimators by hand ------------------------------------------------------------------------
def test_the_iqm_trims_whole_runs_a_float64_hand_computation():
    x = np.array([[9.0, 0.5, 4.0], [1.0, 7.0, 2.0], [100.0, -3.0, 6.0]])  # 9 values
    # int(0.25 * 9) = 2 whole values off each end: -3, 0.5 and 9, 100 go; 1, 2, 4, 6, 7 stay.
    assert stats.trim_mean25(x) == (1.0 + 2.0 + 4.0 + 6.0 + 7.0) / 5
    # 10 values: int(2.5) = 2 off each end (a fractional IQM would weigh the 3rd and 8th half).
    y = np.array([512.0, 1, 2, 4, 8, 16, 32, 64, 128, 256])[:, None]
    assert stats.trim_mean25(y) == (4 + 8 + 16 + 32 + 64 + 128) / 6
    assert stats.trim_mean25([[3.0], [1.0], [2.0]]) == 2.0  # int(0.75) = 0: the plain mean
    point = stats.aggregate(x)
    task_means = np.array([110.0 / 3, 4.5 / 3, 12.0 / 3])
    assert point[1] == pytest.approx(task_means.mean(), rel=1e-15)
    assert point[2] == pytest.approx(np.median(task_means), rel=1e-15)
    assert point[3] == pytest.approx(1 - np.mean(np.minimum(x, 1.0)), rel=1e-15)


def test_probability_of_improvement_against_a_hand_count():
    x = np.array([[1.0, 5.0], [3.0, 5.0], [4.0, 0.0]])  # 3 runs, 2 envs
    y = np.array([[2.0, 5.0], [3.0, 1.0]])  # 2 runs
    # env 0: pairs (x, y) won by x: 1>2 no, 1>3 no, 3>2 yes, 3=3 half, 4>2, 4>3 yes -> 3.5 / 6
    # env 1: 5=5 half, 5>1, 5=5 half, 5>1, 0<5, 0<1 -> 3 / 6
    assert stats.probability_of_improvement(x, y) == pytest.approx((3.5 / 6 + 3 / 6) / 2)
    assert stats.probability_of_improvement(x, x) == 0.5
    with pytest.raises(ValueError, match="tasks"):
        stats.probability_of_improvement(x, y[:, :1])


def test_rliables_published_example():
    """rliable's own tests (tests/rliable/metrics_test.py in google-research/rliable) publish
    these scores and numbers."""
    x = np.array([[1, 2], [2, 2], [1, 1], [2, 1]])
    y = np.array([[1, 1], [2, 2], [3, 3]])
    np.testing.assert_array_equal(stats.aggregate(x)[:3], [1.5, 1.5, 1.5])  # iqm, mean, median
    np.testing.assert_array_equal(stats.aggregate(y)[:3], [2.0, 2.0, 2.0])
    assert stats.probability_of_improvement(x, y) == pytest.approx(1 / 3)


# -- helmsman's implementation against rliable -----------------------------------------------------
def test_the_point_estimates_equal_rliables_exactly():
    _, metrics = rliable()
    arange = np.arange(5 * 16).reshape(5, 16)  # rliable's library_test example
    for x in [arange, np.flip(arange, axis=0), *(scores(s, i) for i, s in enumerate(SHAPES))]:
        expected = [metrics.aggregate_iqm(x), metrics.aggregate_mean(x),
                    metrics.aggregate_median(x), metrics.aggregate_optimality_gap(x)]
        assert stats.aggregate(x).tolist() == [float(v) for v in expected]
    for i, shape in enumerate(SHAPES):
        x, y = scores(shape, i), scores((shape[0] + 2, shape[1]), i + 10) + 0.3
        assert stats.probability_of_improvement(x, y) == metrics.probability_of_improvement(x, y)
    assert stats.probability_of_improvement(arange, np.flip(arange, 0)) == \
        metrics.probability_of_improvement(arange, np.flip(arange, 0))


def test_the_intervals_equal_rliables_on_the_same_inputs_and_seed():
    library, metrics = rliable()

    def func(s):
        return np.array([metrics.aggregate_iqm(s), metrics.aggregate_mean(s),
                         metrics.aggregate_median(s), metrics.aggregate_optimality_gap(s)])

    for i, shape in enumerate(SHAPES):
        x = scores(shape, i)
        np.random.seed(7)  # rliable draws from NumPy's global generator
        point, ci = library.get_interval_estimates({"x": x}, func, reps=300)
        for use in (False, True):
            est = stats.aggregate_interval(x, Bootstrap(reps=300, seed=7, use_rliable=use))
            np.testing.assert_array_equal(est.point, point["x"])
            np.testing.assert_allclose(est.low, ci["x"][0], rtol=0, atol=1e-12)
            np.testing.assert_allclose(est.high, ci["x"][1], rtol=0, atol=1e-12)
    x, y = scores((6, 2), 1), scores((4, 2), 2) + 0.5
    np.random.seed(3)
    point, ci = library.get_interval_estimates(
        {"x,y": [x, y]}, metrics.probability_of_improvement, reps=200)
    taus = np.linspace(-2, 2, 9)
    np.random.seed(3)
    profile, bands = library.create_performance_profile({"x": x}, taus, reps=200)
    for use in (False, True):
        boot = Bootstrap(reps=200, seed=3, use_rliable=use)
        est = stats.improvement_interval(x, y, boot)
        assert est.point[0] == point["x,y"]
        np.testing.assert_allclose([est.low[0], est.high[0]], ci["x,y"][:, 0], atol=1e-12)
        est = stats.profile_interval(x, taus, boot)
        np.testing.assert_array_equal(est.point, profile["x"])
        np.testing.assert_allclose(np.stack([est.low, est.high]), bands["x"], atol=1e-12)


def test_the_bootstrap_is_reproducible_and_leaves_the_global_generator_alone():
    x = scores((8, 2))
    np.random.seed(123)
    before = np.random.random()
    np.random.seed(123)
    a = stats.aggregate_interval(x, Bootstrap(reps=200, seed=5))
    b = stats.aggregate_interval(x, Bootstrap(reps=200, seed=5))
    c = stats.aggregate_interval(x, Bootstrap(reps=200, seed=6))
    assert np.random.random() == before  # the caller's draws go on as if nothing happened
    np.testing.assert_array_equal(a.low, b.low)
    assert not np.array_equal(a.low, c.low)
    assert np.all(a.low <= a.point) and np.all(a.point <= a.high)
    wide = stats.aggregate_interval(x, Bootstrap(reps=400, seed=5, confidence=0.99))
    assert wide.low[0] <= a.low[0] and wide.high[0] >= a.high[0]


def test_bootstrap_settings_and_rliable_errors_are_one_sentence(monkeypatch, tmp_path, capsys):
    with pytest.raises(HelmsmanError, match="--reps 0 makes no bootstrap"):
        Bootstrap(reps=0)
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "o"), "--confidence", "95"]) == 1
    assert "a confidence of 95.0 is not a probability" in capsys.readouterr().err
    with pytest.raises(HelmsmanError, match="strictly between 0 and 1"):
        Bootstrap(confidence=95)
    monkeypatch.setattr(stats, "_RLIABLE", {
        "modules": None, "error": "ModuleNotFoundError: No module named 'rliable'"})
    with pytest.raises(HelmsmanError, match=r"--rliable needs rliable, which is not installed; "
                                            r"pip install 'helmsman\[stats\]'"):
        stats.aggregate_interval(scores((4, 1)), Bootstrap(reps=10, use_rliable=True))
    assert stats.backend(True).startswith("helmsman")


# -- reference scores -----------------------------------------------------------------------------
def test_reference_scores_inline_and_from_files(tmp_path):
    assert stats.parse_references("Pendulum-v1=-1200:-150, my.mod:Env-v0=0:10") == {
        "Pendulum-v1": (-1200.0, -150.0), "my.mod:Env-v0": (0.0, 10.0)}
    (tmp_path / "refs.json").write_text(json.dumps({"A-v0": [0, 2], "B-v1": {"random": 1,
                                                                            "expert": 3}}))
    (tmp_path / "refs.toml").write_text('"A-v0" = [0, 2]\n[B-v1]\nrandom = 1\nexpert = 3\n')
    for name in ("refs.json", "refs.toml"):
        assert stats.parse_references(str(tmp_path / name)) == {"A-v0": (0.0, 2.0),
                                                                "B-v1": (1.0, 3.0)}
    np.testing.assert_allclose(stats.normalize([1.0, 2.0, 3.0], (1.0, 3.0)), [0.0, 0.5, 1.0])
    bad = {"Pendulum-v1": "is not ENV=RANDOM:EXPERT",
           "Pendulum-v1=3:3": "must be finite and differ",
           "Pendulum-v1=a:b": "must be two numbers", ",": "names no env",
           str(tmp_path / "missing.json"): "does not exist"}
    (tmp_path / "broken.toml").write_text("A-v0 = [")
    bad[str(tmp_path / "broken.toml")] = "is not valid TOML"
    for spec, message in bad.items():
        with pytest.raises(HelmsmanError, match=message):
            stats.parse_references(spec)
    assert stats.references({"A-v0": [0, 2]}) == {"A-v0": (0.0, 2.0)}
    with pytest.raises(HelmsmanError, match="reference scores of A-v0 .* must be finite"):
        stats.references({"A-v0": (1.0, 1.0)})


# -- the report -----------------------------------------------------------------------------------
def fake_runs(root: Path, algo: str, env: str, finals: list[float]) -> None:
    """One run folder per final value, as training writes them."""
    cfg = ALGORITHMS[algo].make_config(env, None, steps=200, run_dir="")
    for seed, value in enumerate(finals):
        run = RunDir(root / f"{algo}-{env}-s{seed}").create()
        write_config(run, algo, cfg)
        logger = MetricsLogger(run, tensorboard=False)
        logger.log(100, {"eval/return": value - 50.0})
        logger.log(200, {"eval/return": value})
        logger.close()


SAC_P = [-300.0, -250.0, -180.0, -400.0, -220.0, -160.0]
TD3_P = [-500.0, -260.0, -350.0, -600.0, -300.0, -280.0]
SAC_I = [900.0, 1000.0, 650.0, 1000.0, 800.0, 990.0]
TD3_I = [400.0, 1000.0, 700.0, 300.0, 950.0, 500.0]


@pytest.fixture
def two_sets(tmp_path) -> Path:
    fake_runs(tmp_path / "runs" / "sac", "sac", "Pendulum-v1", SAC_P)
    fake_runs(tmp_path / "runs" / "td3", "td3", "Pendulum-v1", TD3_P)
    return tmp_path / "runs"


def test_a_report_of_two_sets_prints_rliables_numbers_and_writes_the_profiles(two_sets, tmp_path):
    boot = Bootstrap(reps=500, seed=0)
    result = report([two_sets / "sac", two_sets / "td3"], tmp_path / "out", boot=boot)
    by_label = {s["label"]: s for s in result.settings}
    for label, finals in (("SAC", SAC_P), ("TD3", TD3_P)):
        est = stats.aggregate_interval(np.array(finals)[:, None], boot)
        s = by_label[label]
        assert s["iqm"] == np.mean(sorted(finals)[1:5]) == est.point[0]  # int(1.5): 1 off each end
        assert s["iqm_ci"] == [est.low[0], est.high[0]]
        assert s["mean_ci"] == [est.low[1], est.high[1]]
        assert s["median"] == np.median(finals)
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    (poi,) = saved["probability_of_improvement"]
    assert (poi["x"], poi["y"]) == ("SAC", "TD3")
    assert poi["probability"] == stats.probability_of_improvement(
        np.array(SAC_P)[:, None], np.array(TD3_P)[:, None])
    assert poi["ci"][0] <= poi["probability"] <= poi["ci"][1]
    png = tmp_path / "out" / "performance_profiles.png"
    assert png in result.files and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [h for h, _ in result.sections] == ["Probability of improvement", "Performance profiles"]


def test_the_report_with_rliable_itself_prints_the_same_table(two_sets, tmp_path, capsys):
    rliable()
    args = [str(two_sets), "--reps", "300", "--seed", "4"]
    assert main(["report", *args, "--out", str(tmp_path / "own")]) == 0
    own = capsys.readouterr().out
    assert main(["report", *args, "--out", str(tmp_path / "rl"), "--rliable"]) == 0
    with_rliable = capsys.readouterr().out
    table = [line for line in own.splitlines() if line.startswith("|")]
    assert table and table == [line for line in with_rliable.splitlines() if line.startswith("|")]
    a, b = (json.loads((tmp_path / d / "report.json").read_text()) for d in ("own", "rl"))
    assert b["bootstrap"]["backend"].startswith("rliable ")
    for x, y in zip(a["settings"], b["settings"], strict=True):
        np.testing.assert_allclose(x["iqm_ci"] + x["mean_ci"], y["iqm_ci"] + y["mean_ci"],
                                   rtol=0, atol=1e-12)
        assert x["iqm"] == y["iqm"]
    assert a["probability_of_improvement"][0]["probability"] == \
        b["probability_of_improvement"][0]["probability"]


def test_envs_aggregate_only_with_reference_scores(two_sets, tmp_path, capsys):
    fake_runs(two_sets / "sac", "sac", "InvertedPendulum-v5", SAC_I)
    fake_runs(two_sets / "td3", "td3", "InvertedPendulum-v5", TD3_I)
    boot = Bootstrap(reps=300)
    plain = report([two_sets], tmp_path / "plain", boot=boot)
    assert any("whose returns have different scales, so they are not aggregated; pass "
               "--normalize" in n for n in plain.notes)
    assert "Aggregate over normalized scores" not in [h for h, _ in plain.sections]
    refs = {"Pendulum-v1": (-1200.0, -150.0), "InvertedPendulum-v5": (0.0, 1000.0)}
    spec = "Pendulum-v1=-1200:-150,InvertedPendulum-v5=0:1000"
    result = report([two_sets], tmp_path / "norm", boot=boot, normalize=spec)
    rows = json.loads((tmp_path / "norm" / "report.json").read_text())["aggregate"]
    assert [r["method"] for r in rows] == ["SAC", "TD3"]
    for row, (pend, inv) in zip(rows, ((SAC_P, SAC_I), (TD3_P, TD3_I)), strict=True):
        assert row["envs"] == ["InvertedPendulum-v5", "Pendulum-v1"]  # the settings' order
        x = np.stack([stats.normalize(inv, refs["InvertedPendulum-v5"]),
                      stats.normalize(pend, refs["Pendulum-v1"])], axis=1)
        est = stats.aggregate_interval(x, boot)
        assert row["iqm"] == est.point[0] and row["optimality_gap"] == est.point[3]
        assert row["iqm_ci"] == [est.low[0], est.high[0]]
        assert row["iqm_ci"][0] <= row["iqm"] <= row["iqm_ci"][1]
    assert "Aggregate over normalized scores" in [h for h, _ in result.sections]
    (poi,) = json.loads((tmp_path / "norm" / "report.json").read_text())[
        "probability_of_improvement"]
    assert len(poi["envs"]) == 2  # both envs, on the raw returns
    assert main(["report", str(two_sets), "--out", str(tmp_path / "o"), "--reps", "50",
                 "--normalize", "Pendulum-v1=-1200:-150"]) == 1
    assert "no reference scores for InvertedPendulum-v5" in capsys.readouterr().err


def test_a_method_with_uneven_runs_is_named_and_left_out(two_sets, tmp_path):
    fake_runs(two_sets / "sac", "sac", "InvertedPendulum-v5", SAC_I[:4])
    fake_runs(two_sets / "td3", "td3", "InvertedPendulum-v5", TD3_I)
    result = report([two_sets], tmp_path / "out", boot=Bootstrap(reps=100),
                    normalize={"Pendulum-v1": (-1200.0, -150.0),
                               "InvertedPendulum-v5": (0.0, 1000.0)})
    assert ("SAC has 4 runs on InvertedPendulum-v5, 6 on Pendulum-v1; rliable's stratified "
            "bootstrap needs as many on every env, so it is left out of the aggregate."
            in result.notes)
    rows = json.loads((tmp_path / "out" / "report.json").read_text())["aggregate"]
    assert [r["method"] for r in rows] == ["TD3"]
