"""The off-policy loop shared by SAC, TD3/DDPG and DQN-grid: act, store, sample, update.

Each algorithm module keeps its config (a subclass of :class:`OffPolicyConfig`), agent, losses
and ``update()``, and hands them to :func:`train` as an :class:`OffPolicyAlgorithm`. Everything
else is here, once:

- One env, one transition per step into a :class:`~helmsman.buffers.ReplayBuffer` that keeps
  ``terminated`` and ``truncated`` apart (truncation bootstraps, termination does not).
- Actions are stored on the normalized space ``[-1, 1]^A``; the env gets ``c + s * a``.
- ``learning_starts`` steps of the algorithm's random actions, then ``utd_ratio`` updates per step.
- The run folder, metrics, progress bar, deterministic evaluation (smoothness metrics included),
  best/last checkpoints, Ctrl-C, NaN checks and exact resume: the env (MuJoCo state included) is
  snapshotted mid-episode, so a resumed run equals an uninterrupted one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from helmsman.buffers import Batch, ReplayBuffer
from helmsman.envs import (
    check_box_env,
    check_finite,
    evaluate_policy,
    make_env,
    restore_env,
    snapshot_env,
)
from helmsman.errors import HelmsmanError
from helmsman.nets import make_adam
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
    write_config,
)


@dataclass(frozen=True)
class OffPolicyConfig(RunSettings):
    """Settings every off-policy algorithm shares (each algorithm's config adds its own)."""

    learning_starts: int = 5_000
    """Env steps of random actions before the first update."""
    batch_size: int = 256
    """Transitions per gradient update."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak step of the target networks towards the online ones (1 = hard copy)."""
    utd_ratio: int = 1
    """Gradient updates per environment step (update-to-data ratio)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the networks."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions."""


@dataclass(frozen=True)
class MaxEntropyConfig(OffPolicyConfig):
    """The fields SAC, CrossQ and TQC share: a squashed-Gaussian actor, a critic ensemble and a
    learned (or fixed) entropy temperature. An algorithm redeclares a field to change its default."""

    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics."""
    alpha_lr: float = 3e-4
    """Adam learning rate of log alpha."""
    n_critics: int = 2
    """Critics in the ensemble; the target takes their minimum."""
    alpha: float | None = None
    """A fixed entropy temperature; leave unset to learn it."""
    init_alpha: float = 1.0
    """Initial temperature when it is learned."""
    target_entropy: float | None = None
    """Entropy target of the learned temperature (default: -dim(A))."""


def offpolicy_checks(cfg: OffPolicyConfig) -> list[tuple[bool, str]]:
    """The validity checks of the shared fields (an algorithm adds its own)."""
    return run_checks(cfg) + [
        (cfg.batch_size >= 1, "batch_size must be at least 1"),
        (cfg.utd_ratio >= 1, "utd_ratio must be at least 1"),
        (cfg.buffer_size >= 1, "buffer_size must be at least 1"),
        (cfg.learning_starts >= 0, "learning_starts must be 0 or more"),
        (0.0 < cfg.tau <= 1.0, "tau must lie in (0, 1]"),
        (0.0 <= cfg.gamma <= 1.0, "gamma must lie in [0, 1]"),
        (len(cfg.hidden) >= 1 and min(cfg.hidden) >= 1, "hidden needs at least one positive width"),
    ]


def preset_for(env_id: str) -> str | None:
    """The preset an env id gets by default: ``pendulum`` for Pendulum, ``mujoco`` for MuJoCo envs."""
    if env_id.startswith("Pendulum"):
        return "pendulum"
    try:
        import gymnasium as gym

        entry = str(gym.spec(env_id).entry_point)
    except Exception:
        return None
    return "mujoco" if "mujoco" in entry else None


class Optimizers(dict):
    """Named optimizers checkpointed together; ``None`` values are left out (a fixed alpha, say)."""

    def __init__(self, **optimizers: torch.optim.Optimizer | None) -> None:
        super().__init__({k: v for k, v in optimizers.items() if v is not None})

    def state_dict(self) -> dict:
        return {k: v.state_dict() for k, v in self.items()}

    def load_state_dict(self, state: dict) -> None:
        for k, v in self.items():
            v.load_state_dict(state[k])


def polyak_(target: nn.Module, online: nn.Module, tau: float) -> None:
    """``theta_targ <- theta_targ + tau * (theta - theta_targ)`` for every parameter, in place."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


def optimizer_step(opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """``zero_grad``, ``backward``, ``step``: one gradient step of ``opt`` on ``loss``."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


# -- the maximum-entropy family (SAC, CrossQ, TQC): one actor loss, one temperature step ---------------
def max_entropy_actor_loss(
    actor: nn.Module, obs: torch.Tensor, alpha: torch.Tensor, q_value: Callable[[torch.Tensor], torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """``E[alpha log pi(a|s) - Q(s, a)]`` with ``a`` reparameterized from the squashed-Gaussian
    ``actor``; returns the loss, the detached ``log pi: [B]`` and the actor's metrics.

    ``q_value(action: [B, A]) -> [B]`` is the algorithm's estimate at ``obs`` (the ensemble's
    minimum for SAC and CrossQ, the mean of every quantile for TQC); it must read the critics'
    parameters detached, so the actor loss leaves no gradient on them.
    """
    dist = actor.dist(obs)
    u, action, log_prob = dist.rsample_latent()  # log pi of the very u drawn: no atanh
    loss = (alpha * log_prob - q_value(action)).mean()
    with torch.no_grad():
        info = {
            "train/actor_loss": loss.detach(),
            "train/entropy": -log_prob.mean(),
            "train/log_std_mean": dist.base.log_std.mean(),
            "train/u_abs_mean": u.abs().mean(),
            # share of action components within 1% of the range from a bound ([-1, 1] units)
            "train/saturation": (action.abs() > 0.98).float().mean(),
        }
    return loss, log_prob.detach(), info


def max_entropy_checks(cfg: MaxEntropyConfig) -> list[tuple[bool, str]]:
    """The validity checks of the fields SAC, CrossQ and TQC share (learning rates, critics,
    temperature), on top of :func:`offpolicy_checks`."""
    return offpolicy_checks(cfg) + [
        (min(cfg.actor_lr, cfg.critic_lr, cfg.alpha_lr) > 0, "learning rates must be positive"),
        (cfg.n_critics >= 1, "n_critics must be at least 1"),
        (cfg.alpha is None or cfg.alpha > 0, "a fixed alpha must be positive"),
        (cfg.init_alpha > 0, "init_alpha must be positive"),
    ]


def max_entropy_optimizers(agent: nn.Module, cfg: MaxEntropyConfig, betas: tuple[float, float] = (0.9, 0.999)) -> Optimizers:
    """Adam for ``agent.actor``, ``agent.critic`` and (when alpha is learned) ``agent.log_alpha``,
    at ``cfg.actor_lr``, ``cfg.critic_lr`` and ``cfg.alpha_lr``."""
    return Optimizers(
        actor=make_adam(agent.actor.parameters(), cfg.actor_lr, betas=betas),
        critic=make_adam(agent.critic.parameters(), cfg.critic_lr, betas=betas),
        alpha=make_adam([agent.log_alpha], cfg.alpha_lr, betas=betas) if cfg.alpha is None else None,
    )


def target_entropy_for(cfg: MaxEntropyConfig, action_dim: int) -> float:
    """``cfg.target_entropy``, or ``-dim(A)`` (on the normalized action space) when unset."""
    return -float(action_dim) if cfg.target_entropy is None else cfg.target_entropy


def squashed_sample(actor: nn.Module, obs: torch.Tensor) -> torch.Tensor:
    """One exploratory action ``[A]`` on ``[-1, 1]`` from a squashed-Gaussian actor at ``obs: [1, obs_dim]``
    (no log-prob: acting needs none)."""
    dist = actor.dist(obs)
    return dist.squash(dist.base.sample())[0]


def alpha_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """Temperature loss on log alpha: raises alpha while entropy is below target."""
    return -(log_alpha * (log_prob + target_entropy)).mean()


def temperature_step(log_alpha: torch.Tensor, opt: Optimizers, log_prob: torch.Tensor, target_entropy: float,
                     info: dict[str, torch.Tensor]) -> None:
    """Step a learned temperature (``opt["alpha"]``, absent when alpha is fixed) and log its loss."""
    if "alpha" in opt:
        loss = alpha_loss(log_alpha, log_prob, target_entropy)
        optimizer_step(opt["alpha"], loss)
        info["train/alpha_loss"] = loss.detach()


@dataclass
class OffPolicyAlgorithm:
    """What an algorithm hands the shared loop; built by the algorithm from its config.

    ``agent`` holds every network (its ``state_dict`` is checkpointed); ``policy`` is the module
    evaluated, saved as the run's policy and returned (it offers ``act`` and
    ``deterministic_action``). ``explore(obs [1, obs_dim], step) -> [A]`` and
    ``random_action() -> [A]`` give actions on ``[-1, 1]``; ``update(batch, index)`` takes one
    gradient step (``index`` counts updates from 0, for delayed updates) and returns its metrics
    as 0-d tensors.
    """

    name: str
    agent: nn.Module
    policy: nn.Module
    optimizers: Optimizers
    explore: Callable[[torch.Tensor, int], torch.Tensor]
    update: Callable[[Batch, int], dict[str, torch.Tensor]]
    random_action: Callable[[], torch.Tensor] | None = None


Builder = Callable[[Any, int, int, np.ndarray, np.ndarray, torch.device], OffPolicyAlgorithm]


def train(cfg: OffPolicyConfig, name: str, build: Builder, resume: bool = False,
          stop_at: int | None = None) -> TrainResult:
    """Train as ``cfg`` says with the algorithm ``build(cfg, obs_dim, action_dim, low, high,
    device)`` returns, writing the run folder; ``resume`` continues from ``last.pt``.

    ``stop_at`` ends the session after that many env steps, as a Ctrl-C would (a checkpoint is
    written): it lets tests and schedulers split one run into several sessions.
    """
    with torch_threads(cfg.threads):
        return _train(cfg, name, build, resume, stop_at)


def _train(cfg: OffPolicyConfig, name: str, build: Builder, resume: bool, stop_at: int | None) -> TrainResult:
    label = name.upper()
    cfg = replace(cfg, run_dir=default_run_dir(cfg, name))
    device = resolve_device(cfg.device)
    run = RunDir(cfg.run_dir)
    if not resume:
        refuse_overwrite(run)
    env = make_env(cfg.env)
    obs_dim, action_dim, low, high = check_box_env(env, name)
    eval_env = make_env(cfg.env)

    torch.manual_seed(cfg.seed)
    algo = build(cfg, obs_dim, action_dim, low, high, device)
    agent, policy, opt = algo.agent, algo.policy, algo.optimizers
    random_action = algo.random_action or (lambda: torch.rand(action_dim) * 2.0 - 1.0)
    buffer = ReplayBuffer(cfg.buffer_size, obs_dim, action_dim, device)
    acc = Accumulator()
    step, episodes, best_return = 0, 0, -math.inf
    ep_return, ep_length, recent_return = 0.0, 0, None
    last_eval: dict[str, Any] | None = None

    if resume:
        ckpt = load_checkpoint(run.last, algo=name, env_id=cfg.env)
        agent.load_state_dict(ckpt["agent"])
        opt.load_state_dict(ckpt["optimizers"])
        buffer.load_state_dict(ckpt["buffer"])
        acc.load_state_dict(ckpt["accumulator"], device)
        set_rng_state(ckpt["rng"])
        write_config(run, name, cfg)  # a resume may have extended the run's steps
        loop = ckpt["loop"]
        step, episodes, best_return = loop["step"], loop["episodes"], loop["best_return"]
        ep_return, ep_length, recent_return = loop["ep_return"], loop["ep_length"], loop["recent_return"]
        if ckpt["env"] is not None:
            env = restore_env(ckpt["env"])
            obs = loop["obs"].numpy()
        else:  # the env could not be snapshotted: start a fresh episode (not bit-exact)
            obs, _ = env.reset(seed=cfg.seed + step)
            ep_return, ep_length = 0.0, 0
    else:
        run.create()
        write_config(run, name, cfg)
        obs, _ = env.reset(seed=cfg.seed)
    logger = MetricsLogger(run, resume_from_step=step if resume else None, tensorboard=cfg.tensorboard)

    def policy_payload() -> dict[str, Any]:
        return {"algo": name, "env_id": cfg.env, "config": asdict(cfg), "obs_dim": obs_dim,
                "action_dim": action_dim, "actor": policy.state_dict()}

    def checkpoint(env_blob: bytes | None, obs_now: np.ndarray) -> None:
        save_checkpoint(run.last, {
            **policy_payload(), "agent": agent.state_dict(),
            "optimizers": opt.state_dict(), "buffer": buffer.state_dict(),
            "accumulator": acc.state_dict(), "rng": rng_state(), "env": env_blob,
            "loop": {
                "step": step, "episodes": episodes, "best_return": best_return,
                "ep_return": ep_return, "ep_length": ep_length, "recent_return": recent_return,
                "obs": torch.as_tensor(np.asarray(obs_now)),
            },
        })

    def evaluate_now() -> dict[str, Any]:
        nonlocal best_return
        policy.eval()
        result = evaluate_policy(policy, eval_env, cfg.eval_episodes, cfg.seed + EVAL_SEED_OFFSET)
        policy.train()
        best_return = record_evaluation(logger, step, result, best_return, run.best, policy_payload)
        return result

    end = cfg.steps if stop_at is None else min(cfg.steps, stop_at)
    loc, scale = (high + low) / 2.0, (high - low) / 2.0
    progress = Progress(cfg.steps, step, cfg.progress, f"{label} {cfg.env}")
    interrupted = False
    t_start, step_start = time.perf_counter(), step
    try:
        with StopOnSigint() as sigint:
            while step < end:
                if sigint.requested:
                    interrupted = True
                    break
                # COLLECT
                if step < cfg.learning_starts:
                    action_unit = random_action()
                else:
                    with torch.no_grad():
                        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device).unsqueeze(0)
                        action_unit = algo.explore(obs_t, step).cpu()
                env_action = (loc + scale * action_unit.numpy().astype(np.float64)).astype(env.action_space.dtype)
                next_obs, reward, terminated, truncated, _ = env.step(env_action)
                problem = check_finite(step + 1, next_obs, float(reward))
                if problem is not None:
                    checkpoint(None, obs)  # the last good state; the broken env is not kept
                    raise broken_env_error(problem, cfg.env, run)
                buffer.add(obs, action_unit, reward, next_obs, terminated, truncated)
                step += 1
                ep_return += float(reward)
                ep_length += 1
                if terminated or truncated:
                    episodes += 1
                    recent_return = ep_return
                    logger.log(step, {"rollout/ep_return": ep_return, "rollout/ep_length": ep_length})
                    ep_return, ep_length = 0.0, 0
                    obs, _ = env.reset()
                else:
                    obs = next_obs

                # UPDATE
                if step >= cfg.learning_starts:
                    first = (step - max(cfg.learning_starts, 1)) * cfg.utd_ratio
                    for j in range(cfg.utd_ratio):
                        acc.add(algo.update(buffer.sample(cfg.batch_size), first + j))

                # LOG, EVALUATE, CHECKPOINT
                if step % cfg.log_every == 0:
                    sps = (step - step_start) / max(time.perf_counter() - t_start, 1e-9)
                    logger.log(step, {**acc.means(), "time/sps": sps})
                    progress.update(step, sps, recent_return)
                    if not all(torch.isfinite(p).all() for p in agent.parameters()):
                        raise HelmsmanError(
                            f"{label}'s parameters became NaN or inf by env step {step} on {cfg.env}; the "
                            f"last checkpoint ({run.last}) is intact: lower the learning rates, then train again."
                        )
                if step % cfg.eval_every == 0 or step == cfg.steps:
                    last_eval = evaluate_now()
                if step % cfg.checkpoint_every == 0 or step == end:
                    checkpoint(snapshot_env(env), obs)
            if interrupted:
                checkpoint(snapshot_env(env), obs)
    finally:
        progress.close()
        logger.close()
        eval_env.close()
    return TrainResult(run.path, policy.eval(), step, interrupted or step < cfg.steps, last_eval)


def policy_from_checkpoint(ckpt: dict, source: str | Path, names: tuple[str, ...], cls: type,
                           make_policy: Callable[[int, int, np.ndarray, np.ndarray, Any], nn.Module]) -> nn.Module:
    """The policy stored in a loaded checkpoint (best or last) of one of ``names``, in eval mode.

    ``make_policy(obs_dim, action_dim, low, high, cfg)`` builds the empty module it loads into.
    """
    algo = ckpt.get("algo")
    if algo not in names:
        raise HelmsmanError(f"{str(source)!r} is a {algo!r} checkpoint, not a {names[0].upper()} one.")
    cfg = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in ckpt["config"].items()})
    env = make_env(cfg.env)
    _, _, low, high = check_box_env(env, algo)
    env.close()
    policy = make_policy(ckpt["obs_dim"], ckpt["action_dim"], low, high, cfg)
    try:
        policy.load_state_dict(ckpt["actor"])
    except RuntimeError as exc:
        raise HelmsmanError(f"checkpoint {str(source)!r} does not fit a {algo.upper()} policy for {cfg.env}: {exc}") from None
    return policy.eval()
