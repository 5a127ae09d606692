"""Callbacks: hooks that see every metrics row, evaluation and checkpoint, and may stop a run."""

from __future__ import annotations

import csv

import helmsman
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.runs import RunDir

SMALL = dict(preset=None, learning_starts=50, hidden=(16, 16), batch_size=32, eval_every=100,
             eval_episodes=1, log_every=50, checkpoint_every=100, tensorboard=False, threads=1)


class Recorder:
    def __init__(self) -> None:
        self.rows: list[tuple[int, str, float]] = []
        self.evaluations: list[int] = []
        self.checkpoints: list[int] = []

    def on_log(self, step, metrics):
        self.rows += [(step, k, v) for k, v in metrics.items()]

    def on_evaluation(self, step, result):
        self.evaluations.append(step)

    def on_checkpoint(self, step, path):
        assert path.is_file()
        self.checkpoints.append(step)


class StopAfterEvaluations:
    """Early stopping, as a user writes it: stop after ``n`` evaluations."""

    def __init__(self, n: int) -> None:
        self.n = n

    def on_evaluation(self, step, result):
        self.n -= 1
        return self.n <= 0


def test_a_callback_sees_every_row_of_metrics_csv_and_every_evaluation(tmp_path):
    recorder = Recorder()
    run = helmsman.train(
        "td3", "Pendulum-v1", steps=300, run_dir=str(tmp_path / "r"), callbacks=[recorder], **SMALL
    )
    with RunDir(run.run_dir).metrics.open(newline="") as f:
        rows = [(int(r["step"]), r["metric"], float(r["value"])) for r in csv.DictReader(f)]
    assert recorder.rows == rows
    assert recorder.evaluations == [100, 200, 300]
    assert recorder.checkpoints == [100, 200, 300]


def test_a_callback_stops_the_run_with_a_checkpoint_it_can_resume_from(tmp_path):
    run = helmsman.train("sac", "Pendulum-v1", steps=1000, run_dir=str(tmp_path / "r"),
                         callbacks=[StopAfterEvaluations(2)], **SMALL)
    assert run.interrupted and run.stopped_by == "StopAfterEvaluations.on_evaluation"
    assert run.step == 200  # stopped at the safe point right after the evaluation at step 200
    assert load_checkpoint(RunDir(run.run_dir).last)["loop"]["step"] == run.step
    resumed = helmsman.train("sac", resume=True, run_dir=str(run.run_dir), steps=400)
    assert resumed.step == 400 and not resumed.interrupted
