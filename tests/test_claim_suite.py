"""The claim studies' shared suite: fingerprints, trainings copied between studies, stored curves,
the per-seed intervals, and a study cut by its deadline resuming to the uncut result."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from helmsman.studies import _report, _suite
from helmsman.studies._store import ResultStore


def task(**overrides):
    settings = _suite.locomotion_settings(quick=True)
    return _suite.Task("Pendulum-v1", 0, "SAC", "sac", settings, overrides)


def test_a_fingerprint_names_what_is_trained_not_where_or_how():
    base = task()
    assert _suite.fingerprint(base) == _suite.fingerprint(task())
    assert _suite.fingerprint(base) != _suite.fingerprint(task(batch_size=32))
    assert _suite.fingerprint(base) != _suite.fingerprint(
        _suite.Task("Pendulum-v1", 1, "SAC", "sac", base.settings))  # another seed
    # bookkeeping and snapshots change nothing in the training
    same = _suite.Task("Pendulum-v1", 0, "x", "sac", {**base.settings, "threads": 2},
                       snapshots=(300,))
    assert _suite.fingerprint(base) == _suite.fingerprint(same)
    # precision auto at 256-wide layers is float32: the trainings stored before auto became the
    # default are the same trainings
    assert _suite.fingerprint(base) == _suite.fingerprint(task(precision="float32"))
    assert _suite.fingerprint(base) != _suite.fingerprint(task(precision="bf16"))
    # the missing-Jacobian study's own SAC, at the exact setting, trains what SAC trains
    from helmsman.studies.missing_jacobian import STUDY_SAC

    exact = _suite.Task("Pendulum-v1", 0, "SAC", STUDY_SAC, base.settings, {"jacobian": "exact"})
    none = _suite.Task("Pendulum-v1", 0, "SAC", STUDY_SAC, base.settings, {"jacobian": "none"})
    assert _suite.fingerprint(exact) == _suite.fingerprint(base) != _suite.fingerprint(none)


def test_a_training_stored_by_a_sibling_study_is_copied_only_when_it_is_the_same(tmp_path):
    t = task()
    sibling = ResultStore(tmp_path / "other-study")
    sibling.put(t.name, {"final": {"eval/return": -150.0}, "fingerprint": _suite.fingerprint(t)})
    mine = ResultStore(tmp_path / "mine")
    assert _suite.borrow(mine, t)
    assert mine.get(t.name)["borrowed"] == "other-study"
    assert mine.get(t.name)["final"] == {"eval/return": -150.0}
    # another training under the same name, or a failed one, is not copied
    changed = task(batch_size=32)
    assert not _suite.borrow(ResultStore(tmp_path / "third"), changed)
    failed = ResultStore(tmp_path / "apart" / "failed")
    failed.put(t.name, {"fingerprint": _suite.fingerprint(t), "error": "boom"})
    assert not _suite.borrow(ResultStore(tmp_path / "apart" / "fourth"), t)


def test_thin_keeps_the_ends_and_at_most_the_points_asked():
    pairs = [(i * 10, float(i)) for i in range(1, 101)]
    steps, values = _suite.thin(pairs, points=7)
    assert len(steps) == 7 and steps[0] == 10 and steps[-1] == 1000 and values[-1] == 100.0
    assert _suite.thin(pairs[:3], points=7) == [[10, 20, 30], [1.0, 2.0, 3.0]]
    assert _suite.thin([(1, float("nan")), (2, 1 / 3)])[1] == ["nan", 0.33333]
    assert math.isnan(_suite.number("nan")) and _suite.thin([]) == [[], []]


def test_ci_cell_is_the_bootstrap_interval_of_the_mean():
    cell = _suite.ci_cell([1.0, 2.0, 3.0])
    mean, interval = cell.split(" [")
    low, high = (float(x) for x in interval.rstrip("]").split(", "))
    assert float(mean) == 2.0 and 1.0 <= low < 2.0 < high <= 3.0
    assert _suite.ci_cell([5.0]) == "5" and _suite.ci_cell([]) == "\u2014"
    assert _suite.ci_cell([1.0, float("nan")]) == "1 (+1 non-finite)"


def test_a_study_cut_at_its_deadline_resumes_to_the_uncut_result(tmp_path):
    t = task()
    whole = ResultStore(tmp_path / "a" / "whole")  # apart: the cut study must not copy it
    assert _suite.train_tasks(whole, [t], ["eval/return", "train/alpha"]) == []
    cut = ResultStore(tmp_path / "b" / "cut")
    # a deadline already past: nothing starts, nothing is stored
    assert _suite.train_tasks(cut, [t], ["eval/return"], deadline=time.time()) == [t]
    assert t.name not in cut
    # a run cut mid-way by its deadline resumes exactly
    result = _suite.perform(cut.out, t, ["eval/return", "train/alpha"],
                            deadline=time.time() - 1.0)
    assert result is None and (cut.out / "runs" / t.name / "checkpoints" / "last.pt").is_file()
    assert _suite.train_tasks(cut, [t], ["eval/return", "train/alpha"]) == []
    assert cut.get(t.name)["curves"] == whole.get(t.name)["curves"]
    assert cut.get(t.name)["fingerprint"] == _suite.fingerprint(t)
    assert json.loads((cut.out / "results.json").read_text())["trainings"][t.name]["run"] == (
        f"cut/runs/{t.name}")


@pytest.mark.parametrize("steps, every, shots", [(100_000, 5_000, (20_000, 50_000, 100_000)),
                                                 (600, 300, (300, 600))])
def test_the_baseline_snapshots_fall_on_checkpoints(steps, every, shots):
    settings = {**_report.sac_settings(True), "steps": steps, "checkpoint_every": every}
    assert _suite.base_sac("HalfCheetah-v5", 0, settings, True).snapshots == shots
    assert _suite.base_sac("Pendulum-v1", 0, settings, False).snapshots == ()
    assert np.all(np.asarray(shots) % every == 0)


def test_a_run_is_frozen_when_its_return_stalls_with_a_saturated_gradient():
    from helmsman.studies.missing_jacobian import frozen

    steps = list(range(10_000, 100_001, 10_000))

    def run(returns, dadu):
        return {"curves": {"eval/return": [steps, returns]}, "probe": {"dadu": dadu}}

    stalled = [-600, -300, 100, 600, 1_200, 1_250, 1_270, 1_260, 1_280, 1_275]
    climbing = [-600, -300, 1_100, 2_600, 3_700, 4_300, 4_900, 5_300, 5_600, 5_400]
    assert frozen(run(stalled, 0.003))
    assert not frozen(run(stalled, 0.3))  # the gradient still reaches u
    assert not frozen(run(climbing, 0.003))  # still learning
    assert not frozen({"curves": {}, "probe": {"dadu": 0.001}})
    # stalled at the exact run's return is converged, not frozen; far below it, frozen
    assert not frozen(run(stalled, 0.003), {"best_return": 1_300.0})
    assert frozen(run(stalled, 0.003), {"best_return": 5_600.0})
    assert not frozen(run([-900, -400, -180, -175, -172, -173, -174, -173, -172, -173], 0.03),
                      {"best_return": -169.0})  # Pendulum without the term, solved


def test_the_stored_trainings_are_still_named_by_their_fingerprints():
    """A config field added since a training was stored (at its off value) or a default that
    became ``auto`` must not rename it: a sibling study copies the training by these names."""
    import json
    from pathlib import Path

    from helmsman.studies import missing_jacobian

    stored = json.loads((Path(__file__).parents[1] / "benchmarks/studies/missing-jacobian/"
                         "results.json").read_text())["trainings"]
    tasks = {t.name: t for t in missing_jacobian.tasks(("HalfCheetah-v5", "Hopper-v5"),
                                                       [0, 1, 2], False)}
    checked = [name for name in stored if name in tasks]
    assert checked
    for name in checked:
        assert stored[name]["fingerprint"] in _suite.fingerprints(tasks[name]), name
    assert _suite.fingerprint(tasks[checked[0]]) in _suite.fingerprints(tasks[checked[0]])


def test_a_baseline_measures_its_snapshots_as_it_ends_and_a_stored_one_without_is_redone(tmp_path):
    """The snapshots live on the machine that trained them: the training measures them in its
    worker; a result stored without the measurements is measured in place where its snapshots are
    still here, else trained again (the old one set aside once the new one is stored), and a
    sibling's result without them is not copied."""
    base = _suite.base_sac("Pendulum-v1", 0, _suite.locomotion_settings(quick=True), True,
                           quick=True)
    assert base.snapshots and base.measure is not None
    store = ResultStore(tmp_path / "first")
    assert _suite.train_tasks(store, [base], ["eval/return"]) == []
    stored = store.get(base.name)
    assert set(stored["measured"]) == {str(k) for k in base.snapshots}
    assert all(m["rows"] and m["sizes"] == "quick" for m in stored["measured"].values())
    # the gradient study reads them from the result: the same numbers, nothing measured again
    from helmsman.studies import gradient_variance as gv

    gv.measure_real(store, [base], True, None, 0)
    for k in base.snapshots:
        assert store.get(gv.measurement_name(base, k))["rows"] == stored["measured"][str(k)]["rows"]
    # stored without them, the snapshots still here: measured in place, not trained again
    bare = {k: v for k, v in stored.items() if k != "measured"}
    store.put(base.name, bare)
    assert _suite.train_tasks(store, [base], ["eval/return"]) == []
    again = store.get(base.name)
    assert again["seconds"] == stored["seconds"]  # the same training
    assert again["measured"][str(base.snapshots[-1])]["rows"] == \
        stored["measured"][str(base.snapshots[-1])]["rows"]
    # a sibling's result without them is not copied
    lone = ResultStore(tmp_path / "apart" / "lone")
    ResultStore(tmp_path / "apart" / "sibling").put(base.name, bare)
    assert not _suite.borrow(lone, base)
    # with the snapshots gone it trains again, and the old result is set aside
    store.put(base.name, bare)
    import shutil

    shutil.rmtree(tmp_path / stored["run"] / "snapshots")
    assert _suite.train_tasks(store, [base], ["eval/return"]) == []
    assert "measured" in store.get(base.name)
    assert store.superseded(f"{base.name}-unmeasured") == bare
