"""Experiment trackers (--track wandb|mlflow): the same rows as metrics.csv, read back from each
tracker's own store; offline by default, one sentence for a bad value or a missing package, and a
resume that goes on in the same tracker runs."""

from __future__ import annotations

import csv
import json
import struct
import sys
from pathlib import Path

import pytest

import helmsman
from helmsman.tools.cli import main
from helmsman.training import trackers
from helmsman.training.runs import RunDir

pytest.importorskip("mlflow")
pytest.importorskip("wandb")

FLAGS = [
    "--preset",
    "none",
    "--learning-starts",
    "50",
    "--hidden",
    "16",
    "16",
    "--batch-size",
    "32",
    "--eval-every",
    "100",
    "--eval-episodes",
    "1",
    "--log-every",
    "50",
    "--checkpoint-every",
    "100",
    "--no-tensorboard",
    "--no-progress",
    "--threads",
    "1",
]
SMALL = dict(preset=None, learning_starts=50, hidden=(16, 16), batch_size=32, eval_every=100,
             eval_episodes=1, log_every=50, checkpoint_every=100, tensorboard=False, threads=1)


@pytest.fixture(autouse=True)
def _offline(monkeypatch, tmp_path):
    """Nothing reaches a network or a tracker store outside tmp_path."""
    for name in (
        "MLFLOW_TRACKING_URI",
        "MLFLOW_EXPERIMENT_NAME",
        "WANDB_API_KEY",
        "WANDB_PROJECT",
        "WANDB_BASE_URL",
    ):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    monkeypatch.setenv("WANDB_CACHE_DIR", str(tmp_path / "wandb-cache"))
    monkeypatch.setenv("WANDB_DATA_DIR", str(tmp_path / "wandb-data"))
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(tmp_path / "wandb-config"))
    monkeypatch.setenv("NETRC", str(tmp_path / "no-netrc"))
    monkeypatch.chdir(tmp_path)


def csv_rows(run_dir: Path) -> list[tuple[int, str, float]]:
    with RunDir(run_dir).metrics.open(newline="") as f:
        return [(int(r["step"]), r["metric"], float(r["value"])) for r in csv.DictReader(f)]


def mlflow_run(run_dir: Path):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=(run_dir.resolve() / "mlruns").as_uri())
    run_id = json.loads(RunDir(run_dir).trackers.read_text())["mlflow"]["run_id"]
    return client, client.get_run(run_id)


def mlflow_rows(client, run) -> list[tuple[int, str, float]]:
    return [
        (m.step, key, m.value)
        for key in run.data.metrics
        for m in client.get_metric_history(run.info.run_id, key)
    ]


def wandb_records(path: Path) -> list:
    """The records of a W&B ``.wandb`` file: LevelDB-log blocks of 32 KiB, each record a 7-byte
    header (CRC32, length, type: 1 full, 2 first, 3 middle, 4 last) and a protobuf ``Record``."""
    from wandb.proto import wandb_internal_pb2

    data = path.read_bytes()
    assert data[:4] == b":W&B"
    records, pos, pending = [], 7, b""
    while pos + 7 <= len(data):
        left = 32768 - pos % 32768
        if left < 7:  # a block's tail too short for a header is padding
            pos += left
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if kind == 0:
            pos += left
            continue
        pending += data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending)
            records.append(record)
            pending = b""
    return records


def wandb_run(run_dir: Path) -> tuple[list[dict], dict, dict, list[str]]:
    """``(history rows, summary, config, run ids)`` of every offline W&B run in ``run_dir``."""
    def items(entries) -> dict:
        return {e.key or "/".join(e.nested_key): json.loads(e.value_json) for e in entries}

    import wandb

    wandb.teardown()  # finish() returns before the W&B service has written an offline run out
    rows, summary, config, ids = [], {}, {}, []
    for file in sorted((run_dir / "wandb").glob("offline-run-*/run-*.wandb")):
        for record in wandb_records(file):
            kind = record.WhichOneof("record_type")
            if kind == "history":
                rows.append(items(record.history.item))
            elif kind == "summary":
                summary.update(items(record.summary.update))
            elif kind == "run":
                ids.append(record.run.run_id)
                config.update(items(record.run.config.update))
    return rows, summary, config, ids


def test_mlflow_holds_every_row_of_metrics_csv_at_its_step(tmp_path, capsys):
    run_dir = tmp_path / "r"
    assert (
        main(
            [
                "train",
                "td3",
                "--env",
                "Pendulum-v1",
                "--steps",
                "300",
                "--run-dir",
                str(run_dir),
                "--track",
                "mlflow",
                *FLAGS,
            ]
        )
        == 0
    )
    rows = csv_rows(run_dir)
    assert {name for _, name, _ in rows} >= {
        "train/critic_loss",
        "rollout/ep_return",
        "eval/return",
    }
    client, run = mlflow_run(run_dir)
    assert sorted(mlflow_rows(client, run)) == sorted(rows)
    assert run.info.status == "FINISHED" and run.info.run_name == "r"
    assert run.data.params["steps"] == "300" and run.data.params["hidden"] == "[16, 16]"
    assert run.data.params["algo"] == "td3" and run.data.params["track"] == "mlflow"
    assert run.data.tags["helmsman.checkpoint"] == str(
        (run_dir / "checkpoints" / "last.pt").resolve()
    )
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")}
    assert artifacts == {"checkpoints/best.pt"}


def test_wandb_offline_holds_every_row_of_metrics_csv_and_its_last_values(tmp_path):
    run = helmsman.train(
        "td3", "Pendulum-v1", steps=300, run_dir=str(tmp_path / "r"), track="wandb", **SMALL
    )
    history, summary, config, ids = wandb_run(run.run_dir)
    logged = [(row["env_step"], k, v) for row in history for k, v in row.items()
              if not k.startswith("_") and k != "env_step"]
    rows = csv_rows(run.run_dir)
    assert sorted(logged) == sorted(rows)
    steps = [row["env_step"] for row in history]
    assert steps == sorted(steps)  # one wandb.log per row, in order
    last = {name: value for _, name, value in rows}
    assert {k: summary[k] for k in last} == last
    assert summary["policy"] == str((run.run_dir / "checkpoints" / "best.pt").resolve())
    assert config["algo"] == "td3" and config["steps"] == 300 and config["hidden"] == [16, 16]
    assert ids == [json.loads(RunDir(run.run_dir).trackers.read_text())["wandb"]["id"]]


class StopAtFirstEvaluation:
    def on_evaluation(self, step, result):
        return True


def test_a_resumed_run_logs_on_into_the_same_tracker_runs(tmp_path):
    run_dir = tmp_path / "r"
    first = helmsman.train("sac", "Pendulum-v1", steps=300, run_dir=str(run_dir),
                           track="mlflow,wandb", callbacks=[StopAtFirstEvaluation()], **SMALL)
    assert first.interrupted and first.step == 100
    client, run = mlflow_run(run_dir)
    assert run.info.status == "KILLED"  # stopped, resumable
    run_id = run.info.run_id

    resumed = helmsman.train(
        "sac", resume=True, run_dir=str(run_dir)
    )  # config.json keeps the tracking
    assert resumed.step == 300 and not resumed.interrupted
    client, run = mlflow_run(run_dir)
    assert run.info.run_id == run_id and run.info.status == "FINISHED"
    assert len(client.search_runs([run.info.experiment_id])) == 1
    assert sorted(mlflow_rows(client, run)) == sorted(csv_rows(run_dir))
    history, _, _, ids = wandb_run(run_dir)
    assert len(ids) == 2 and len(set(ids)) == 1  # two offline segments of one W&B run
    assert max(row["env_step"] for row in history) == 300


class FailAtFirstEvaluation:
    def on_evaluation(self, step, result):
        raise RuntimeError("a bug in a callback")


def test_a_run_that_raises_ends_its_tracker_runs_as_failed(tmp_path):
    run_dir = tmp_path / "r"
    with pytest.raises(RuntimeError, match="a bug in a callback"):
        helmsman.train("td3", "Pendulum-v1", steps=300, run_dir=str(run_dir), track="mlflow,wandb",
                       callbacks=[FailAtFirstEvaluation()], **SMALL)
    assert mlflow_run(run_dir)[1].info.status == "FAILED"
    wandb_run(run_dir)  # written out
    file = next((run_dir / "wandb").glob("offline-run-*/run-*.wandb"))
    exits = [r.exit.exit_code for r in wandb_records(file) if r.WhichOneof("record_type") == "exit"]
    assert exits == [1]


def test_a_bad_track_value_is_one_sentence(tmp_path, capsys):
    run_dir = tmp_path / "r"
    assert (
        main(
            [
                "train",
                "td3",
                "--steps",
                "300",
                "--run-dir",
                str(run_dir),
                "--track",
                "wandb,neptune",
                *FLAGS,
            ]
        )
        == 1
    )
    err = capsys.readouterr().err
    assert err.strip() == (
        "error: invalid TD3 config: track must be wandb, mlflow or both as wandb,mlflow, "
        "not 'wandb,neptune'."
    )
    assert not run_dir.exists()
    with pytest.raises(helmsman.HelmsmanError, match="track must be"):
        helmsman.train("td3", "Pendulum-v1", steps=10, track="tensorboard")


def test_a_missing_tracker_package_is_one_sentence_before_any_file_is_written(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.setitem(sys.modules, "mlflow", None)  # import mlflow raises ImportError
    run_dir = tmp_path / "r"
    assert (
        main(
            [
                "train",
                "td3",
                "--steps",
                "300",
                "--run-dir",
                str(run_dir),
                "--track",
                "mlflow",
                *FLAGS,
            ]
        )
        == 1
    )
    err = capsys.readouterr().err
    assert err.strip() == (
        "error: --track mlflow needs MLflow (mlflow or mlflow-skinny): install it with "
        'pip install -e ".[mlflow]".'
    )
    assert not run_dir.exists()


class FakeWandb:
    """Records ``wandb.init``'s arguments, to see the mode chosen without starting W&B."""

    def __init__(self) -> None:
        self.kwargs: dict = {}

    def init(self, **kwargs):
        self.kwargs = kwargs
        raise RuntimeError("stop here")


@pytest.mark.parametrize(
    "env, mode",
    [
        ({}, "offline"),
        ({"WANDB_API_KEY": "k" * 40}, None),
        ({"WANDB_MODE": "online"}, None),
        ({"NETRC": "netrc"}, None),
    ],
)
def test_wandb_runs_offline_unless_it_has_a_key_or_wandb_mode_says(
    tmp_path, monkeypatch, env, mode
):
    monkeypatch.delenv("WANDB_MODE")
    (tmp_path / "netrc").write_text("machine api.wandb.ai login user password " + "k" * 40 + "\n")
    for key, value in env.items():
        monkeypatch.setenv(key, str(tmp_path / value) if key == "NETRC" else value)
    tracker = trackers.WandbTracker()
    tracker.wandb = FakeWandb()
    run = RunDir(tmp_path / "r")
    run.path.mkdir()
    with pytest.raises(
        helmsman.HelmsmanError,
        match="could not start the W&B run .stop here.; set WANDB_MODE=offline",
    ):
        tracker.start(run, "sac", {"steps": 1}, resuming=False)
    assert tracker.wandb.kwargs["mode"] == mode and tracker.wandb.kwargs["dir"] == str(
        run.path.resolve()
    )


def test_track_names_are_split_and_deduplicated():
    assert trackers.tracker_names("") == []
    assert trackers.tracker_names(" wandb, mlflow,wandb ") == ["wandb", "mlflow"]
