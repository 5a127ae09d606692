"""--compile auto: the decision from given costs, the forced flags, a short run left eager (and
the same as --no-compile), a long one timed without touching the run, the recorded decision on
resume, old config.json values, the per-machine record and inductor's cache folder."""

from __future__ import annotations

import json
import os
from types import SimpleNamespace

import pytest
import torch
from conftest import SMALL

from helmsman.algos import ALGORITHMS
from helmsman.errors import HelmsmanError
from helmsman.training import compile_auto as auto
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.runs import RunDir

SAC = ALGORITHMS["sac"]


@pytest.fixture(autouse=True)
def own_cache(tmp_path, monkeypatch):
    """Each test its own helmsman cache folder (no record of this machine's real runs)."""
    monkeypatch.setenv("HELMSMAN_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("HELMSMAN_COMPILE_AUTO", raising=False)


def cfg(**settings):
    return SAC.make_config("Pendulum-v1", None, **settings)


def never(*_):
    raise AssertionError("the probe ran")


# -- the decision --------------------------------------------------------------------------------
def test_compile_when_the_saving_beats_the_cost_times_the_margin():
    costs = auto.Costs(eager_s=0.010, compiled_s=0.006, compile_s=40.0)  # 4 ms saved an update
    assert auto.decide(20_001, costs).compile  # 80.004 s > 2 * 40 s
    assert not auto.decide(20_000, costs).compile  # 80 s is not more than 80 s
    assert not auto.decide(1_000_000, auto.Costs(0.01, 0.01, 1.0)).compile  # no speed-up
    assert auto.decide(5_000, costs, margin=0.1).compile
    assert "20,001 updates" in auto.decide(20_001, costs).reason


def test_forced_flags_decide_without_the_probe():
    assert auto.choose(cfg(compile=True), 10, None, never).compile
    assert not auto.choose(cfg(compile=False), 10**9, None, never).compile
    # forced beats a recorded decision either way
    assert not auto.choose(cfg(compile=False), 10, {"compile": True, "reason": "x"}, never).compile


def test_a_short_run_stays_eager_without_timing_anything(monkeypatch):
    decision = auto.choose(cfg(), auto.MIN_UPDATES - 1, None, never)
    assert not decision.compile and "under" in decision.reason
    monkeypatch.setenv("HELMSMAN_COMPILE_AUTO", "eager")  # the suite's own setting
    assert not auto.choose(cfg(), 10**9, None, never).compile


def test_a_long_run_decides_from_the_probe():
    fast = lambda: auto.Costs(0.02, 0.01, 10.0)  # noqa: E731
    assert auto.choose(cfg(), 100_000, None, fast).compile
    slow = lambda: auto.Costs(0.02, 0.019, 60.0)  # noqa: E731
    assert not auto.choose(cfg(), 100_000, None, slow).compile

    def broken():
        raise RuntimeError("no")

    assert not auto.choose(cfg(), 100_000, None, broken).compile


def test_a_learning_rate_schedule_keeps_auto_eager():
    c = cfg(lr_schedule="linear")  # valid with auto (refused with --compile)
    assert not auto.choose(c, 10**9, None, never).compile
    with pytest.raises(HelmsmanError, match="drop --compile"):
        cfg(lr_schedule="linear", compile=True)


def test_a_resume_keeps_the_recorded_decision():
    steps = cfg().steps
    compiled = {"compile": True, "reason": "compiling: ...", "steps": steps}
    eager = {"compile": False, "reason": "eager: ...", "steps": steps}
    fast = lambda: auto.Costs(0.02, 0.001, 1.0)  # noqa: E731
    assert auto.choose(cfg(), 1, compiled, never).compile  # keeps compiling, however short
    assert auto.choose(cfg(steps=2 * steps), 1, compiled, never).compile
    assert not auto.choose(cfg(), 10**9, eager, never).compile  # same run length: same decision
    # extended by --steps: decides again
    assert auto.choose(cfg(steps=2 * steps), 10**9, eager, fast).compile


def test_a_resumed_resume_says_as_recorded_once():
    first = {"compile": True, "reason": "compiling: 1 s saved", "steps": 10}
    cfg = SimpleNamespace(compile="auto", steps=10, lr_schedule="constant")
    again = auto.choose(cfg, 100, first, lambda: pytest.fail("no probe on resume"))
    third = auto.choose(cfg, 90, again.entry(10), lambda: pytest.fail("no probe on resume"))
    assert third.compile and third.reason == "as recorded (compiling: 1 s saved)"


def test_costs_come_from_the_record_where_there_is_one():
    assert auto.costs_from(0.02, None) == auto.Costs(
        0.02, 0.02 / auto.DEFAULT_SPEEDUP, auto.DEFAULT_COMPILE_S, "default")
    recorded = auto.costs_from(0.03, {"eager_s": 0.02, "compiled_s": 0.01, "compile_s": 5.0})
    assert recorded == auto.Costs(0.03, 0.015, 5.0, "recorded")


# -- the per-machine record ------------------------------------------------------------------------
def test_a_compiled_update_records_its_costs(tmp_path):
    calls = []
    recorder = auto.Recorder(lambda b, i: calls.append(i) or i, 2, "key", 0.5, torch.device("cpu"))
    for i in range(auto.RECORD_UPDATES + 5):
        assert recorder(None, i) == i
    assert len(calls) == auto.RECORD_UPDATES + 5
    entry = auto.read_record("key")
    assert entry is not None and entry["eager_s"] == 0.5
    assert 0 <= entry["compiled_s"] < 0.1 and entry["compile_s"] >= 0
    assert auto.read_record("another key") is None
    auto.write_record("another key", {"compile_s": 1.0, "compiled_s": 0.1, "eager_s": 0.2})
    assert auto.read_record("key") == entry  # the table keeps both


def test_the_record_pairs_each_compiled_update_with_an_eager_one(tmp_path):
    """The speed-up is taken side by side (a compiled call, then an eager call of the copy), not
    from the probe's eager time of before compiling, which a change of load would skew."""
    eager_calls = []

    def eager_once(index):
        eager_calls.append(index)
        return 0.7

    recorder = auto.Recorder(lambda b, i: i, 2, "paired", 0.5, torch.device("cpu"), eager_once)
    for i in range(auto.RECORD_UPDATES + 10):
        recorder(None, i)
    assert eager_calls == list(range(2, 2 + auto.RECORD_UPDATES))  # the same update indices
    entry = auto.read_record("paired")
    assert entry is not None and entry["eager_s"] == 0.7 and entry["paired"] is True
    assert auto.costs_from(0.02, entry).compiled_s < 0.02  # a real speed-up reads as one


def test_an_unreadable_record_is_no_record():
    folder = auto.cache_folder()
    folder.mkdir(parents=True)
    (folder / "compile-costs.json").write_text("{not json")
    assert auto.read_record("key") is None


def test_the_record_key_names_torch_the_cpu_the_algorithm_and_the_shapes():
    key = auto.record_key("sac", cfg(), 17, 6, torch.device("cpu"))
    assert torch.__version__ in key and auto.cpu_model() in key and "|sac|17|6|" in key
    assert key != auto.record_key("sac", cfg(hidden=(64, 64)), 17, 6, torch.device("cpu"))


def test_the_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("HELMSMAN_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert auto.cache_folder() == tmp_path / "xdg" / "helmsman"


def test_inductor_caches_go_to_the_cache_folder_unless_the_user_set_them(monkeypatch, tmp_path):
    import torch._inductor.config as inductor

    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.delenv("TORCHINDUCTOR_FX_GRAPH_CACHE", raising=False)
    before = inductor.fx_graph_cache  # set back by hand: monkeypatch's undo deletes the setting
    try:
        inductor.fx_graph_cache = False
        auto.enable_persistent_caches()
        assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(auto.cache_folder() / "inductor")
        assert inductor.fx_graph_cache is True

        monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
        monkeypatch.setenv("TORCHINDUCTOR_FX_GRAPH_CACHE", "0")
        inductor.fx_graph_cache = False
        auto.enable_persistent_caches()
        assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "mine")
        assert inductor.fx_graph_cache is False  # the user's choice stands
    finally:
        inductor.fx_graph_cache = before


# -- the flags and the config --------------------------------------------------------------------
def test_the_flags_spell_true_false_and_auto():
    assert auto.compile_flags(["--compile"]) == ["--compile", "True"]
    assert auto.compile_flags(["--compile", "--steps", "5"]) == ["--compile", "True",
                                                                  "--steps", "5"]
    assert auto.compile_flags(["--no-compile"]) == ["--compile", "False"]
    assert auto.compile_flags(["--compile", "auto"]) == ["--compile", "auto"]
    assert auto.compile_flags(["--compile=false"]) == ["--compile", "False"]
    assert auto.compile_flags(["--tag", "true"]) == ["--tag", "true"]


def test_auto_is_the_default_and_old_values_still_load(tmp_path):
    assert cfg().compile == "auto"
    for value in (True, False, "auto"):
        assert SAC.config_from_values({"compile": value}, "test").compile == value
    with pytest.raises(HelmsmanError, match="compile must be true or false or one of 'auto'"):
        cfg(compile="yes")
    run = tmp_path / "old"
    SAC.train(SAC.make_config("Pendulum-v1", None, run_dir=str(run), **{**SMALL, "steps": 250}))
    config = RunDir(run).config
    for old in (True, False):  # an older run's config.json held a plain boolean
        stored = json.loads(config.read_text())
        stored["config"]["compile"] = old
        config.write_text(json.dumps(stored))
        assert SAC.config_from_run(run).compile is old


# -- runs ----------------------------------------------------------------------------------------
def _metrics(path):
    return {k: v for k, v in read_metrics(path).items() if not k.startswith("time/")}


def _small(run, **settings):
    return SAC.make_config("Pendulum-v1", None, run_dir=str(run), **{**SMALL, "steps": 400,
                                                                    **settings})


def test_auto_runs_a_short_run_eager_and_the_same_as_no_compile(tmp_path):
    SAC.train(_small(tmp_path / "auto"))
    SAC.train(_small(tmp_path / "eager", compile=False))
    decision = json.loads(RunDir(tmp_path / "auto").config.read_text())["compile"]
    assert decision["compile"] is False and "under" in decision["reason"]
    assert load_checkpoint(RunDir(tmp_path / "auto").last)["compile"]["compile"] is False
    assert _metrics(tmp_path / "auto") == _metrics(tmp_path / "eager")


def test_the_probe_leaves_the_run_as_it_was(tmp_path, monkeypatch, capsys):
    """Timing the eager update (on a copy, under a forked RNG) changes no number of the run."""
    monkeypatch.setattr(auto, "MIN_UPDATES", 0)
    monkeypatch.setattr(auto, "DEFAULT_COMPILE_S", 1e9)  # measured, then eager
    SAC.train(_small(tmp_path / "auto"))
    assert "note: compile auto: eager:" in capsys.readouterr().err
    decision = json.loads(RunDir(tmp_path / "auto").config.read_text())["compile"]
    assert decision["costs"]["eager_s"] > 0 and decision["costs"]["source"] == "default"
    SAC.train(_small(tmp_path / "eager", compile=False))
    assert _metrics(tmp_path / "auto") == _metrics(tmp_path / "eager")
    a, b = (load_checkpoint(RunDir(tmp_path / n).last)["agent"] for n in ("auto", "eager"))
    assert all(torch.equal(a[k], b[k]) for k in a)
