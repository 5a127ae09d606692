"""The on-policy loop shared by REINFORCE, PPO and TRPO: collect ``[T, N]``, estimate, update.

Each algorithm module keeps its own config (a subclass of :class:`OnPolicyConfig`), losses and
``update()``, and hands them to :func:`train` as an :class:`OnPolicyAlgorithm`. Everything else
is here, once:

- ``N`` parallel envs through Gymnasium's vector API in ``SAME_STEP`` autoreset mode
  (:func:`helmsman.envs.make_vec_env`): every step is a real transition and the true final
  observation of an episode is read from ``infos["final_obs"]``, so a truncation bootstraps from
  ``V(final obs)`` (stored as the buffer's ``final_value``) and a termination from nothing.
- The policy (:class:`~helmsman.nets.GaussianActor`) samples on ``[-1, 1]``; the env gets the
  sample clipped (or squashed) and mapped onto its bounds, the buffer keeps the sample itself.
- Running observation normalization (statistics inside the actor, so in every checkpoint and in
  the loaded policy) and return-based reward scaling.
- The run folder, metrics, progress bar, evaluation, best/last checkpoints, Ctrl-C, NaN checks and
  exact resume: on CPU with a sync vector env, every sub-env is snapshotted mid-episode and the
  partly filled rollout is saved, so a resumed run equals an uninterrupted one. An async vector
  env cannot be snapshotted (its envs live in worker processes): a resumed async run starts fresh
  episodes and is not bit-exact.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from torch import nn

from helmsman.buffers import RolloutBuffer
from helmsman.envs import (
    check_box_env,
    check_finite,
    evaluate_policy,
    make_env,
    make_vec_env,
    restore_vec_env,
    snapshot_vec_env,
)
from helmsman.errors import HelmsmanError
from helmsman.nets import GaussianActor, mlp, orthogonal_init
from helmsman.normalize import RewardScaler
from helmsman.returns import gae
from helmsman.runs import (
    EVAL_SEED_OFFSET,
    Accumulator,
    MetricsLogger,
    Progress,
    RunDir,
    RunSettings,
    StopOnSigint,
    TrainResult,
    broken_env_error,
    default_run_dir,
    load_checkpoint,
    record_evaluation,
    refuse_overwrite,
    resolve_device,
    rng_state,
    run_checks,
    save_checkpoint,
    set_rng_state,
    torch_threads,
    validate_config,
    write_config,
)


@dataclass(frozen=True)
class OnPolicyConfig(RunSettings):
    """Settings every on-policy algorithm shares (each algorithm's config adds its own)."""

    env: str = "InvertedPendulum-v5"
    """Gymnasium environment id; any env with a finite Box action space (MuJoCo ones too)."""
    steps: int = 1_000_000
    """Total environment steps (summed over the parallel envs)."""
    seed: int = 0
    """Seed for networks, sampling and the environments (env i is seeded seed + i)."""
    eval_every: int = 10_000
    """Env steps between deterministic evaluations (at the next rollout end, and at the end)."""
    log_every: int = 2_048
    """Env steps between rows of training metrics (written at rollout ends)."""
    num_envs: int = 1
    """Parallel environments (Gymnasium vector API)."""
    vector: Literal["sync", "async"] = "sync"
    """'sync' steps the envs in this process (exact resume); 'async' in one process each."""
    n_steps: int = 2048
    """Steps per env per rollout: a rollout holds n_steps * num_envs transitions."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda (1 = Monte-Carlo returns with bootstrap, 0 = one-step TD)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths (tanh) of the policy and of the value network."""
    squash: bool = False
    """Tanh-squashed Gaussian policy (stores the pre-tanh sample) instead of a clipped Gaussian."""
    state_dependent_std: bool = False
    """Log-std from a network head instead of a state-independent parameter."""
    init_log_std: float = 0.0
    """Initial log-std of the policy, on the normalized action scale [-1, 1]."""
    norm_obs: bool = False
    """Running observation normalization (saved in checkpoints, applied by the loaded policy)."""
    norm_reward: bool = False
    """Scale rewards by the running std of the discounted return (learner only; logs stay raw)."""


def onpolicy_checks(cfg: OnPolicyConfig) -> list[tuple[bool, str]]:
    """The validity checks of the shared fields (an algorithm adds its own)."""
    return run_checks(cfg) + [
        (cfg.num_envs >= 1, "num_envs must be at least 1"),
        (cfg.n_steps >= 1, "n_steps must be at least 1"),
        (0.0 <= cfg.gamma <= 1.0, "gamma must lie in [0, 1]"),
        (0.0 <= cfg.gae_lambda <= 1.0, "gae_lambda must lie in [0, 1]"),
        (len(cfg.hidden) >= 1 and min(cfg.hidden) >= 1, "hidden needs at least one positive width"),
    ]


def preset_for(env_id: str, presets: dict[str, dict]) -> str | None:
    """The preset an env id gets by default: its own (``InvertedPendulum-v5`` -> ``invertedpendulum``)
    where the algorithm has one, else ``mujoco`` for MuJoCo envs."""
    own = env_id.split("-")[0].lower()
    if own in presets:
        return own
    try:
        import gymnasium as gym

        entry = str(gym.spec(env_id).entry_point)
    except Exception:
        return None
    return "mujoco" if "mujoco" in entry and "mujoco" in presets else None


# -- the agent ------------------------------------------------------------------------------------
class ActorCritic(nn.Module):
    """The policy (:class:`GaussianActor`, holding the observation statistics) and a separate
    value network ``V(obs: [B, obs_dim]) -> [B]`` on normalized observations."""

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray, cfg: OnPolicyConfig) -> None:
        super().__init__()
        self.actor = make_actor(obs_dim, action_dim, low, high, cfg)
        self.critic = orthogonal_init(mlp(obs_dim, cfg.hidden, 1, nn.Tanh), last_gain=1.0)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)


def make_actor(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray, cfg: OnPolicyConfig) -> GaussianActor:
    return GaussianActor(obs_dim, action_dim, low, high, cfg.hidden, cfg.squash, cfg.state_dependent_std,
                         cfg.init_log_std, cfg.norm_obs)


class RolloutBatch(NamedTuple):
    """A flattened rollout (or a minibatch of it); ``B`` = transitions."""

    obs: torch.Tensor  # [B, obs_dim], normalized as the policy saw it
    sample: torch.Tensor  # [B, A], unclipped Gaussian sample or pre-tanh u
    log_prob: torch.Tensor  # [B], log pi_old(sample | obs)
    value: torch.Tensor  # [B], V_old(obs)
    advantage: torch.Tensor  # [B]
    returns: torch.Tensor  # [B], value targets

    def index(self, idx: torch.Tensor) -> RolloutBatch:
        return RolloutBatch(*(x[idx] for x in self))

    def minibatches(self, size: int) -> list[RolloutBatch]:
        """A random partition into minibatches of ``size`` (the last may be smaller)."""
        perm = torch.randperm(self.obs.shape[0], device=self.obs.device)
        return [self.index(perm[i : i + size]) for i in range(0, len(perm), size)]


def explained_variance(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``1 - Var[target - prediction] / Var[target]`` (1: perfect, 0: no better than a constant)."""
    var = target.var(unbiased=False)
    return torch.where(var > 0, 1.0 - (target - prediction).var(unbiased=False) / var, torch.zeros_like(var))


def policy_metrics(actor: GaussianActor, dist: Any) -> dict[str, torch.Tensor]:
    """``train/entropy`` (of the Gaussian under the policy) and ``train/log_std_mean``."""
    base = actor.base_dist(dist)
    return {"train/entropy": base.entropy().mean().detach(), "train/log_std_mean": base.log_std.mean().detach()}


Targets = Callable[[dict[str, torch.Tensor], torch.Tensor, OnPolicyConfig], tuple[torch.Tensor, torch.Tensor]]


def gae_targets(rows: dict[str, torch.Tensor], next_values: torch.Tensor, cfg: OnPolicyConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """``(advantages, returns)`` ``[T, N]`` by :func:`helmsman.returns.gae`."""
    return gae(rows["reward"], rows["value"], next_values, rows["terminated"], rows["truncated"], cfg.gamma, cfg.gae_lambda)


@dataclass(frozen=True)
class OnPolicyAlgorithm:
    """What an algorithm module hands to :func:`train`."""

    name: str
    make_optimizers: Callable[[ActorCritic, Any], Any]
    """``(agent, cfg) -> optimizers`` with ``state_dict()`` / ``load_state_dict()``."""
    update: Callable[[ActorCritic, Any, RolloutBatch, Any, float], dict[str, torch.Tensor]]
    """``(agent, optimizers, rollout, cfg, progress_remaining) -> metrics`` (0-d tensors)."""
    targets: Targets = gae_targets
    checks: Callable[[Any], list[tuple[bool, str]]] = lambda cfg: []  # noqa: E731


# -- training -------------------------------------------------------------------------------------
def train(cfg: OnPolicyConfig, algo: OnPolicyAlgorithm, resume: bool = False, stop_at: int | None = None) -> TrainResult:
    """Train ``algo`` as ``cfg`` says, writing the run folder; ``resume`` continues from ``last.pt``.

    ``stop_at`` ends the session after that many env steps, as a Ctrl-C would (a checkpoint is
    written, mid-rollout if need be).
    """
    name, label = algo.name, algo.name.upper()
    validate_config(label, onpolicy_checks(cfg) + algo.checks(cfg))
    cfg = replace(cfg, run_dir=default_run_dir(cfg, name))
    device = resolve_device(cfg.device)
    run = RunDir(cfg.run_dir)
    if not resume:
        refuse_overwrite(run)
    eval_env = make_env(cfg.env)
    obs_dim, action_dim, low, high = check_box_env(eval_env, name)
    try:
        with torch_threads(cfg.threads):
            return _train(cfg, algo, resume, stop_at, run, device, eval_env, obs_dim, action_dim, low, high)
    finally:
        eval_env.close()


def _train(cfg: OnPolicyConfig, algo: OnPolicyAlgorithm, resume: bool, stop_at: int | None, run: RunDir,
           device: torch.device, eval_env: Any, obs_dim: int, action_dim: int, low: np.ndarray,
           high: np.ndarray) -> TrainResult:
    name, label = algo.name, algo.name.upper()
    N, T = cfg.num_envs, cfg.n_steps

    torch.manual_seed(cfg.seed)
    agent = ActorCritic(obs_dim, action_dim, low, high, cfg).to(device)
    actor = agent.actor
    opt = algo.make_optimizers(agent, cfg)
    buffer = RolloutBuffer(T, N, obs_dim, action_dim, device)
    scaler = RewardScaler(N, cfg.gamma, cfg.norm_reward)
    acc = Accumulator()
    step, episodes, best_return, recent_return = 0, 0, -math.inf, None
    ep_return, ep_length = np.zeros(N), np.zeros(N, dtype=np.int64)
    marks = {"log": 0, "eval": 0, "checkpoint": 0}  # the step each was last done at
    last_eval: dict[str, Any] | None = None

    def observe(raw: np.ndarray, update_stats: bool = True) -> torch.Tensor:
        raw_t = torch.as_tensor(np.asarray(raw), dtype=torch.float32, device=device)
        if update_stats:
            actor.obs_norm.update(raw_t)
        return actor.obs_norm(raw_t)

    if resume:
        ckpt = load_checkpoint(run.last, algo=name, env_id=cfg.env)
        agent.load_state_dict(ckpt["agent"])
        opt.load_state_dict(ckpt["optimizers"])
        buffer.load_state_dict(ckpt["buffer"])
        scaler.load_state_dict(ckpt["reward_scaler"])
        acc.load_state_dict(ckpt["accumulator"], device)
        set_rng_state(ckpt["rng"])
        write_config(run, name, cfg)  # a resume may have extended the run's steps
        loop = ckpt["loop"]
        step, episodes, best_return, recent_return = loop["step"], loop["episodes"], loop["best_return"], loop["recent_return"]
        marks = dict(loop["marks"])
        if ckpt["envs"] is not None and cfg.vector == "sync":
            vec = restore_vec_env(cfg.env, ckpt["envs"])
            ep_return, ep_length = loop["ep_return"].numpy().copy(), loop["ep_length"].numpy().copy()
            obs = loop["obs"].to(device)
        else:  # not snapshotted (async, or an env that does not pickle): fresh episodes, not bit-exact
            vec = make_vec_env(cfg.env, N, cfg.vector)
            if buffer.pos:  # the stored rows end here: cut them as a truncation, bootstrapped
                with torch.no_grad():
                    buffer.truncated[buffer.pos - 1] = torch.maximum(buffer.truncated[buffer.pos - 1], 1.0 - buffer.terminated[buffer.pos - 1])
                    buffer.final_value[buffer.pos - 1] = agent.value(loop["obs"].to(device))
            raw, _ = vec.reset(seed=cfg.seed + step)
            obs = observe(raw)
            scaler.ret[:] = 0.0
    else:
        run.create()
        write_config(run, name, cfg)
        vec = make_vec_env(cfg.env, N, cfg.vector)
        raw, _ = vec.reset(seed=cfg.seed)
        obs = observe(raw)
    logger = MetricsLogger(run, resume_from_step=step if resume else None, tensorboard=cfg.tensorboard)

    def policy_payload() -> dict[str, Any]:
        return {"algo": name, "env_id": cfg.env, "config": asdict(cfg), "obs_dim": obs_dim,
                "action_dim": action_dim, "actor": actor.state_dict()}

    def checkpoint(env_blobs: list[bytes] | None) -> None:
        marks["checkpoint"] = step
        save_checkpoint(run.last, {
            **policy_payload(), "agent": agent.state_dict(),
            "optimizers": opt.state_dict(), "buffer": buffer.state_dict(),
            "reward_scaler": scaler.state_dict(), "accumulator": acc.state_dict(),
            "rng": rng_state(), "envs": env_blobs,
            "loop": {
                "step": step, "episodes": episodes, "best_return": best_return, "recent_return": recent_return,
                "marks": dict(marks), "ep_return": torch.as_tensor(ep_return), "ep_length": torch.as_tensor(ep_length),
                "obs": obs.cpu(),
            },
        })

    def evaluate_now() -> dict[str, Any]:
        nonlocal best_return
        marks["eval"] = step
        agent.eval()
        result = evaluate_policy(actor, eval_env, cfg.eval_episodes, cfg.seed + EVAL_SEED_OFFSET)
        agent.train()
        best_return = record_evaluation(logger, step, result, best_return, run.best, policy_payload)
        return result

    def broken_env(problem: str) -> HelmsmanError:
        checkpoint(None)  # the last good state; the broken envs are not kept
        return broken_env_error(problem, cfg.env, run)

    def due(what: str, every: int) -> bool:
        return step // every > marks[what] // every

    end = cfg.steps if stop_at is None else min(cfg.steps, stop_at)
    progress = Progress(cfg.steps, step, cfg.progress, f"{label} {cfg.env}")
    interrupted = False
    t_start, step_start = time.perf_counter(), step
    action_dtype = vec.single_action_space.dtype
    try:
        with StopOnSigint() as sigint:
            while step < end:
                if sigint.requested:
                    interrupted = True
                    break
                # COLLECT one step of every env
                with torch.no_grad():
                    dist = actor.dist(obs)
                    sample, log_prob = actor.sample(dist)
                    value = agent.value(obs)
                    env_action = actor.to_env(sample).cpu().numpy().astype(action_dtype)
                raw_next, reward, terminated, truncated, infos = vec.step(env_action)
                for i in range(N):
                    problem = check_finite(step + i + 1, raw_next[i], float(reward[i]))
                    if problem is not None:
                        raise broken_env(problem)
                done = np.logical_or(terminated, truncated)
                next_obs = observe(raw_next)
                final_value = torch.zeros(N, device=device)
                if done.any():
                    # SAME_STEP autoreset: raw_next[i] already starts the next episode; the true
                    # final observation (for the truncation bootstrap) is in infos["final_obs"].
                    ended = np.flatnonzero(infos["_final_obs"])
                    final_raw = np.stack([infos["final_obs"][i] for i in ended])
                    for i, row in zip(ended, final_raw, strict=True):
                        problem = check_finite(step + i + 1, row, 0.0)
                        if problem is not None:
                            raise broken_env(problem)
                    with torch.no_grad():
                        final_value[torch.as_tensor(ended, device=device)] = agent.value(observe(final_raw, False))
                buffer.add(obs, sample, log_prob, torch.as_tensor(scaler.scale(reward, done)), value,
                           torch.as_tensor(terminated), torch.as_tensor(truncated), final_value)
                step += N
                ep_return += reward
                ep_length += 1
                for i in np.flatnonzero(done):
                    episodes += 1
                    recent_return = float(ep_return[i])
                    logger.log(step, {"rollout/ep_return": ep_return[i], "rollout/ep_length": ep_length[i]})
                    ep_return[i], ep_length[i] = 0.0, 0
                obs = next_obs
                if not (buffer.full or step >= cfg.steps):
                    continue

                # ADVANTAGE
                rows = buffer.rows()
                with torch.no_grad():
                    following = torch.cat([rows["value"][1:], agent.value(obs).unsqueeze(0)])  # V(s_{t+1}) in-episode
                    ended_rows = torch.maximum(rows["terminated"], rows["truncated"]).bool()
                    next_values = torch.where(ended_rows, rows["final_value"], following)
                    advantages, returns = algo.targets(rows, next_values, cfg)
                    flat = RolloutBatch(
                        rows["obs"].reshape(-1, obs_dim), rows["sample"].reshape(-1, action_dim),
                        rows["log_prob"].reshape(-1), rows["value"].reshape(-1),
                        advantages.reshape(-1), returns.reshape(-1),
                    )

                # UPDATE
                rollout_start = step - buffer.pos * N
                info = algo.update(agent, opt, flat, cfg, 1.0 - rollout_start / cfg.steps)
                info["train/explained_variance"] = explained_variance(flat.value, flat.returns)
                acc.add(info)
                buffer.reset()
                if not all(torch.isfinite(p).all() for p in agent.parameters()):
                    raise HelmsmanError(
                        f"{label}'s parameters became NaN or inf at env step {step} on {cfg.env}; the last "
                        f"checkpoint ({run.last}) is intact: lower the learning rate, then train again."
                    )

                # LOG, EVALUATE, CHECKPOINT
                if due("log", cfg.log_every) or step >= cfg.steps:
                    marks["log"] = step
                    sps = (step - step_start) / max(time.perf_counter() - t_start, 1e-9)
                    logger.log(step, {**acc.means(), "time/sps": sps})
                    progress.update(step, sps, recent_return)
                if due("eval", cfg.eval_every) or step >= cfg.steps:
                    last_eval = evaluate_now()
                if due("checkpoint", cfg.checkpoint_every) and step < end:
                    checkpoint(snapshot_vec_env(vec))
            checkpoint(snapshot_vec_env(vec))
    finally:
        progress.close()
        logger.close()
        vec.close()
    return TrainResult(run.path, actor.eval(), step, interrupted or step < cfg.steps, last_eval)


# -- loading --------------------------------------------------------------------------------------
def policy_from_checkpoint(ckpt: dict, cls: type, algo: str, source: str | Path = "checkpoint") -> GaussianActor:
    """The actor stored in a loaded checkpoint (best or last), with its observation statistics, in eval mode."""
    if ckpt.get("algo") != algo:
        raise HelmsmanError(f"{str(source)!r} is a {ckpt.get('algo')!r} checkpoint, not a {algo.upper()} one.")
    cfg = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in ckpt["config"].items()})
    env = make_env(cfg.env)
    _, _, low, high = check_box_env(env, algo)
    env.close()
    actor = make_actor(ckpt["obs_dim"], ckpt["action_dim"], low, high, cfg)
    try:
        actor.load_state_dict(ckpt["actor"])
    except RuntimeError as exc:
        raise HelmsmanError(f"checkpoint {str(source)!r} does not fit a {algo.upper()} policy for {cfg.env}: {exc}") from None
    return actor.eval()
