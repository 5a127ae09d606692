"""The Python API: ``helmsman.train``, ``helmsman.load`` and what they return."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from helmsman.algos import ALGORITHMS
from helmsman.envs import check_box_env, evaluate_policy, make_env
from helmsman.errors import HelmsmanError
from helmsman.runs import RunDir, load_checkpoint, read_config, read_metrics


def algorithm(name: str) -> Any:
    """The module of algorithm ``name``, with a clear error for an unknown one."""
    if name not in ALGORITHMS:
        raise HelmsmanError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGORITHMS)}.")
    return ALGORITHMS[name]


@dataclass
class Run:
    """A trained (or training) run: its folder, algorithm and deterministic-by-default policy."""

    run_dir: Path
    algo: str
    env_id: str
    policy: Any
    step: int
    interrupted: bool = False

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


def train(algo: str, env: str, steps: int | None = None, *, preset: str | None = "auto", resume: bool = False, **overrides: Any) -> Run:
    """Train ``algo`` on ``env`` and return the :class:`Run`.

    ``overrides`` are config fields (``seed=1``, ``run_dir="runs/x"``, ``batch_size=512``...);
    unset ones come from the env's preset, then the defaults. Example::

        run = helmsman.train("sac", "Pendulum-v1", steps=10_000)
        run.act(obs)  # deterministic action
    """
    module = algorithm(algo)
    if steps is not None:
        overrides["steps"] = steps
    overrides.setdefault("progress", False)
    if resume:
        run_dir = overrides.pop("run_dir", None)
        if not run_dir:
            raise HelmsmanError("resume=True needs the run_dir of the run to continue.")
        cfg = module.config_from_run(run_dir, **overrides)
    else:
        cfg = module.make_config(env, preset, **overrides)
    result = module.train(cfg, resume=resume)
    return Run(Path(result.run_dir), algo, cfg.env, result.policy, result.step, result.interrupted)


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
    module = algorithm(ckpt.get("algo", "?"))
    policy = module.policy_from_checkpoint(ckpt, file)
    step = ckpt["step"] if "step" in ckpt else ckpt["loop"]["step"]
    return Run(file.parent.parent, ckpt["algo"], ckpt["env_id"], policy, int(step))


__all__ = ["Run", "evaluate", "load", "train"]
