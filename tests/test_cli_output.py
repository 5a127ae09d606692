"""What the CLI shows: ``train ALGO --help`` in run / logging / algorithm sections, and a progress
bar that fits 80 columns and moves between log rows."""

from __future__ import annotations

import io
import re
from dataclasses import fields

import pytest
from rich.cells import cell_len
from rich.console import Console

import helmsman
from helmsman.algos import ALGORITHMS
from helmsman.tools import cli
from helmsman.training import lifecycle
from helmsman.training.config import RunFields, RunSettings
from helmsman.training.lifecycle import Progress


def help_sections(algo: str, capsys, monkeypatch) -> dict[str, str]:
    """``helmsman train ALGO --help`` split into ``{section title: its text}``."""
    monkeypatch.setenv("COLUMNS", "200")
    with pytest.raises(SystemExit) as exit_:
        cli.main(["train", algo, "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    parts = re.split(
        r"^(?:╭─)? ?(\w+) options", text, flags=re.M
    )  # boxed on a terminal, else plain
    return dict(zip(parts[1::2], parts[2::2], strict=True))


def flags_in(text: str) -> set[str]:
    return set(re.findall(r"^│? +(--[a-z][a-z-]*)", text, flags=re.M))


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


@pytest.mark.parametrize("algo", ["td3", "ppo"])
def test_train_help_groups_the_flags_by_the_class_that_declares_them(algo, capsys, monkeypatch):
    sections = help_sections(algo, capsys, monkeypatch)
    assert list(sections) == ["run", "logging", "algorithm"]
    run, logging, own = (flags_in(sections[k]) for k in ("run", "logging", "algorithm"))
    config = ALGORITHMS[algo].config
    assert run == {flag(f.name) for f in fields(RunFields)} | {"--config", "--preset"}
    assert logging == {flag(f.name) for f in fields(RunSettings)} - {
        flag(f.name) for f in fields(RunFields)
    }
    assert own == {flag(f.name) for f in fields(config)} - {
        flag(f.name) for f in fields(RunSettings)
    }
    assert {"--run-dir", "--env", "--steps", "--seed"} <= run and {
        "--eval-every",
        "--track",
    } <= logging
    assert ("--policy-delay" if algo == "td3" else "--clip-coef") in own
    assert ALGORITHMS[algo].summary in sections["algorithm"]
    run_dir_line = next(line for line in sections["run"].splitlines() if "--run-dir" in line)
    assert run_dir_line.count("(default:") == 1 and "(default: runs/ENV-ALGO-sSEED)" in run_dir_line


def test_flags_of_every_section_reach_the_config(monkeypatch):
    seen = {}
    monkeypatch.setattr(
        cli, "_run_training", lambda spec, cfg, **kw: seen.setdefault("cfg", cfg) and 0
    )
    cli.main(
        [
            "train",
            "td3",
            "--preset",
            "none",
            "--steps",
            "300",
            "--eval-every",
            "100",
            "--track",
            "mlflow",
            "--policy-delay",
            "3",
            "--hidden",
            "8",
            "8",
        ]
    )
    cfg = seen["cfg"]
    assert (cfg.steps, cfg.eval_every, cfg.track, cfg.policy_delay, cfg.hidden) == (
        300,
        100,
        "mlflow",
        3,
        (8, 8),
    )
    assert cfg.batch_size == ALGORITHMS["td3"].config.batch_size  # unset: the default


def render(
    total: int, description: str, step: int, sps: float, ret: float | None, evaluated: float | None
) -> str:
    console = Console(width=80, record=True, file=io.StringIO())
    bar = Progress(total, 0, True, description, console=console)
    bar.update(step, sps, ret, evaluated)
    bar.close()  # prints the last frame on a console that is not a terminal
    return console.export_text()


@pytest.mark.parametrize(
    "total, description, step, sps, ret, evaluated, shown",
    [
        (
            1_500,
            "TD3 Pendulum-v1",
            1_384,
            201.3,
            -1308.04,
            -854.26,
            "1,384/1,500 201/s ret -1308 eval -854.3",
        ),
        (
            1_000_000,
            "CrossQ HalfCheetah-v5",
            123_456,
            12_345.0,
            12_000.4,
            11_000.0,
            "123,456/1,000,000 12,345/s ret 12000 eval 11000",
        ),
        (1_500, "TD3 Pendulum-v1", 0, 0.0, None, None, "0/1,500 0/s ret - eval -"),
    ],
)
def test_the_progress_bar_is_one_line_of_at_most_80_columns(
    total, description, step, sps, ret, evaluated, shown
):
    lines = render(total, description, step, sps, ret, evaluated).splitlines()
    assert len(lines) == 1 and cell_len(lines[0]) <= 80, lines
    assert shown in lines[0] and lines[0].startswith(description[:15])


class Spy(Progress):
    """The bar on an 80-column console, recording the step it shows after every update."""

    INTERVAL = 0.0  # every call moves it: what is tested is that the loops call it
    shown: list[int] = []
    console = None

    def __init__(self, total, start, enabled, description):
        Spy.console = Console(width=80, record=True, file=io.StringIO())
        super().__init__(total, start, True, description, console=Spy.console)

    def update(self, step, *args):
        super().update(step, *args)
        Spy.shown.append(int(self._bar.tasks[0].completed))


@pytest.mark.parametrize(
    "algo, settings, first_log",
    [
        (
            "td3",
            dict(learning_starts=50, hidden=(16, 16), batch_size=32, log_every=100, eval_every=200),
            100,
        ),
        (
            "ppo",
            dict(num_envs=2, n_steps=32, hidden=(16, 16), batch_size=32, n_epochs=1, log_every=64,
                 eval_every=128),
            64,
        ),
    ],
)
def test_the_progress_bar_moves_between_log_rows(tmp_path, monkeypatch, algo, settings, first_log):
    monkeypatch.setattr(lifecycle, "Progress", Spy)
    Spy.shown = []
    helmsman.train(algo, "Pendulum-v1", steps=128, run_dir=str(tmp_path / "r"), preset=None,
                   eval_episodes=1, tensorboard=False, threads=1, progress=True, **settings)
    step = 2 if algo == "ppo" else 1  # env steps per loop iteration
    assert set(range(step, first_log, step)) <= set(
        Spy.shown
    )  # every step before the first log row
    assert Spy.shown[-1] == 128
    lines = Spy.console.export_text().splitlines()
    assert lines and all(cell_len(line) <= 80 for line in lines)
