"""The Python API: ``helmsman.train``, ``helmsman.load`` and what they return."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from helmsman.algos import get as algorithm
from helmsman.checkpoints import load_checkpoint
from helmsman.envs import check_box_env, evaluate_policy, make_env
from helmsman.errors import HelmsmanError
from helmsman.metrics import read_metrics
from helmsman.registry import AlgorithmSpec
from helmsman.runs import RunDir, read_config


@dataclass
class Run:
    """A trained (or training) run: its folder, algorithm and deterministic-by-default policy."""

    run_dir: Path
    algo: str
    env_id: str
    policy: Any
    step: int
    interrupted: bool = False
    spaces: dict[str, np.ndarray] | None = None
    """``obs_low``, ``obs_high``, ``action_low``, ``action_high`` of the env it was trained on."""

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Action(s) in the environment's units for raw observation(s)."""
        return self.policy.act(obs, deterministic=deterministic)

    def evaluate(self, episodes: int = 10, seed: int = 0, deterministic: bool = True) -> dict[str, Any]:
        """Mean and std of the return over ``episodes`` fresh episodes (seeds ``seed + i``)."""
        return evaluate(self.policy, self.env_id, self.algo, episodes, seed, deterministic)

    def metrics(self) -> dict[str, list[tuple[int, float]]]:
        """``{metric: [(step, value), ...]}`` read from the run's ``metrics.csv``."""
        return read_metrics(self.run_dir)


def evaluate(policy: Any, env_id: str, algo: str, episodes: int, seed: int, deterministic: bool = True) -> dict[str, Any]:
    if episodes < 1:
        raise HelmsmanError(f"episodes must be at least 1, got {episodes}.")
    env = make_env(env_id)
    check_box_env(env, algo)
    try:
        return evaluate_policy(policy, env, episodes, seed, deterministic)
    finally:
        env.close()


def train(algo: str | AlgorithmSpec, env: str | None = None, steps: int | None = None, *, preset: str | None = "auto",
          resume: bool = False, env_snapshot: bool = True, **overrides: Any) -> Run:
    """Train ``algo`` (a name of :data:`helmsman.algos.ALGORITHMS`, or a spec) on ``env`` and return the :class:`Run`.

    ``overrides`` are config fields (``seed=1``, ``run_dir="runs/x"``, ``batch_size=512``...);
    unset ones come from the env's preset, then the defaults. ``resume=True`` continues the run in
    ``run_dir``; ``env_snapshot=False`` then starts fresh episodes instead of unpickling the env
    snapshot of its ``last.pt``. Example::

        run = helmsman.train("sac", "Pendulum-v1", steps=10_000)
        run.act(obs)  # deterministic action
    """
    spec = algo if isinstance(algo, AlgorithmSpec) else algorithm(algo)
    if steps is not None:
        overrides["steps"] = steps
    overrides.setdefault("progress", False)
    if resume:
        run_dir = overrides.pop("run_dir", None)
        if not run_dir:
            raise HelmsmanError("resume=True needs the run_dir of the run to continue.")
        cfg = spec.config_from_run(run_dir, **overrides)
    else:
        cfg = spec.make_config(env, preset, **overrides)
    result = spec.train(cfg, resume=resume, env_snapshot=env_snapshot)
    return Run(Path(result.run_dir), spec.name, cfg.env, result.policy, result.step, result.interrupted)


def load(path: str | Path, checkpoint: Literal["best", "last"] = "best") -> Run:
    """Load a run folder (its best checkpoint by default, else the last) or a checkpoint file."""
    path = Path(path)
    if not path.exists():
        raise HelmsmanError(f"{str(path)!r} does not exist; pass a run folder (the --run-dir of a training run) or a checkpoint file.")
    if path.is_dir():
        run = RunDir(path)
        algo, values = read_config(path)  # a clear error when this is no run folder
        file = run.best if checkpoint == "best" and run.best.exists() else run.last
        ckpt = load_checkpoint(file, algo=algo, env_id=values.get("env"))
    else:
        file = path
        ckpt = load_checkpoint(file)
    policy = algorithm(ckpt.get("algo", "?")).policy_from_checkpoint(ckpt, file)
    step = ckpt["step"] if "step" in ckpt else ckpt["loop"]["step"]
    # a checkpoint inside a run folder belongs to that folder; a loose one to the folder it is in
    run_dir = file.parent.parent if file.parent.name == "checkpoints" else file.parent
    return Run(run_dir, ckpt["algo"], ckpt["env_id"], policy, int(step), spaces=spaces_of(ckpt))


def spaces_of(ckpt: dict) -> dict[str, np.ndarray]:
    """The observation and action bounds a checkpoint was trained with; for older checkpoints,
    which did not store the observation bounds, read from a new instance of their env."""
    if "obs_low" in ckpt:
        return {k: ckpt[k].double().numpy() for k in ("obs_low", "obs_high", "action_low", "action_high")}
    env = make_env(ckpt["env_id"])
    try:
        obs, act = env.observation_space, env.action_space
        return {"obs_low": obs.low.astype(np.float64), "obs_high": obs.high.astype(np.float64),
                "action_low": act.low.astype(np.float64), "action_high": act.high.astype(np.float64)}
    finally:
        env.close()


__all__ = ["Run", "evaluate", "load", "train"]
