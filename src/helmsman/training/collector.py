"""The env collector of both training loops: ``N`` envs stepped together, and their bookkeeping.

A :class:`Collector` holds ``N`` copies of the run's env behind Gymnasium's vector API in
``SAME_STEP`` autoreset mode (:func:`~helmsman.training.envs.make_vec_env`) and does, for the
off-policy and the on-policy loop alike, what a loop needs besides acting and learning:

- the true final observation of each episode: in ``SAME_STEP`` mode an env that ends an episode
  is reset inside the same ``step()``, so the returned observation already starts the next
  episode and the final one comes through ``infos["final_obs"]``. Each transition's ``next_obs``
  is the state it led to, so a truncation can bootstrap from it and a termination does not;
- the finite checks: a NaN or inf in an observation or a reward stops the run with one sentence,
  after checkpointing the last good state without the broken envs
  (:meth:`~helmsman.training.lifecycle.Session.broken_env`);
- the episode sums (``rollout/ep_return``, ``rollout/ep_length``) and, per env, the reset of the
  exploration noise (:class:`~helmsman.training.noise.NoiseBank`) at each episode start;
- the observations the policy acts on and the running statistics of ``--norm-obs``, in the form
  the loop stores them (:class:`RawObservations`, :class:`NormalizedObservations`);
- the envs' part of every checkpoint (``envs``: the sync envs' snapshots mid-episode; ``noise``;
  the loop entries ``ep_return``, ``ep_length``, ``obs``) and its resume: the restored envs go on
  with the very episodes they were in, so a resumed run equals an uninterrupted one; where the
  checkpoint holds no snapshots (async envs, envs that do not pickle) or the session does not
  trust them (``--no-env-snapshot``), fresh episodes start, seeded ``seed + step``, and the loop
  cuts what it held (its ``on_fresh``).

The loop stores what :meth:`Collector.step` returns: the off-policy loop a transition per env
into its replay buffer, the on-policy loop a row of its rollout.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, Protocol, cast

import gymnasium as gym
import numpy as np
import torch

from helmsman.core.buffers import Batch
from helmsman.core.normalize import ObsNormalizer
from helmsman.training.envs import (
    EnvRef,
    check_finite,
    make_vec_env,
    restore_vec_env,
    snapshot_vec_env,
)
from helmsman.training.evaluation import clamp_to_space
from helmsman.training.lifecycle import Session, Snapshot
from helmsman.training.noise import NoiseBank


class Transitions(NamedTuple):
    """One step of the ``N`` envs: a transition per env, in the observations' form of the view."""

    obs: Any  # [N, obs_dim], the observations acted on
    reward: np.ndarray  # [N], the env's own
    terminated: np.ndarray  # [N] bool
    truncated: np.ndarray  # [N] bool
    next_obs: Any  # [N, obs_dim], the true next observations: the final one where an episode ended
    ended: np.ndarray  # the indices of the envs whose episode ended at this step


class Observations(Protocol):
    """How a loop sees the envs' raw observations: what the policy acts on, what is stored, and
    what the running statistics of ``--norm-obs`` fold in."""

    def first(self, raw: np.ndarray) -> Any:
        """The view of the first observations of fresh episodes ``[N, obs_dim]``."""
        ...

    def next(
        self, raw_next: np.ndarray, ended: np.ndarray, final: list[np.ndarray]
    ) -> tuple[Any, Any]:
        """``(next, true_next)`` after a step: ``raw_next: [N, obs_dim]`` (which starts the next
        episode in the envs ``ended``, indices) as the policy acts on it next, and each env's true
        next observation: ``raw_next[i]``, or in the ended envs their episode's final one
        (``final``, one per ended env)."""
        ...

    def save(self, obs: Any) -> torch.Tensor:
        """The checkpoint's ``loop["obs"]``."""
        ...

    def load(self, saved: torch.Tensor) -> Any:
        """Inverse of :meth:`save`."""
        ...


class RawObservations:
    """The off-policy view: raw observations (the env's dtype) in the replay buffer, normalized
    (``--norm-obs``) when the networks read them, with the statistics of that moment. The
    statistics fold every observation collected: each true next one and the first of each
    episode."""

    def __init__(self, norm: ObsNormalizer | None, device: torch.device) -> None:
        self.norm, self.device = norm, device

    def first(self, raw: np.ndarray) -> np.ndarray:
        if self.norm is not None:
            self.norm.update(torch.as_tensor(raw, device=self.device))
        return raw

    def next(
        self, raw_next: np.ndarray, ended: np.ndarray, final: list[np.ndarray]
    ) -> tuple[Any, Any]:
        true_next = raw_next
        if len(ended):  # stacked as they came (a final obs may have the env's own dtype)
            rows = list(raw_next)
            for i, obs in zip(ended, final, strict=True):
                rows[i] = obs
            true_next = np.stack(rows)
        if self.norm is not None:  # the true next observations, then the next episodes' first
            self.norm.update(torch.as_tensor(true_next, device=self.device))
            if len(ended):
                self.norm.update(torch.as_tensor(raw_next[ended], device=self.device))
        return raw_next, true_next

    def policy_input(self, obs: np.ndarray) -> torch.Tensor:
        """``obs: [N, obs_dim]`` as the networks read it: float32, normalized, in torch's own
        memory (a copy: see :class:`NormalizedObservations`)."""
        obs_t = torch.tensor(obs, dtype=torch.float32, device=self.device)
        return obs_t if self.norm is None else self.norm(obs_t)

    def batch(self, batch: Batch) -> Batch:
        """A sampled batch as the networks read it: its raw observations normalized with today's
        statistics."""
        if self.norm is None:
            return batch
        return batch._replace(obs=self.norm(batch.obs), next_obs=self.norm(batch.next_obs))

    def save(self, obs: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(obs))

    def load(self, saved: torch.Tensor) -> np.ndarray:
        return saved.numpy().reshape(-1, saved.shape[-1])  # checkpoints of one env held [obs_dim]


class NormalizedObservations:
    """The on-policy view: observations normalized as they are collected, with the statistics of
    that moment, as float32 tensors on the device; the rollout stores them so, and so the stored
    log-probabilities are recomputed from them exactly. The statistics (the policy's own
    :class:`~helmsman.core.normalize.ObsNormalizer`, the identity without ``--norm-obs``) fold every
    observation the policy acts on: the first of each episode included, the true final ones
    not (they are only bootstrapped from)."""

    def __init__(self, norm: ObsNormalizer, device: torch.device) -> None:
        self.norm, self.device = norm, device

    def _observe(self, raw: np.ndarray, fold: bool = True) -> torch.Tensor:
        # The normalized obs is a copy in torch's own (64-byte aligned) memory, never a view of
        # numpy's: MKL's products may differ in the last bit with their operands' alignment, and
        # a resumed session's observation comes from the checkpoint, so a view would make the
        # resume inexact. The statistics see the float32 values the policy does.
        raw32 = np.asarray(raw, dtype=np.float32)
        if fold:
            self.norm.update(raw32)
        return self.norm.normalized(raw32, self.device)

    def first(self, raw: np.ndarray) -> torch.Tensor:
        return self._observe(raw)

    def next(
        self, raw_next: np.ndarray, ended: np.ndarray, final: list[np.ndarray]
    ) -> tuple[Any, Any]:
        next_obs = self._observe(raw_next)
        if not len(ended):
            return next_obs, next_obs
        true_next = next_obs.clone()
        final_obs = self._observe(np.stack(final), fold=False)
        true_next[torch.as_tensor(ended, device=self.device)] = final_obs
        return next_obs, true_next

    def save(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.cpu()

    def load(self, saved: torch.Tensor) -> torch.Tensor:
        return saved.to(self.device)


def saved_envs(ckpt: dict[str, Any]) -> list[bytes] | None:
    """The env snapshots of a checkpoint: ``envs`` (one per env), ``env`` in checkpoints from
    before parallel envs, ``None`` where none could be taken."""
    if "envs" in ckpt:
        return ckpt["envs"]
    return None if ckpt.get("env") is None else [ckpt["env"]]


def _per_env(saved: Any, dtype: torch.dtype, n: int) -> np.ndarray:
    """A checkpoint's per-env counter ``[n]``, a numpy copy (one env's checkpoints held one)."""
    return torch.as_tensor(saved, dtype=dtype).reshape(n).numpy().copy()


class Collector:
    """``N`` envs stepped together for a loop (see the module docstring).

    ``state() -> (checkpoint entries, loop entries)`` is the loop's own part of a checkpoint (its
    buffer, say), which :meth:`snapshot` adds to the envs' part; ``noise``, when the loop explores
    with one, is reset at each env's episode start and checkpointed as ``noise``.
    """

    def __init__(
        self,
        session: Session,
        view: Observations,
        noise: NoiseBank | None = None,
        state: Snapshot = lambda: ({}, {}),
    ) -> None:
        self.session, self.view, self.noise, self.state = session, view, noise, state
        self.num_envs = n = session.cfg.num_envs
        self.ep_return, self.ep_length = np.zeros(n), np.zeros(n, dtype=np.int64)
        self.vec: gym.vector.VectorEnv | None = None
        self.obs: Any = None
        """The observations the envs are at, in the view's form: what the policy acts on next."""

    def start(
        self, ckpt: dict[str, Any] | None, on_fresh: Callable[[Any], None] | None = None
    ) -> None:
        """Open the envs for a fresh run (seeded ``seed``) or for the resume from ``ckpt``: the
        saved envs and episodes where the checkpoint holds them, the envs are sync and the
        session trusts the snapshots, else fresh episodes seeded ``seed + step`` (not bit-exact),
        the noise processes reset and ``on_fresh(obs)`` called with the observations (the view's
        form) the cut episodes had reached."""
        session, cfg, n = self.session, self.session.cfg, self.num_envs
        if ckpt is not None and self.noise is not None:
            self.noise.load_state_dict(ckpt.get("noise"))
        blobs = None if ckpt is None else saved_envs(ckpt)
        restore = blobs is not None and cfg.vector == "sync" and session.env_snapshot
        if ckpt is not None and blobs is not None and restore:
            self.vec = restore_vec_env(EnvRef.of(cfg), blobs)
            session.on_exit(self.vec.close)
            loop = ckpt["loop"]
            self.ep_return = _per_env(loop["ep_return"], torch.float64, n)
            self.ep_length = _per_env(loop["ep_length"], torch.int64, n)
            self.obs = self.view.load(loop["obs"])
            return
        self.vec = make_vec_env(EnvRef.of(cfg), n, cfg.vector)
        session.on_exit(self.vec.close)
        if ckpt is not None:  # the episodes of the checkpoint are cut
            if self.noise is not None:
                self.noise.reset()
            if on_fresh is not None:
                on_fresh(self.view.load(ckpt["loop"]["obs"]))
        raw, _ = self.vec.reset(seed=cfg.seed if ckpt is None else cfg.seed + session.step)
        self.obs = self.view.first(raw)

    def step(self, env_action: np.ndarray) -> Transitions:
        """Step every env with ``env_action: [N, A]`` (env units; clamped to the env's bounds in
        its own dtype: :func:`~helmsman.training.evaluation.clamp_to_space`), check what came back,
        count the env steps and the episodes that ended; the envs are then at the next
        observations."""
        vec = self.vec
        assert vec is not None, "Collector.start opens the envs before a step"
        space = vec.single_action_space  # the env's own dtype and bounds
        raw_next, reward, terminated, truncated, infos = vec.step(
            clamp_to_space(env_action, space)
        )
        ended = np.flatnonzero(np.logical_or(terminated, truncated))
        final = [infos["final_obs"][i] for i in ended]  # SAME_STEP: raw_next starts a new episode
        self._check(raw_next, reward, ended, final)
        next_obs, true_next = self.view.next(raw_next, ended, final)
        done = Transitions(self.obs, reward, terminated, truncated, true_next, ended)
        self.obs = next_obs
        self._count(done)
        if self.session.step_hooks:  # the callbacks' on_step, when one has it
            self.session.step_end(done)
        return done

    def snapshot(self, keep_envs: bool = True) -> tuple[dict[str, Any], dict[str, Any]]:
        """The loop's state and the envs' for a checkpoint (``keep_envs=False``: without the envs,
        after one broke)."""
        entries, loop = self.state()
        vec = cast(gym.vector.VectorEnv, self.vec)  # start() opened it
        entries = {**entries, "envs": snapshot_vec_env(vec) if keep_envs else None}
        if self.noise is not None:
            entries["noise"] = self.noise.state_dict()
        counters = {
            "ep_return": torch.tensor(self.ep_return),
            "ep_length": torch.tensor(self.ep_length),
        }
        return entries, {**counters, "obs": self.view.save(self.obs), **loop}

    def _check(
        self, raw_next: np.ndarray, reward: np.ndarray, ended: np.ndarray, final: list[np.ndarray]
    ) -> None:
        """Each env's true next observation and reward, then the first observation of each new
        episode, must be finite (env ``i``'s transition is env step ``step + i + 1``)."""
        step, finals = self.session.step, dict(zip(ended.tolist(), final, strict=True))
        rows = [(i, finals.get(i, raw_next[i]), float(reward[i])) for i in range(self.num_envs)]
        rows += [(i, raw_next[i], 0.0) for i in finals]
        for i, obs, r in rows:
            problem = check_finite(step + i + 1, obs, r)
            if problem is not None:  # the last good state; the broken envs are not kept
                raise self.session.broken_env(problem, lambda: self.snapshot(keep_envs=False))

    def _count(self, done: Transitions) -> None:
        session = self.session
        session.step += self.num_envs
        self.ep_return += done.reward
        self.ep_length += 1
        for i in done.ended:
            session.episode_done(float(self.ep_return[i]), int(self.ep_length[i]))
            self.ep_return[i], self.ep_length[i] = 0.0, 0
            if self.noise is not None:
                self.noise.reset(int(i))


def step_stats(done: Transitions) -> dict[str, float]:
    """The ``on_rollout_end`` stats of one step of the envs (an off-policy loop's collection)."""
    return {
        "rollout/transitions": float(len(done.reward)),
        "rollout/episodes": float(len(done.ended)),
        "rollout/reward_mean": float(np.mean(done.reward)),
    }
