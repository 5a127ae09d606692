"""The Python API: ``helmsman.train``, ``helmsman.load`` and what they return."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from helmsman.algos import get as algorithm
from helmsman.errors import HelmsmanError
from helmsman.training.checkpoints import load_checkpoint
from helmsman.training.envs import EnvRef, Trust, check_box_env, factory_path, require_trusted
from helmsman.training.evaluation import evaluate_policy
from helmsman.training.history import history_step, resolve_checkpoint
from helmsman.training.metrics import read_metrics
from helmsman.training.networks import encoder_path, require_trusted_encoder
from helmsman.training.registry import AlgorithmSpec
from helmsman.training.runs import RunDir, read_config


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
    env: EnvRef | None = None
    """How to rebuild that env (its id, kwargs, factory or spec)."""
    stopped_by: str | None = None
    """The callback hook that stopped training early, if one did."""
    stop_reason: str | None = None
    """Why it stopped early: a stop rule's sentence (``eval/return -140 reached
    --stop-return -150``), else which hook returned True."""
    trust_env_code: Trust = False
    """Whether the env code its config names may run (:data:`helmsman.training.envs.Trust`):
    ``True`` for a run trained in this process (its env was given by the caller)."""

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Action(s) in the environment's units for raw observation(s): ``[obs_dim]`` or a batch
        ``[B, obs_dim]`` (another shape is refused in one sentence that names the expected one)."""
        obs = np.asarray(obs)
        if self.spaces is not None:  # the checkpoint's bounds: the env's own observation shape
            from torch import nn

            from helmsman.core.nets import frame_shape

            frame = frame_shape(self.policy) if isinstance(self.policy, nn.Module) else None
            shape = tuple(np.asarray(self.spaces["obs_low"]).shape)
            # a pixel policy's frame, flat or not; a multi-input one takes its flat vector
            self._refuse_shape(obs, frame if frame and int(np.prod(frame)) == int(np.prod(shape))
                               else shape)
        try:
            return self.policy.act(obs, deterministic=deterministic)
        except RuntimeError:  # torch's shape error: say the size the first layer takes
            from torch import nn

            modules: Any = getattr(self.policy, "modules", list)()
            first = next((m for m in modules if isinstance(m, nn.Linear)), None)
            if first is not None:
                self._refuse_shape(obs, (int(first.in_features),))
            raise

    def _refuse_shape(self, obs: np.ndarray, shape: tuple[int, ...]) -> None:
        """One sentence unless ``obs`` is one observation of ``shape``, a batch of them, or
        either flattened (an image policy takes ``[H, W, C]`` frames or their flat vectors)."""
        flat = int(np.prod(shape))
        if obs.shape in (shape, (flat,)) or obs.shape[1:] in (shape, (flat,)):
            return
        batch = ", ".join(["B", *map(str, shape)])
        raise HelmsmanError(
            f"Run.act takes an observation of shape {shape} or a batch of shape ({batch}) "
            f"for {self.env_id}, got shape {obs.shape}."
        )

    def evaluate(self, episodes: int = 10, seed: int = 0, deterministic: bool = True, *,
                 trust_env_code: Trust = False) -> dict[str, Any]:
        """Mean and std of the return over ``episodes`` fresh episodes (seeds ``seed + i``).

        A loaded run's env factory, ``module:`` or env spec entry point is imported only with
        ``trust_env_code=True`` (here or at :func:`load`): a run folder is not trusted code."""
        self.check_env(trust_env_code)
        return evaluate(self.policy, self.env or self.env_id, self.algo, episodes, seed,
                        deterministic)

    def check_env(self, trust_env_code: Trust = False) -> None:
        """Refuse in one sentence to build an env whose code this run's config names, unless the
        run or the call trusts it (:func:`helmsman.training.envs.require_trusted`)."""
        trust = trust_env_code or self.trust_env_code
        require_trusted(self.env or EnvRef(self.env_id), str(self.run_dir), trust)

    def metrics(self) -> dict[str, list[tuple[int, float]]]:
        """``{metric: [(step, value), ...]}`` read from the run's ``metrics.csv``."""
        return read_metrics(self.run_dir)


def evaluate(policy: Any, env_id: str | EnvRef, algo: str, episodes: int, seed: int,
             deterministic: bool = True) -> dict[str, Any]:
    if episodes < 1:
        raise HelmsmanError(f"episodes must be at least 1, got {episodes}.")
    env = EnvRef.of(env_id).make()
    check_box_env(env, algo)
    try:
        return evaluate_policy(policy, env, episodes, seed, deterministic)
    finally:
        env.close()


def train(algo: str | AlgorithmSpec, env: str | gym.Env | Callable[[], gym.Env] | None = None,
          steps: int | None = None, *, preset: str | None = "auto", resume: bool = False,
          env_snapshot: bool = True, callbacks: Sequence[Any] = (), trust_env_code: Trust = False,
          **overrides: Any) -> Run:
    """Train ``algo`` (a name of :data:`helmsman.algos.ALGORITHMS`, or a spec) on ``env`` and
    return the :class:`Run`.

    ``env`` is a Gymnasium id (``"package.module:EnvId"`` imports the module first), an env
    instance (wrapped or not: it is rebuilt from its ``spec``, so evaluate, export and resume work
    on the run), or a module-level function that returns one (stored by its import path).

    ``overrides`` are config fields (``seed=1``, ``run_dir="runs/x"``, ``batch_size=512``...);
    unset ones come from the env's preset, then the defaults. ``resume=True`` continues the run in
    ``run_dir``; ``env_snapshot=False`` then starts fresh episodes instead of unpickling the env
    snapshot of its ``last.pt``; a resumed run whose config names env code (a factory, a
    ``module:``, an env spec's entry point) needs ``trust_env_code=True``, since a run folder is not
    trusted code. ``encoder`` (a class or module-level function called with ``obs_dim``, returning
    an ``nn.Module`` with an int ``out_dim``) builds every network's observation encoder; the run
    stores its import path. ``callbacks`` hook into the run (:class:`helmsman.Callback`: every
    metrics row, evaluation and checkpoint, env step and rollout; a hook returning True stops the
    run; :class:`helmsman.StopOnReturn`, :class:`helmsman.StopOnSuccess` and
    :class:`helmsman.StopOnNoImprovement` are stop rules judged on evaluations). Example::

        run = helmsman.train("sac", "Pendulum-v1", steps=10_000)
        run.act(obs)  # deterministic action
    """
    spec = algo if isinstance(algo, AlgorithmSpec) else algorithm(algo)
    if env is not None and not isinstance(env, str):
        env, found = env_settings(env)
        overrides.update(found)
    if steps is not None:
        overrides["steps"] = steps
    if callable(overrides.get("encoder")):
        overrides["encoder"] = encoder_path(overrides["encoder"])
    overrides.setdefault("progress", False)
    if resume:
        run_dir = overrides.pop("run_dir", None)
        if not run_dir:
            raise HelmsmanError("resume=True needs the run_dir of the run to continue.")
        cfg = spec.config_from_run(run_dir, **overrides)
        require_trusted(EnvRef.of(cfg), str(RunDir(run_dir).config), trust_env_code)
        require_trusted_encoder(cfg, str(RunDir(run_dir).config), trust_env_code)
    else:
        cfg = spec.make_config(env, preset, **overrides)
    origin = None if resume else {"preset": spec.preset_name(cfg.env, preset)}
    result = spec.train(cfg, resume=resume, env_snapshot=env_snapshot, callbacks=callbacks,
                        origin=origin)
    return Run(Path(result.run_dir), spec.name, cfg.env, result.policy, result.step,
               result.interrupted, env=EnvRef.of(cfg), stopped_by=result.stopped_by,
               stop_reason=result.stop_reason, trust_env_code=True)


def env_settings(env: gym.Env | Callable[[], gym.Env]) -> tuple[str, dict[str, str]]:
    """``(name, config fields)`` that rebuild an env instance or a factory in any later command."""
    if isinstance(env, gym.Env):
        spec = env.spec
        if spec is None:
            raise HelmsmanError(
                f"the env instance {env} has no Gymnasium spec, so no later command could "
                "rebuild it; register it with gymnasium.register, or pass a module-level "
                "function that returns it."
            )
        try:
            text = spec.to_json()
        except Exception as exc:  # kwargs or wrapper arguments that are not JSON
            raise HelmsmanError(
                f"the env instance {spec.id} cannot be stored to be rebuilt ({exc}); pass a "
                "module-level function that returns it instead."
            ) from None
        return spec.id, {"env_spec": text}
    if callable(env):
        path = factory_path(env)
        probe = env()
        try:
            name = probe.spec.id if probe.spec is not None else type(probe.unwrapped).__name__
        finally:
            probe.close()
        return name, {"env_factory": path}
    raise HelmsmanError("env must be a Gymnasium id, an env instance or a function returning "
                        f"one, not {type(env).__name__}.")


def load(path: str | Path, checkpoint: str = "best", *, trust_env_code: Trust = False) -> Run:
    """Load a run folder (its best checkpoint by default, else the last) or a checkpoint file.

    ``checkpoint`` names one of a run folder's: ``"best"`` (``last`` when it has no
    ``best.pt``), ``"last"`` or ``"step-K"`` of its history (``--keep-checkpoints``); a name the
    folder does not hold is refused in one sentence listing those it does.

    No env is built and nothing the run names is imported: the checkpoint carries the policy's
    sizes and spaces. ``trust_env_code=True`` lets :meth:`Run.evaluate` import and call the env
    code its config names (a factory, a ``module:``, an env spec's entry point); a string trusts
    only that env id (the ``--env`` given again)."""
    path = Path(path)
    if checkpoint not in ("best", "last") and not path.is_dir():
        history_step(checkpoint)  # a name that can be no checkpoint: refused before the path
    if not path.exists():
        raise HelmsmanError(f"{str(path)!r} does not exist; pass a run folder (the --run-dir of "
                            "a training run) or a checkpoint file.")
    if path.is_dir():
        run = RunDir(path)
        algo, values = read_config(path)  # a clear error when this is no run folder
        file = resolve_checkpoint(run, checkpoint)
        ckpt = load_checkpoint(file, algo=algo, env_id=values.get("env"))
    else:
        file = path
        ckpt = load_checkpoint(file)
    require_trusted_encoder(ckpt["config"], str(file), trust_env_code)
    policy = algorithm(ckpt.get("algo", "?")).policy_from_checkpoint(ckpt, file)
    ref = EnvRef.of(ckpt["config"])
    step = ckpt["step"] if "step" in ckpt else ckpt["loop"]["step"]
    # a checkpoint inside a run folder belongs to that folder; a loose one to the folder it is in
    run_dir = file.parent.parent if file.parent.name == "checkpoints" else file.parent
    return Run(run_dir, ckpt["algo"], ckpt["env_id"], policy, int(step), spaces=spaces_of(ckpt),
               env=ref, trust_env_code=trust_env_code)


SPACE_KEYS = ("obs_low", "obs_high", "action_low", "action_high")


def spaces_of(ckpt: dict) -> dict[str, np.ndarray] | None:
    """The observation and action bounds a checkpoint was trained with; ``None`` for older
    checkpoints, which did not store them all (no env is built to read them: that would run
    whatever the checkpoint's config names)."""
    if not all(k in ckpt for k in SPACE_KEYS):
        return None
    return {k: ckpt[k].double().numpy() for k in SPACE_KEYS}


__all__ = ["Run", "evaluate", "load", "train"]
