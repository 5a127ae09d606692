"""Sweeps: parsing and validation of grid keys and values, then a tiny SAC sweep on a local Ray."""

from __future__ import annotations

import csv
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import helmsman.tools.sweep
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import main
from helmsman.tools.parsing import parse_seeds, parse_value, split_values
from helmsman.tools.report import report
from helmsman.tools.sweep import Space, plan, sweep
from helmsman.training.runs import RunDir


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


# -- parsing and validation (no Ray) ---------------------------------------------------------------
def test_seeds_and_values_are_read_as_written():
    assert parse_seeds("0-9") == tuple(range(10))
    assert parse_seeds("0,3,5-6") == (0, 3, 5, 6)
    for bad in ("", "a", "3-1", "1,1", "-2"):
        with pytest.raises(HelmsmanError, match="seeds"):
            parse_seeds(bad)
    assert split_values("(64,64),(256,256)") == ["(64,64)", "(256,256)"]
    assert split_values("3e-4, 1e-3") == ["3e-4", "1e-3"]
    types = Space.of("sac").types
    assert parse_value("64x64", types["hidden"], "hidden") == (64, 64)
    assert parse_value("(64, 32)", types["hidden"], "hidden") == (64, 32)
    assert parse_value("[128]", types["hidden"], "hidden") == (128,)
    assert parse_value("1e5", types["batch_size"], "batch_size") == 100_000
    assert parse_value("3e-4", types["actor_lr"], "actor_lr") == 3e-4
    assert parse_value("none", types["alpha"], "alpha") is None
    assert parse_value("0.2", types["alpha"], "alpha") == 0.2
    assert parse_value("False", types["log_std_clamp"], "log_std_clamp") is False
    assert parse_value("epsilon", types["jacobian"], "jacobian") == "epsilon"
    with pytest.raises(HelmsmanError, match="cannot read '12.5' as int for setting 'batch_size'"):
        parse_value("12.5", types["batch_size"], "batch_size")
    with pytest.raises(HelmsmanError, match="one of exact, epsilon"):
        parse_value("tanh", types["jacobian"], "jacobian")
    with pytest.raises(HelmsmanError, match="cannot read 'maybe'"):
        parse_value("maybe", types["log_std_clamp"], "log_std_clamp")


def test_lr_is_an_alias_for_each_algorithms_learning_rates():
    assert Space.of("sac").lr_targets == ("actor_lr", "critic_lr", "alpha_lr")
    assert Space.of("ppo").lr_targets == ("lr",)  # not anneal_lr, a bool
    assert Space.of("reinforce").lr_targets == ("actor_lr", "critic_lr")
    assert Space.of("trpo").lr_targets == ("critic_lr",)
    assert Space.of("ppo").resolve("learning_rate") == ("lr",)  # the old name still reads
    (trial,) = plan(Space.of("sac"), (3,), {"lr": ["1e-3"]}, {"hidden": "16x16"}, 100, 2, 0)
    assert trial.key == "lr=0.001/seed-3"
    o = trial.overrides
    assert (o["actor_lr"], o["critic_lr"], o["alpha_lr"]) == (1e-3, 1e-3, 1e-3)
    assert (o["hidden"], o["seed"], o["steps"], o["threads"], o["device"], o["progress"]) == (
        (16, 16),
        3,
        100,
        2,
        "cpu",
        False,
    )


def test_unknown_reserved_and_clashing_keys_fail_before_anything_runs(capsys):
    space = Space.of("sac")
    with pytest.raises(
        HelmsmanError, match="unknown SAC setting 'btach_size'; valid ones are .*batch_size"
    ):
        plan(space, (0,), {"btach_size": ["1"]}, {}, None, 1, 0)
    with pytest.raises(HelmsmanError, match="use --seeds"):
        plan(space, (0,), {"seed": ["1"]}, {}, None, 1, 0)
    with pytest.raises(HelmsmanError, match="both swept"):
        plan(space, (0,), {"lr": ["1e-3"]}, {"actor_lr": 1e-3}, None, 1, 0)
    # Through the CLI: one sentence naming the key and the valid ones, exit 1, and no Ray started.
    code = main(["sweep", "sac", "--env", "Pendulum-v1", "--grid", "lrr=1e-3,3e-4", "--out", "x"])
    err = capsys.readouterr().err
    assert code == 1 and "'lrr'" in err and "actor_lr" in err and "lr (sets actor_lr" in err
    assert main(["sweep", "sac", "--env", "Pendulum-v1", "--set", "hidden"]) == 1
    assert "key=value" in capsys.readouterr().err


def test_a_missing_ray_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(HelmsmanError, match=r"pip install 'helmsman\[distributed\]'"):
        helmsman.tools.sweep.start_ray(None, 2, 1.0, 0.0)


# -- a tiny sweep on a local Ray -------------------------------------------------------------------
@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.ERROR, log_to_driver=False)
    yield ray
    ray.shutdown()


FIXED = {"hidden": "16x16", "learning_starts": "100", "batch_size": "32", "eval_every": "100",
         "eval_episodes": "1", "lr": "1e-3", "tensorboard": "false"}
CLI_ARGS = [
    "--env",
    "Pendulum-v1",
    "--seeds",
    "0-1",
    "--grid",
    "buffer_size=1000,2000,1000000000000",
    "--steps",
    "200",
    "--max-retries",
    "1",
    *[a for k, v in FIXED.items() for a in ("--set", f"{k}={v}")],
]
GOOD = [f"buffer_size={size}/seed-{seed}" for size in ("1000", "2000") for seed in (0, 1)]
# A valid config that fails when it runs: its replay buffer cannot be allocated.
BAD = ["buffer_size=1000000000000/seed-0", "buffer_size=1000000000000/seed-1"]


def eval_rows(run_dir: Path) -> list[tuple[int, float]]:
    with (run_dir / "metrics.csv").open(newline="") as f:
        return [
            (int(r["step"]), float(r["value"]))
            for r in csv.DictReader(f)
            if r["metric"] == "eval/return"
        ]


def test_sweep_runs_retries_skips_resumes_and_reports(local_ray, tmp_path, capsys):
    out = tmp_path / "sweep"
    # One trial was interrupted at step 100 by an earlier invocation: the sweep resumes it.
    space = Space.of("sac")
    first = next(
        t
        for t in plan(space, (0, 1), {"buffer_size": ["1000"]}, FIXED, 200, 1, 0)
        if t.key == GOOD[0]
    )
    cfg = space.spec.make_config(
        "Pendulum-v1", "auto", **first.overrides, run_dir=str(out / first.key)
    )
    assert space.spec.train(cfg, stop_at=100).interrupted

    result = sweep("sac", "Pendulum-v1", seeds="0-1",
                   grid={"buffer_size": "1000,2000,1000000000000"}, overrides=FIXED, steps=200,
                   out=out, max_retries=1)
    trials = result.trials
    assert sorted(result.failed) == BAD
    for key in GOOD:
        t = trials[key]
        assert (t["status"], t["attempts"], t["step"], t["error"]) == ("complete", 1, 200, None), t
        run = out / key
        assert RunDir(run).last.exists()
        assert [s for s, _ in eval_rows(run)] == [100, 200]  # the resumed one repeats nothing
        assert t["final_return"] == pytest.approx(eval_rows(run)[-1][1])
        config = json.loads((run / "config.json").read_text())["config"]
        assert (config["actor_lr"], config["alpha_lr"], config["hidden"], config["threads"]) == (
            1e-3,
            1e-3,
            [16, 16],
            1,
        )
        assert config["buffer_size"] == int(key.split("=")[1].split("/")[0])
    assert trials[GOOD[0]]["resumed"] and not trials[GOOD[1]]["resumed"]
    for key in BAD:  # failed at train time, retried once, left failed
        t = trials[key]
        assert t["status"] == "failed" and t["attempts"] == 2 and "allocate" in t["error"]
        assert not (out / key / "config.json").exists()
    saved = json.loads((out / "sweep.json").read_text())
    assert (saved["algo"], saved["env"], saved["seeds"], saved["grid"]) == (
        "sac",
        "Pendulum-v1",
        [0, 1],
        {"buffer_size": [1000, 2000, 1000000000000]},
    )
    assert saved["trials"] == json.loads(json.dumps(trials))

    # The same command again: complete trials are skipped (nothing rewritten), failed ones retried.
    mtimes = {k: RunDir(out / k).last.stat().st_mtime_ns for k in GOOD}
    capsys.readouterr()
    assert main(["sweep", "sac", *CLI_ARGS, "--out", str(out)]) == 1
    printed = capsys.readouterr()
    assert (
        "4 of 6 trials already complete" in printed.out
        and "2 trial(s) did not complete" in printed.err
    )
    saved = json.loads((out / "sweep.json").read_text())["trials"]
    assert {k: RunDir(out / k).last.stat().st_mtime_ns for k in GOOD} == mtimes
    assert [saved[k]["attempts"] for k in GOOD] == [1, 1, 1, 1]
    assert [saved[k]["attempts"] for k in BAD] == [4, 4]

    # Only the complete part of the grid: nothing to do, so no Ray is even asked for.
    def no_ray(*args):
        raise AssertionError("a sweep with nothing to run started Ray")

    helmsman_start, helmsman.tools.sweep.start_ray = helmsman.tools.sweep.start_ray, no_ray
    try:
        t0 = time.perf_counter()
        again = sweep("sac", "Pendulum-v1", seeds="0-1", grid={"buffer_size": "1000,2000"},
                      overrides=FIXED, steps=200, out=out)
        assert (
            sorted(again.skipped) == sorted(GOOD)
            and not again.ran
            and time.perf_counter() - t0 < 10
        )
    finally:
        helmsman.tools.sweep.start_ray = helmsman_start
    # The same folder with another fixed setting is another sweep: refused before anything runs.
    with pytest.raises(HelmsmanError, match="holds a run of another config.*hidden"):
        sweep("sac", "Pendulum-v1", seeds="0-1", grid={"buffer_size": "1000"},
              overrides={**FIXED, "hidden": "8x8"}, steps=200, out=out)

    # A larger --steps extends every run from its last checkpoint.
    longer = sweep("sac", "Pendulum-v1", seeds="0-1", grid={"buffer_size": "1000,2000"},
                   overrides=FIXED, steps=300, out=out)
    assert sorted(longer.ran) == sorted(GOOD) and not longer.failed
    for key in GOOD:
        assert longer.trials[key]["resumed"] and longer.trials[key]["attempts"] == 2
        assert [s for s, _ in eval_rows(out / key)] == [100, 200, 300]

    # The report of the sweep folder: two settings of two seeds, numbers from the CSVs.
    rep = report([out], out / "report")
    assert [(s["label"], s["n"]) for s in rep.settings] == [
        ("buffer_size=1000", 2),
        ("buffer_size=2000", 2),
    ]
    for s in rep.settings:
        finals = [eval_rows(out / f"{s['label']}/seed-{seed}")[-1][1] for seed in (0, 1)]
        assert s["mean"] == pytest.approx(np.mean(finals)) and s["iqm"] == pytest.approx(
            np.mean(finals)
        )
    assert (out / "report" / "learning_curves.png").stat().st_size > 0
