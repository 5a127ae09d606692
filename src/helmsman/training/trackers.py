"""Experiment trackers: a run's metrics also in Weights & Biases or MLflow (``--track``).

A tracker is a :class:`~helmsman.training.lifecycle.Callback` that gets every row exactly as
``metrics.csv`` does, at its env step; :class:`~helmsman.training.lifecycle.Session` starts it with
the run's full config and closes it when the session ends, finished, interrupted or failed. Neither
needs an account or a server: W&B runs offline into ``RUN/wandb`` (``wandb sync`` uploads it later)
when ``WANDB_MODE`` is unset and no API key is found, and MLflow writes a file store in
``RUN/mlruns`` unless ``MLFLOW_TRACKING_URI`` is set. The tracker runs' ids are kept in
``RUN/trackers.json``, so ``--resume`` goes on logging into the same W&B and MLflow runs. Steps that
a resume repeats (those after the last checkpoint of a run that crashed) are logged to the trackers
again, beside the first ones; ``metrics.csv`` keeps only the repeat. The videos of
``--video-every`` go to each tracker too (:meth:`Tracker.video`): W&B logs them as
``eval/video``, MLflow keeps them as artifacts under ``videos/``.
"""

from __future__ import annotations

import importlib
import json
import netrc
import os
import sys
import time
from typing import Any, ClassVar, Literal
from urllib.parse import urlsplit

from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import atomic_write
from helmsman.training.runs import RunDir

TRACKERS = ("wandb", "mlflow")
"""The names ``track`` accepts."""

Outcome = Literal["finished", "interrupted", "failed"]
"""How a session ended: the run is complete, it stopped and can be resumed, or it raised."""


def tracker_names(track: str) -> list[str]:
    """The trackers a ``track`` setting names: ``"wandb,mlflow"`` -> ``["wandb", "mlflow"]``,
    ``""`` -> none."""
    return list(dict.fromkeys(name.strip() for name in track.split(",") if name.strip()))


def make_trackers(track: str) -> list[Tracker]:
    """The trackers ``track`` names, with their packages imported (a missing one is refused in one
    sentence before the run starts); nothing is logged before :meth:`Tracker.start`."""
    classes: dict[str, type[Tracker]] = {"wandb": WandbTracker, "mlflow": MlflowTracker}
    return [classes[name]() for name in tracker_names(track)]


class Tracker:
    """One experiment tracker: started with the run, given every metrics row, closed with the
    outcome."""

    name: ClassVar[str]
    title: ClassVar[str]
    """The tracker's name in messages."""
    _active = False
    """Started and not failed since."""

    def start(self, run: RunDir, algo: str, config: dict[str, Any], resuming: bool) -> None:
        """Open the tracker's run for ``run`` (the same one again when ``resuming``), its config
        recorded; raises :class:`HelmsmanError` when the tracker cannot be reached."""
        raise NotImplementedError

    def log(self, step: int, metrics: dict[str, float]) -> None:
        raise NotImplementedError

    def end(self, outcome: Outcome) -> None:
        raise NotImplementedError

    def on_log(self, step: int, metrics: dict[str, float]) -> None:
        """A metrics row. A tracker that fails mid-run is dropped with a warning; training goes on,
        as ``metrics.csv`` has every row."""
        if self._active:
            self._guard("logging", self.log, step, metrics)

    def video(self, recording: Any) -> None:
        """A training video (:class:`~helmsman.training.video.Recording`); none by default."""

    def on_video(self, step: int, recording: Any) -> None:
        """A video recorded by ``--video-every``, guarded as :meth:`on_log` is."""
        if self._active:
            self._guard("logging a video", self.video, recording)

    def close(self, outcome: Outcome) -> None:
        """Record the checkpoint and policy paths and end the tracker's run as ``outcome`` says."""
        if self._active:
            self._guard("closing", self.end, outcome)

    def _guard(self, what: str, call: Any, *args: Any) -> None:
        try:
            call(*args)
        except Exception as exc:  # the tracker's own errors (network, server): never the run's end
            self._active = False
            print(
                f"warning: {what} to {self.title} failed ({exc}); training goes on without it "
                "(metrics.csv has every row).",
                file=sys.stderr,
            )


def _require(module: str, extra: str, title: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError:
        raise HelmsmanError(
            f'--track {extra} needs {title}: install it with pip install -e ".[{extra}]".'
        ) from None


def _stored(run: RunDir) -> dict[str, Any]:
    try:
        found = json.loads(run.trackers.read_text())
    except (OSError, ValueError):
        return {}
    return found if isinstance(found, dict) else {}


def _store(run: RunDir, name: str, entry: dict[str, Any]) -> None:
    atomic_write(run.trackers, json.dumps({**_stored(run), name: entry}, indent=2))


def _paths(run: RunDir) -> dict[str, str]:
    """The checkpoint that resumes the run and the policy file, where they exist."""
    files = (("checkpoint", run.last), ("policy", run.best))
    return {key: str(path.resolve()) for key, path in files if path.exists()}


# -- Weights & Biases ------------------------------------------------------------------------------
def _wandb_key() -> bool:
    """Whether W&B would find credentials: an API key in the environment or in ``~/.netrc``."""
    if os.environ.get("WANDB_API_KEY") or os.environ.get("WANDB_IDENTITY_TOKEN_FILE"):
        return True
    host = urlsplit(os.environ.get("WANDB_BASE_URL", "https://api.wandb.ai")).netloc
    try:
        return netrc.netrc(os.environ.get("NETRC")).authenticators(host) is not None
    except (OSError, netrc.NetrcParseError):
        return False


class WandbTracker(Tracker):
    """Weights & Biases: the config as the run's config, each metrics row one ``wandb.log`` with
    the env step as ``env_step`` (every metric's x axis), the paths in the summary."""

    name, title = "wandb", "W&B"

    def __init__(self) -> None:
        self.wandb = _require("wandb", "wandb", "Weights & Biases (wandb)")

    def start(self, run: RunDir, algo: str, config: dict[str, Any], resuming: bool) -> None:
        self.folder = run
        project = os.environ.get("WANDB_PROJECT", "helmsman")
        stored = _stored(run).get(self.name, {}) if resuming else {}
        run_id = stored.get("id") if stored.get("project") == project else None
        offline = "WANDB_MODE" not in os.environ and not _wandb_key()  # else WANDB_MODE decides
        try:
            self.run = self.wandb.init(
                project=project,
                name=run.path.name,
                id=run_id,
                resume="allow" if run_id else None,
                dir=str(run.path.resolve()),
                mode="offline" if offline else None,
                # allow_val_change: a resume may extend the steps
                config={"algo": algo, **config},
                allow_val_change=True,
            )
        except Exception as exc:
            raise HelmsmanError(
                f"could not start the W&B run ({exc}); set WANDB_MODE=offline to log into the "
                "run folder, or train without --track wandb."
            ) from None
        # Several rows can share an env step (a train row and an evaluation; on-policy episodes
        # that end together): each is its own W&B step, plotted against env_step.
        self.run.define_metric("env_step")
        self.run.define_metric("*", step_metric="env_step")
        _store(run, self.name, {"id": self.run.id, "project": project})
        self._active = True
        if offline:
            print(
                f"note: W&B logs offline into {run.path / 'wandb'} (no API key found); upload "
                f"it with 'wandb sync {run.path / 'wandb'}/offline-run-*'.",
                file=sys.stderr,
            )

    def log(self, step: int, metrics: dict[str, float]) -> None:
        self.run.log({**metrics, "env_step": step})

    def video(self, recording: Any) -> None:
        clip = self.wandb.Video(str(recording.path), fps=round(recording.fps), format="mp4")
        self.run.log({"eval/video": clip, "env_step": recording.step})

    def end(self, outcome: Outcome) -> None:
        self.run.summary.update(_paths(self.folder))
        if outcome == "finished" and self.folder.best.exists():
            self.run.save(str(self.folder.best), base_path=str(self.folder.path), policy="now")
        self.run.finish(exit_code=1 if outcome == "failed" else 0)


# -- MLflow ----------------------------------------------------------------------------------------
class MlflowTracker(Tracker):
    """MLflow: every config field a param (and the whole config an artifact), each metrics row one
    ``log_batch`` at its env step, the paths as tags and the policy file an artifact of a
    finished run."""

    name, title = "mlflow", "MLflow"
    STATUS: ClassVar[dict[str, str]] = {
        "finished": "FINISHED",
        "interrupted": "KILLED",
        "failed": "FAILED",
    }

    def __init__(self) -> None:
        _require("mlflow", "mlflow", "MLflow (mlflow or mlflow-skinny)")
        from mlflow.entities import Metric, Param
        from mlflow.tracking import MlflowClient
        from mlflow.utils.validation import MAX_PARAM_VAL_LENGTH

        self.client_class, self.metric, self.param = MlflowClient, Metric, Param
        self.max_param = MAX_PARAM_VAL_LENGTH

    def start(self, run: RunDir, algo: str, config: dict[str, Any], resuming: bool) -> None:
        self.folder = run
        # None: the file store in the run folder
        uri = os.environ.get("MLFLOW_TRACKING_URI") or None
        if uri is None:
            # MLflow 3 keeps its file store only on request; a database would need SQLAlchemy,
            # which mlflow-skinny does not bring.
            os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
        try:
            local = (run.path.resolve() / "mlruns").as_uri()
            self.client = self.client_class(tracking_uri=uri or local)
            stored = _stored(run).get(self.name, {}) if resuming else {}
            same = stored.get("tracking_uri") == uri
            reopened = self._reopen(stored.get("run_id")) if same else None
            self.run_id: str = self._create(run, algo) if reopened is None else reopened
            self._log_params(algo, config)
        except HelmsmanError:
            raise
        except Exception as exc:
            raise HelmsmanError(
                f"could not start the MLflow run ({exc}); check "
                "MLFLOW_TRACKING_URI, or train without --track mlflow."
            ) from None
        _store(run, self.name, {"run_id": self.run_id, "tracking_uri": uri})
        self._active = True

    def _log_params(self, algo: str, config: dict[str, Any]) -> None:
        """Every config field not logged yet as a param (MLflow params cannot change), and the
        whole config as an artifact."""
        done = self.client.get_run(self.run_id).data.params
        params = [
            self.param(k, self._param(v))
            for k, v in {"algo": algo, **config}.items()
            if k not in done
        ]
        for i in range(0, len(params), 100):  # MLflow's limit per batch
            self.client.log_batch(self.run_id, params=params[i : i + 100])
        # not config.json: 'helmsman report DIR' takes a folder holding one for a run folder
        self.client.log_dict(self.run_id, {"algo": algo, "config": config}, "helmsman_config.json")

    def _reopen(self, run_id: str | None) -> str | None:
        if run_id is None:
            return None
        try:
            self.client.update_run(run_id, status="RUNNING")
        except Exception:  # deleted from the store since: a new run
            return None
        return run_id

    def _create(self, run: RunDir, algo: str) -> str:
        name = os.environ.get("MLFLOW_EXPERIMENT_NAME", "helmsman")
        experiment = self.client.get_experiment_by_name(name)
        if experiment is None:
            try:
                experiment_id = self.client.create_experiment(name)
            except Exception:  # created meanwhile by a parallel trial
                created = self.client.get_experiment_by_name(name)
                if created is None:
                    raise
                experiment_id = created.experiment_id
        else:
            experiment_id = experiment.experiment_id
        tags = {"helmsman.algo": algo, "helmsman.run_dir": str(run.path.resolve())}
        return self.client.create_run(experiment_id, run_name=run.path.name, tags=tags).info.run_id

    def _param(self, value: Any) -> str:
        text = value if isinstance(value, str) else json.dumps(value)
        return text[: self.max_param]  # only a long env_spec comes near; the artifact has it whole

    def log(self, step: int, metrics: dict[str, float]) -> None:
        now = int(time.time() * 1000)
        rows = [self.metric(k, v, now, step) for k, v in metrics.items()]
        self.client.log_batch(self.run_id, metrics=rows)

    def video(self, recording: Any) -> None:
        self.client.log_artifact(self.run_id, str(recording.path), "videos")

    def end(self, outcome: Outcome) -> None:
        for key, path in _paths(self.folder).items():
            self.client.set_tag(self.run_id, f"helmsman.{key}", path)
        if outcome == "finished" and self.folder.best.exists():
            self.client.log_artifact(self.run_id, str(self.folder.best), "checkpoints")
        self.client.set_terminated(self.run_id, self.STATUS[outcome])
