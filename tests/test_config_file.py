"""``helmsman train ALGO --config FILE``: the same fields as the flags, flags override the file, and
the preset and the file are recorded in ``config.json``."""

from __future__ import annotations

import json

import pytest

from helmsman.tools.cli import main
from helmsman.training.runs import RunDir

TOML = """# a user's settings for Pendulum
preset = "none"
steps = 200
seed = 1
hidden = [16, 16]
learning_starts = 50
batch_size = 32
eval_every = 100
eval_episodes = 1
tensorboard = false
progress = false
threads = 1
"""


def test_flags_override_the_file_and_both_are_recorded(tmp_path, capsys):
    file = tmp_path / "pendulum.toml"
    file.write_text(TOML)
    run = RunDir(tmp_path / "r")
    assert main(["train", "sac", "--env", "Pendulum-v1", "--config", str(file), "--seed", "3",
                 "--run-dir", str(run.path)]) == 0
    stored = json.loads(run.config.read_text())
    config = stored["config"]
    assert (config["steps"], config["hidden"], config["seed"]) == (200, [16, 16], 3)
    assert config["actor_lr"] == 3e-4  # preset 'none' from the file: not Pendulum's 1e-3
    assert stored["origin"]["preset"] is None and stored["origin"]["config_file"]["content"] == TOML
    # a resume keeps the record of where the run came from
    assert main(["train", "--resume", str(run.path), "--steps", "300", "--no-progress"]) == 0
    assert json.loads(run.config.read_text())["origin"] == stored["origin"]


def test_the_preset_is_recorded_without_a_file(tmp_path):
    run = RunDir(tmp_path / "r")
    assert (
        main(
            [
                "train",
                "td3",
                "--env",
                "Pendulum-v1",
                "--steps",
                "60",
                "--learning-starts",
                "50",
                "--hidden",
                "8",
                "--eval-every",
                "60",
                "--eval-episodes",
                "1",
                "--no-progress",
                "--no-tensorboard",
                "--run-dir",
                str(run.path),
            ]
        )
        == 0
    )
    assert json.loads(run.config.read_text())["origin"] == {"preset": "pendulum"}


@pytest.mark.parametrize("text,suffix,words", [
    ("stpes = 3\n", ".toml", "unknown SAC setting(s) stpes"),
    ('algo = "td3"\n', ".toml", "is for 'td3', not 'sac'"),
    ("steps = \n", ".toml", "cannot be read"),
    ('{"steps": "lots"}', ".json", "steps must be an integer"),
    ("[net]\nhidden = [8]\n", ".toml", "flat table"),
    ("steps: 3\n", ".ini", "must end in .toml"),
])
def test_a_bad_config_file_is_one_sentence(text, suffix, words, tmp_path, capsys):
    file = tmp_path / f"c{suffix}"
    file.write_text(text)
    assert main(["train", "sac", "--config", str(file), "--run-dir", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1, err
    assert not (tmp_path / "r").exists()
