"""Metrics: ``metrics.csv`` and TensorBoard under the same namespaced names, and the on-device
running means of per-update metrics."""

from __future__ import annotations

import csv
import io
import math
import os
import time
from typing import Any

import torch

from helmsman.training.checkpoints import atomic_write

CSV_HEADER = ["step", "wall_time", "metric", "value"]


def _valid_row(row: list[str]) -> bool:
    """A complete ``step, wall_time, metric, value`` row (a row cut mid-write is not one)."""
    if len(row) != 4 or not row[2]:
        return False
    try:
        int(row[0]), float(row[1]), float(row[3])
    except ValueError:
        return False
    return True


class MetricsLogger:
    """Appends scalars to ``metrics.csv`` and TensorBoard under the same namespaced names.

    On resume, ``resume_from_step`` drops CSV rows logged after the checkpoint (the run repeats
    those steps) and malformed ones (cut by a crash), rewriting the file atomically, so a failed
    rewrite loses nothing; TensorBoard purges its events past that step likewise.
    """

    def __init__(
        self, run: Any, resume_from_step: int | None = None, tensorboard: bool = True
    ) -> None:
        self.run = run
        kept: list[list[str]] = []
        if resume_from_step is not None and run.metrics.is_file():
            with run.metrics.open(newline="") as f:
                kept = [
                    r
                    for r in list(csv.reader(f))[1:]
                    if _valid_row(r) and int(r[0]) <= resume_from_step
                ]
        text = io.StringIO()
        writer = csv.writer(text)
        writer.writerow(CSV_HEADER)
        writer.writerows(kept)
        atomic_write(run.metrics, text.getvalue())
        self._file = run.metrics.open("a", newline="")
        self._csv = csv.writer(self._file)
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # TensorBoard hides events with step >= purge_step; those at the checkpoint's own
            # step were logged before it was written and are not logged again.
            purge = None if resume_from_step is None else resume_from_step + 1
            self._tb = SummaryWriter(str(run.tb), purge_step=purge)

    def log(self, step: int, metrics: dict[str, float]) -> None:
        now = time.time()
        for name, value in metrics.items():
            value = float(value)
            self._csv.writerow([step, f"{now:.3f}", name, repr(value)])
            if self._tb is not None:
                self._tb.add_scalar(name, value, step, walltime=now)
        self._file.flush()

    def video(self, recording: Any) -> None:
        """A training video (:class:`~helmsman.training.video.Recording`) in TensorBoard, as
        ``eval/video``: a small animated GIF in the Images tab, the MP4 itself in ``RUN/videos``."""
        if self._tb is None:
            return
        from tensorboard.compat.proto.summary_pb2 import Summary

        from helmsman.training.video import tensorboard_gif

        gif, height, width = tensorboard_gif(recording.path, recording.fps, recording.frames)
        image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=gif)
        summary = Summary(value=[Summary.Value(tag="eval/video", image=image)])
        self._tb._get_file_writer().add_summary(summary, recording.step, time.time())

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def read_metrics(run_dir: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
    """``{metric: [(step, value), ...]}`` from a run folder's ``metrics.csv`` (malformed rows
    skipped)."""
    from helmsman.training.runs import RunDir

    out: dict[str, list[tuple[int, float]]] = {}
    with RunDir(run_dir).metrics.open(newline="") as f:
        for row in list(csv.reader(f))[1:]:
            if _valid_row(row):
                out.setdefault(row[2], []).append((int(row[0]), float(row[3])))
    return out


def eval_metrics(result: dict[str, Any]) -> dict[str, float]:
    """The ``eval/*`` row of an :func:`~helmsman.training.evaluation.evaluate_policy` result:
    return, its spread, episode length and every smoothness metric of the evaluated actions."""
    row = {
        "eval/return": result["mean_return"],
        "eval/return_std": result["std_return"],
        "eval/ep_length": result["mean_length"],
    }
    for key in ("action_jerk", "sign_flip_rate", "high_freq_power", "success_rate"):
        if key in result:
            row[f"eval/{key}"] = result[key]
    return row


def non_finite(metrics: dict[str, float]) -> list[str]:
    """The names of the metrics that are NaN or infinite."""
    return [k for k, v in metrics.items() if not math.isfinite(v)]


class Accumulator:
    """Running sums of per-update metric tensors, kept on device (no ``.item()`` per update).

    Each metric is averaged over the updates that reported it (TD3's actor loss comes every
    ``policy_delay`` updates, the critic loss every update).
    """

    def __init__(self) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.counts: dict[str, int] = {}

    def add(self, metrics: dict[str, torch.Tensor]) -> None:
        for k, v in metrics.items():
            v = v.detach()
            self.sums[k] = self.sums[k] + v if k in self.sums else v.clone()
            self.counts[k] = self.counts.get(k, 0) + 1

    def means(self) -> dict[str, float]:
        """Means since the last call, then reset (one device sync for all metrics)."""
        if not self.sums:
            return {}
        keys = list(self.sums)
        values = torch.stack([self.sums[k].float() / self.counts[k] for k in keys]).tolist()
        self.sums, self.counts = {}, {}
        return dict(zip(keys, values, strict=True))

    def state_dict(self) -> dict:
        return {"sums": {k: v.cpu() for k, v in self.sums.items()}, "counts": dict(self.counts)}

    def load_state_dict(self, state: dict, device: torch.device) -> None:
        self.sums = {k: v.to(device) for k, v in state["sums"].items()}
        counts = state.get("counts", state.get("count", 0))  # older checkpoints kept one count
        if isinstance(counts, dict):
            self.counts = dict(counts)
        else:
            self.counts = {k: int(counts) for k in self.sums}
