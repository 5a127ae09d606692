"""Tuning: the search space read from text (and refused in one sentence), the report-then-stop
callback, best.toml read back by the train CLI, then a small tune on a local Ray Tune."""

from __future__ import annotations

import csv
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import pytest

import helmsman.tools.sweep
import helmsman.tools.tune
from helmsman.algos import ALGORITHMS
from helmsman.errors import HelmsmanError
from helmsman.tools.cli import _config_file, main
from helmsman.tools.sweep import sigterm_as_ctrl_c
from helmsman.tools.tune import (
    DEFAULT_SPACES,
    Choice,
    IntRange,
    TuneReport,
    Uniform,
    parse_dimension,
    plan_tune,
    prepare,
    search_space,
    tune_space,
    write_best,
)
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.config import RunSettings
from helmsman.training.runs import RunDir


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


# -- the search space (no Ray) ---------------------------------------------------------------------
def test_space_entries_are_read_as_the_settings_types():
    sac = tune_space("sac")
    assert parse_dimension("lr=loguniform:1e-5:1e-2", sac) == ("lr", Uniform(1e-5, 1e-2, log=True))
    assert parse_dimension("gamma=uniform:0.9:0.999", sac) == ("gamma", Uniform(0.9, 0.999))
    assert parse_dimension("batch_size=choice:64,256", sac) == ("batch_size", Choice((64, 256)))
    assert parse_dimension("hidden=choice:64x64,(256,256)", sac) == (
        "hidden",
        Choice(((64, 64), (256, 256))),
    )
    assert parse_dimension("jacobian=choice:exact,epsilon", sac) == (
        "jacobian",
        Choice(("exact", "epsilon")),
    )
    assert parse_dimension("alpha=uniform:0.05:0.5", sac) == (
        "alpha",
        Uniform(0.05, 0.5),
    )  # float | None
    assert parse_dimension("n_quantiles=int:5:50", tune_space("tqc")) == (
        "n_quantiles",
        IntRange(5, 50),
    )
    assert parse_dimension("n_steps=logint:64:4096", tune_space("ppo")) == (
        "n_steps",
        IntRange(64, 4096, log=True),
    )
    # the text of each entry reads back as the same entry
    for algo, dims in DEFAULT_SPACES.items():
        for key, dim in dims.items():
            assert parse_dimension(f"{key}={dim.text()}", tune_space(algo)) == (key, dim)


@pytest.mark.parametrize(
    "text,words",
    [
        ("lr", "write it as key=value"),
        ("lr=normal:0:1", "cannot read --space 'lr=normal:0:1'; write lr=uniform:LOW:HIGH"),
        ("lr=uniform:1e-3", "write lr=uniform:LOW:HIGH"),
        ("lr=loguniform:0:1e-2", "a log scale needs LOW above 0"),
        ("lr=uniform:1e-2:1e-3", "LOW must be below HIGH"),
        ("lr=uniform:a:1", "cannot read 'a' as float for setting 'lr'"),
        (
            "batch_size=uniform:32:256",
            "batch_size takes an integer, which uniform cannot draw; use int:LOW:HIGH",
        ),
        ("gamma=int:0:1", "gamma takes a number, which int cannot draw; use uniform:LOW:HIGH"),
        (
            "hidden=uniform:16:64",
            "hidden takes a list of integers such as (64, 64), which uniform cannot draw; "
            "use choice",
        ),
        ("batch_size=choice:64,abc", "cannot read 'abc' as int for setting 'batch_size'"),
        ("batch_size=choice:64,64", "lists a value twice"),
        ("batch_size=choice:", "write batch_size=uniform"),
        ("btach_size=choice:1,2", "unknown SAC setting 'btach_size'; valid ones are"),
        ("seed=int:0:9", "'seed' cannot be set with --space or --set; use --seed"),
        ("threads=choice:1,2", "each trial runs one torch thread"),
        ("checkpoint_every=choice:100,200", "trials checkpoint at every evaluation"),
        ("eval_every=choice:100,200", "fix it with --set eval_every=N"),
    ],
)
def test_a_bad_space_entry_is_one_sentence(text, words, capsys):
    with pytest.raises(HelmsmanError, match="^.*$") as caught:
        parse_dimension(text, tune_space("sac"))
    assert words in str(caught.value) and "\n" not in str(caught.value)
    # through the CLI: exit 1, that one line, before Ray or any folder
    assert main(["tune", "sac", "--env", "Pendulum-v1", "--space", text, "--out", "t"]) == 1
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1, err
    assert not Path("t").exists()


def test_given_and_fixed_keys_replace_the_default_entries_they_overlap():
    sac = tune_space("sac")
    default = search_space(sac, {}, {})
    assert list(default) == ["lr", "batch_size", "gamma", "tau", "hidden"]
    mine = search_space(sac, {"actor_lr": Uniform(1e-4, 1e-3, log=True)}, {"hidden": "16x16"})
    assert list(mine) == [
        "batch_size",
        "gamma",
        "tau",
        "actor_lr",
    ]  # lr sets actor_lr too; hidden is fixed
    assert list(search_space(sac, {"tau": Uniform(0.01, 0.02)}, {}, use_default=False)) == ["tau"]
    with pytest.raises(HelmsmanError, match="'batch_size' is both searched .* and fixed"):
        search_space(sac, {"batch_size": Choice((32, 64))}, {"batch_size": 32})
    with pytest.raises(HelmsmanError, match="'critic_lr' is searched twice"):
        search_space(sac, {"lr": Uniform(1e-4, 1e-3), "critic_lr": Uniform(1e-4, 1e-3)}, {})
    with pytest.raises(HelmsmanError, match="nothing to tune"):
        search_space(sac, {}, {}, use_default=False)


def test_every_algorithm_has_a_default_space_of_valid_configs():
    assert set(DEFAULT_SPACES) == set(ALGORITHMS)
    for algo, dims in DEFAULT_SPACES.items():
        known = tune_space(algo)
        spec = ALGORITHMS[algo]
        for key, dim in dims.items():
            names = known.resolve(key)  # a field of this config (or lr)
            assert all(n not in {"seed", "steps", "threads"} for n in names)
            for value in dim.corners():
                cfg = spec.make_config("Pendulum-v1", "auto", **known.expand({key: value}))
                assert all(getattr(cfg, n) == value for n in names), (algo, key, value)
        # what travels through Optuna (scalars only) comes back as the setting's value
        for key, dim in dims.items():
            if isinstance(dim, Choice):
                sampled = dim.to_tune(pytest.importorskip("ray.tune")).categories
                assert all(isinstance(v, (int, float, str)) for v in sampled)
                assert [known.expand({key: v})[known.resolve(key)[0]] for v in sampled] == list(
                    dim.values
                )


def test_a_missing_ray_or_optuna_names_the_extra(monkeypatch, capsys):
    for missing in ("ray", "optuna"):
        with monkeypatch.context() as m:
            m.setitem(sys.modules, missing, None)  # `import ...` now raises ImportError
            assert main(["tune", "sac", "--env", "Pendulum-v1", "--trials", "2"]) == 1
            err = capsys.readouterr().err
            assert 'pip install -e ".[tune]"' in err and err.count("\n") == 1


# -- a trial's reports and ASHA's stop, without Ray ------------------------------------------------
SMALL = dict(hidden=(16, 16), learning_starts=50, batch_size=32, eval_every=100,
             checkpoint_every=100, eval_episodes=1, tensorboard=False, progress=False, threads=1,
             device="cpu")


def test_a_stopped_trial_reported_only_checkpointed_steps_and_resumes(tmp_path):
    spec = ALGORITHMS["sac"]
    calls: list[dict] = []

    def report(metrics):  # as Ray Tune does when its scheduler stops the trial at the second report
        calls.append(metrics)
        if len(calls) == 2:
            raise SystemExit(0)

    cfg = spec.make_config("Pendulum-v1", "auto", steps=400, run_dir=str(tmp_path / "t"), **SMALL)
    result = spec.train(cfg, callbacks=[TuneReport("eval/return", report)])
    assert result.interrupted and result.stopped_by == "TuneReport.on_checkpoint"
    assert [c["env_step"] for c in calls] == [100, 200]  # no report after the stop
    logged = [(s, v) for s, v in eval_rows(tmp_path / "t")]
    assert [
        (c["env_step"], c["eval/return"]) for c in calls
    ] == logged  # what the run logged, at its steps
    assert (
        load_checkpoint(RunDir(tmp_path / "t").last)["loop"]["step"] == 200
    )  # the checkpoint holds the step of the stopping report
    assert main(["train", "--resume", str(tmp_path / "t"), "--no-progress"]) == 0
    assert [s for s, _ in eval_rows(tmp_path / "t")] == [100, 200, 300, 400]


def eval_rows(run_dir: Path) -> list[tuple[int, float]]:
    with (Path(run_dir) / "metrics.csv").open(newline="") as f:
        return [
            (int(r["step"]), float(r["value"]))
            for r in csv.DictReader(f)
            if r["metric"] == "eval/return"
        ]


# -- best.toml and the tune folder (no Ray) --------------------------------------------------------
def train_values(path: Path, algo: str):
    """The config 'helmsman train ALGO --config PATH' starts from, through the CLI's own loader."""
    spec = ALGORITHMS[algo]
    rest, values, _ = _config_file(["--config", str(path)], spec)
    assert rest == []
    return spec.make_config(values.pop("env", None), values.pop("preset", "auto"), **values)


@pytest.mark.parametrize(
    "algo,settings",
    [
        (
            "sac",
            dict(alpha=None, hidden=(64, 32), actor_lr=1.2345678912345e-4, jacobian="epsilon",
                 critic_layer_norm=True),
        ),
        ("sac", dict(alpha=0.2, target_entropy=-3.0)),
        ("tqc", dict(critic_hidden=(512, 512, 512), top_quantiles_to_drop_per_net=0)),
        ("ppo", dict(target_kl=0.02, squash=True, env_kwargs=("g=9.0",))),
    ],
)
def test_best_toml_reads_back_as_the_best_trials_config(algo, settings, tmp_path):
    spec = ALGORITHMS[algo]
    cfg = spec.make_config("Pendulum-v1", "auto", steps=123, seed=7, eval_every=50, **settings)
    state = {"trials": {"trial-0001": {}}, "metric": "eval/return", "preset": "auto"}
    file = write_best(tmp_path / "best.toml", spec, cfg, state,
                      {"run_dir": "trial-0001", "last": -150.0, "step": 123})
    again = train_values(file, algo)
    run_fields = {f.name for f in fields(RunSettings)}
    for name, value in asdict(cfg).items():
        if name not in run_fields or name in ("env", "env_kwargs"):
            assert getattr(again, name) == value, name
    keys = [
        line.split(" = ")[0] for line in file.read_text().splitlines() if not line.startswith("#")
    ]
    assert keys[:2] == ["algo", "env"] and not {
        "steps",
        "seed",
        "eval_every",
        "run_dir",
        "threads",
    } & set(keys)


def test_the_tune_folder_is_refused_replaced_or_kept(tmp_path):
    out = tmp_path / "t"
    settings = {
        "algo": "sac",
        "env": "Pendulum-v1",
        "preset": "auto",
        "steps": 400,
        "seed": 0,
        "num_trials": 4,
        "metric": "eval/return",
        "mode": "max",
        "space": {"lr": "loguniform:0.0001:0.01"},
        "set": {},
        "grace_period": 100,
        "reduction_factor": 2.0,
    }
    state, how = prepare(out, settings, force=False)
    assert how == "new" and json.loads((out / "tune.json").read_text())["num_trials"] == 4
    (out / "trial-0001").mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(
        HelmsmanError, match=r"holds a tune with other settings \(num_trials 4 \(now 8\)\).*--force"
    ):
        prepare(out, {**settings, "num_trials": 8}, force=False)
    state["finished"] = True
    helmsman.tools.tune.save_state(out, state)
    assert prepare(out, settings, force=False)[1] == "finished"
    assert (
        prepare(out, {**settings, "num_trials": 8}, force=True)[1] == "new"
    )  # the earlier tune is gone...
    assert sorted(p.name for p in out.iterdir()) == [
        "notes.txt",
        "tune.json",
    ]  # ...and nothing else
    with pytest.raises(HelmsmanError, match="exists and holds no tune"):
        prepare(tmp_path, settings, force=False)


# -- a small tune on a local Ray Tune --------------------------------------------------------------
FIXED = [
    "hidden=16x16",
    "learning_starts=50",
    "eval_every=100",
    "eval_episodes=1",
    "tensorboard=false",
]
TUNE = [
    "tune",
    "sac",
    "--env",
    "Pendulum-v1",
    "--trials",
    "4",
    "--steps",
    "400",
    "--concurrent",
    "2",
    "--reduction-factor",
    "2",
    "--grace-period",
    "100",
    "--no-default-space",
    "--space",
    "lr=loguniform:1e-4:1e-2",
    "--space",
    "batch_size=choice:16,32",
    *[a for s in FIXED for a in ("--set", s)],
]


def asha_stops(trials: dict, grace: int, rf: float, max_t: int) -> set[str]:
    """The trials that ASHA (one bracket, stop_last_trials=False) stops before ``max_t``, replayed
    from the reports in the order the scheduler saw them: a trial is stopped at a rung when its
    value is below the (1 - 1/rf) quantile of the values recorded there before it."""
    n_rungs = int(np.log(max_t / grace) / np.log(rf) + 1)
    rungs = {grace * rf**k: {} for k in range(n_rungs)}
    reports = sorted(
        (n, name, step, value) for name, t in trials.items() for step, value, n in t["reports"]
    )
    stopped = set()
    for _, name, step, value in reports:
        for milestone in sorted(rungs, reverse=True):
            recorded = rungs[milestone]
            if step >= milestone and name in recorded:
                break
            if step < milestone:
                continue
            if (
                recorded
                and value < np.percentile(list(recorded.values()), (1 - 1 / rf) * 100)
                and step < max_t
            ):
                stopped.add(name)
            recorded[name] = value
            break
    return stopped


@pytest.mark.slow  # a local Ray and two waves of trials: 20-45 s on two shared cores
def test_a_tune_runs_trial_folders_stops_weak_ones_and_writes_best_toml(
    tmp_path, monkeypatch, capsys
):
    pytest.importorskip("ray.tune")
    pytest.importorskip("optuna")
    out = tmp_path / "tune"
    assert main([*TUNE, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    state = json.loads((out / "tune.json").read_text())
    trials = state["trials"]
    assert (
        sorted(trials) == ["trial-0001", "trial-0002", "trial-0003", "trial-0004"]
        and state["finished"]
    )

    for name, t in trials.items():
        run = out / name
        config = json.loads((run / "config.json").read_text())["config"]
        assert (run / "metrics.csv").is_file() and RunDir(run).last.exists()
        lr, batch = t["params"]["lr"], t["params"]["batch_size"]
        assert 1e-4 <= lr <= 1e-2 and batch in (16, 32)
        assert (
            config["actor_lr"],
            config["critic_lr"],
            config["alpha_lr"],
            config["batch_size"],
        ) == (lr, lr, lr, batch)
        assert (
            config["hidden"],
            config["threads"],
            config["checkpoint_every"],
            config["seed"],
        ) == ([16, 16], 1, 100, 0)
        # every report is a value the run logged, and the run's last.pt is at its last report
        assert [(s, v) for s, v, _ in t["reports"]] == [
            r for r in eval_rows(run) if r[0] <= t["step"]
        ]
        assert load_checkpoint(RunDir(run).last)["loop"]["step"] == t["step"]
        assert t["status"] == ("complete" if t["step"] == 400 else "stopped")
        assert t["best"] == max(v for _, v, _ in t["reports"]) and t["last"] == t["reports"][-1][1]
    # ASHA stopped exactly the trials its rule stops, given the reports in the order it saw them
    stopped = {n for n, t in trials.items() if t["status"] == "stopped"}
    assert stopped == asha_stops(trials, 100, 2.0, 400)
    assert len(stopped) < 4

    # the best trial: the complete one with the highest final value; best.toml trains as it did
    complete = {n: t["last"] for n, t in trials.items() if t["status"] == "complete"}
    assert state["best"] == max(complete, key=complete.get) and state["best"] in printed
    best_cfg = json.loads((out / state["best"] / "config.json").read_text())["config"]
    again = train_values(out / "best.toml", "sac")
    run_fields = {f.name for f in fields(RunSettings)}
    for name, value in best_cfg.items():
        if name not in run_fields or name == "env":
            assert json.loads(json.dumps(getattr(again, name))) == value, name

    # the same command again runs nothing (no Ray is even started) and rewrites no trial
    def no_ray(*args):
        raise AssertionError("a finished tune started Ray again")

    monkeypatch.setattr(helmsman.tools.tune, "start_ray", no_ray)
    mtimes = {n: RunDir(out / n).last.stat().st_mtime_ns for n in trials}
    assert main([*TUNE, "--out", str(out)]) == 0
    assert "nothing to run again" in capsys.readouterr().out
    assert {n: RunDir(out / n).last.stat().st_mtime_ns for n in trials} == mtimes
    # other settings in the same folder: refused in one sentence
    assert main([*TUNE, "--seed", "1", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert (
        "holds a tune with other settings (seed 0 (now 1))" in err
        and "--force" in err
        and err.count("\n") == 1
    )
    # each trial is an ordinary run folder
    assert main(["evaluate", str(out / state["best"]), "--episodes", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["episodes"] == 1


def test_the_default_concurrency_leaves_a_core_to_a_neighbour_past_half_a_core():
    from helmsman.training.threads import _free_between, free_cores

    # (wall s, machine busy CPU-s, own CPU-s): others' load is (busy - own) / wall cores
    assert _free_between(4, (0.0, 0.0, 0.0), (1.0, 0.4, 0.0)) == 4
    assert _free_between(4, (0.0, 0.0, 0.0), (1.0, 1.7, 0.1)) == 2  # 1.6 cores busy elsewhere
    assert _free_between(2, (0.0, 0.0, 0.0), (1.0, 5.0, 0.0)) == 1  # never below one
    assert (
        _free_between(2, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)) == 2
    )  # no time passed: nothing measured
    assert 1 <= free_cores(0.05) <= len(__import__("os").sched_getaffinity(0))


def test_a_plan_checkpoints_at_every_evaluation_and_checks_each_range_at_its_ends():
    plan = plan_tune(
        "sac", "Pendulum-v1", steps=9000, overrides={"eval_every": "500", "hidden": "16x16"}
    )
    base = plan.base
    assert (
        base["checkpoint_every"],
        base["eval_every"],
        base["threads"],
        base["seed"],
        base["device"],
    ) == (500, 500, 1, 0, "cpu")
    assert list(plan.dims) == ["lr", "batch_size", "gamma", "tau"]  # hidden is fixed
    assert plan.settings["grace_period"] == 1000 and not plan.notes  # 9000 / 3^2
    assert (
        plan_tune("sac", "Pendulum-v1", steps=900, overrides={"eval_every": 500}).settings[
            "grace_period"
        ]
        == 500
    )
    assert (
        "ASHA cannot stop any early"
        in plan_tune("sac", "Pendulum-v1", steps=900, overrides={"eval_every": 900}).notes[0]
    )
    with pytest.raises(
        HelmsmanError,
        match=r"--space tau=uniform:0:0.5 reaches a config that is not valid at 0.0: .*tau",
    ):
        plan_tune("sac", "Pendulum-v1", steps=900, space={"tau": "uniform:0:0.5"})
    with pytest.raises(HelmsmanError, match="--grace-period must lie between 1 and --steps"):
        plan_tune("sac", "Pendulum-v1", steps=900, grace_period=1000)
    with pytest.raises(HelmsmanError, match="unknown environment id .Nope-v0."):
        plan_tune("sac", "Nope-v0", steps=900)


# -- the drivers under faults (issue 42, items 2 to 5) ---------------------------------------------
# One driver per tune or sweep folder, no pickle of Ray Tune's state loaded unasked, SIGTERM handled
# as Ctrl-C, and a tune killed with -9 and run again ending as the uninterrupted tune ends.
SRC = str(Path(helmsman.tools.tune.__file__).resolve().parents[2])
DRIVER_FIXED = [
    "hidden=16x16", "learning_starts=50", "eval_every=100", "eval_episodes=1", "tensorboard=false"
]
DRIVER_TUNE = [
    "tune", "sac", "--env", "Pendulum-v1", "--steps", "400", "--reduction-factor", "2",
    "--grace-period", "100", "--no-default-space", "--space", "lr=loguniform:1e-4:1e-2",
    *[a for s in DRIVER_FIXED for a in ("--set", s)],
]
DRIVER_SWEEP = [
    "sweep", "sac", "--env", "Pendulum-v1", "--seeds", "0-1", "--steps", "400",
    *[a for s in DRIVER_FIXED for a in ("--set", s)],
]

def _cli(args: list[str], env: dict[str, str] | None = None, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "helmsman.tools.cli", *args],
        env={**os.environ, "PYTHONPATH": SRC, **(env or {})},
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw,
    )


def _wait_for(file: Path, ready, proc: subprocess.Popen, timeout: float = 600.0) -> dict:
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
def test_a_second_driver_on_a_folder_is_refused_naming_the_holder(
    command, tmp_path, monkeypatch, capsys
):
    pytest.importorskip("ray.tune")
    pytest.importorskip("optuna")
    out = tmp_path / "out"
    args = [*(DRIVER_TUNE if command == "tune" else DRIVER_SWEEP), "--out", str(out)]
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
        assert main([*DRIVER_TUNE, "--out", str(out)]) == 1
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
    assert main([*DRIVER_TUNE, "--out", str(out)]) == 130
    capsys.readouterr()

    def restored(plan, out, restore, *a, **k):
        raise AssertionError("an untrusted Ray Tune state was restored")

    monkeypatch.setattr(helmsman.tools.tune, "_fit", restored)
    assert main([*DRIVER_TUNE, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "--trust-snapshots" in err and "--force" in err and err.count("\n") == 1
    assert not Path("CANARY").exists()
    calls = []
    monkeypatch.setattr(helmsman.tools.tune, "_fit", lambda plan, out, restore, *a: calls.append(
        restore))
    main([*DRIVER_TUNE, "--out", str(out), "--trust-snapshots"])
    assert calls == [True]


# -- item 5: SIGTERM does what Ctrl-C does --------------------------------------------------------
def test_sigterm_calls_the_sigint_handler_of_the_moment():
    before = signal.getsignal(signal.SIGTERM)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # Python's own
    seen = []
    try:
        with pytest.raises(KeyboardInterrupt), sigterm_as_ctrl_c():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        signal.signal(signal.SIGINT, lambda s, f: seen.append(s))  # Ray Tune's, say
        with sigterm_as_ctrl_c():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.1)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert seen == [signal.SIGINT]
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.slow  # a local Ray Tune cut by SIGTERM: 10-20 s on two shared cores
@pytest.mark.parametrize("command", ["tune", "sweep"])
def test_sigterm_stops_the_driver_saves_honest_statuses_and_says_rerun(command, tmp_path):
    pytest.importorskip("ray.tune")
    pytest.importorskip("optuna")
    out = tmp_path / "out"
    if command == "tune":
        args = [*DRIVER_TUNE, "--trials", "1", "--concurrent", "1", "--steps", "4000",
                "--out", str(out)]
    else:
        args = [*DRIVER_SWEEP, "--seeds", "0", "--steps", "4000", "--out", str(out)]
    proc = _cli(args)
    file = out / f"{command}.json"
    _wait_for(file, lambda s: any(t["status"] == "running" for t in s["trials"].values()), proc)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode not in (0, 134, -signal.SIGTERM), (stdout, stderr)
    assert "run the same command again" in stdout + stderr
    assert "Traceback" not in stderr and "SIGTERM received" not in stderr, stderr
    statuses = {t["status"] for t in json.loads(file.read_text())["trials"].values()}
    assert "running" not in statuses and "interrupted" in statuses


# -- item 3: a tune killed with -9 and run again ends as the uninterrupted one ------------------
@pytest.mark.slow  # three tunes of three trials on a local Ray Tune: 1-3 min on two shared cores
def test_a_tune_killed_mid_way_and_rerun_ends_as_the_uninterrupted_one(tmp_path):
    pytest.importorskip("ray.tune")
    pytest.importorskip("optuna")
    # one trial at a time: the order of the reports, and so every ASHA decision, is the same
    args = [*DRIVER_TUNE, "--trials", "3", "--concurrent", "1", "--steps", "200"]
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
    # a trial that ASHA had stopped trained no further: its last.pt is where it stopped
    for name, t in got["trials"].items():
        assert load_checkpoint(RunDir(cut / name).last)["loop"]["step"] == t["step"], name
    assert got["best"] == json.loads((whole / "tune.json").read_text())["best"]
