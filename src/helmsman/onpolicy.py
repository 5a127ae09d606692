"""The on-policy loop of REINFORCE, PPO and TRPO: collect ``[T, N]``, estimate, update.

``N`` parallel envs through Gymnasium's vector API in ``SAME_STEP`` autoreset mode
(:func:`helmsman.envs.make_vec_env`): the true final observation of an episode is read from
``infos["final_obs"]``, so a truncation bootstraps from ``V(final obs)`` and a termination from
nothing. The policy samples on ``[-1, 1]``; the env gets the sample clipped (or squashed, or for
the Beta policy mapped from ``[0, 1]``) and mapped onto its bounds, the buffer keeps the sample itself. The run's lifecycle is
:class:`~helmsman.lifecycle.Session`'s; with a sync vector env on CPU a resumed run equals an
uninterrupted one (an async one cannot be snapshotted and starts fresh episodes).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from torch import nn

from helmsman.buffers import RolloutBuffer
from helmsman.config import RunSettings
from helmsman.envs import EnvRef, check_finite, make_vec_env, restore_vec_env, snapshot_vec_env
from helmsman.lifecycle import Session, TrainResult
from helmsman.nets import (
    BetaActor,
    GaussianActor,
    OnPolicyActor,
    mlp,
    orthogonal_init,
)
from helmsman.noise import gsde_warnings
from helmsman.normalize import RewardScaler
from helmsman.optim import optimizer_step
from helmsman.returns import gae


@dataclass(frozen=True)
class OnPolicyConfig(RunSettings):
    """Settings every on-policy algorithm shares (each algorithm's config adds its own)."""

    env: str = "InvertedPendulum-v5"
    """Gymnasium environment id with a finite Box action space; package.module:EnvId imports the module that registers it."""
    log_every: int = 2_048
    """Env steps between rows of training metrics (written at rollout ends)."""
    n_steps: int = 2048
    """Steps per env per rollout: a rollout holds n_steps * num_envs transitions."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda (1 = Monte-Carlo returns with bootstrap, 0 = one-step TD)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths (tanh) of the policy and of the value network."""
    dist: Literal["gaussian", "beta"] = "gaussian"
    """Policy distribution: 'gaussian' (clipped to the bounds, or tanh-squashed with --squash) or 'beta' (Chou et al. 2017: a Beta on the bounds, alpha, beta = 1 + softplus(network) so unimodal; no clipping; deterministic action = its mean)."""
    squash: bool = False
    """Tanh-squashed Gaussian policy (stores the pre-tanh sample) instead of a clipped Gaussian (Gaussian only)."""
    state_dependent_std: bool = False
    """Log-std from a network head instead of a state-independent parameter (Gaussian only; the Beta's concentrations are always state-dependent)."""
    init_log_std: float = 0.0
    """Initial log-std of the policy, on the normalized action scale [-1, 1] (Gaussian only; the Beta starts at alpha = beta = 1 + log 2, std 0.48). With gsde, the log-std of the action for features of unit root-mean-square: each of the noise matrix's H stds starts at exp(init_log_std) / sqrt(H)."""
    gsde: bool = False
    """Generalized state-dependent exploration (Raffin et al. 2022; Gaussian only): noise z(s) @ theta with the trunk's features z and a noise matrix theta held for gsde_sample_freq steps."""
    gsde_sample_freq: int = 4
    """gSDE: env steps between fresh noise matrices (-1: one per rollout, SB3's default for PPO). 4 as in the RL Zoo's gSDE recipes: with one matrix per rollout PPO + gSDE ended 73% below plain PPO on Reacher-v5, with 4 within 2% (benchmarks/RESULTS.md)."""
    norm_obs: bool = False
    """Running observation normalization (saved in checkpoints, applied by the loaded policy)."""
    norm_reward: bool = False
    """Scale rewards by the running std of the discounted return (learner only; logs stay raw)."""

    def warnings(self) -> list[str]:
        return super().warnings() + gsde_warnings(self)

    def checks(self) -> list[tuple[bool, str]]:
        gaussian_only = [name for name, given in (("squash", self.squash), ("state_dependent_std", self.state_dependent_std),
                                                  ("init_log_std", self.init_log_std != 0.0), ("gsde", self.gsde)) if given]
        return super().checks() + [
            (not (self.gsde and self.state_dependent_std),
             "gsde makes the std state-dependent through the features already; drop state_dependent_std"),
            (self.gsde_sample_freq == -1 or self.gsde_sample_freq >= 1, "gsde_sample_freq must be -1 or at least 1"),
            (self.n_steps >= 1, "n_steps must be at least 1"),
            (0.0 <= self.gamma <= 1.0, "gamma must lie in [0, 1]"),
            (0.0 <= self.gae_lambda <= 1.0, "gae_lambda must lie in [0, 1]"),
            (len(self.hidden) >= 1 and min(self.hidden) >= 1, "hidden needs at least one positive width"),
            (self.dist == "gaussian" or not gaussian_only,
             f"{' and '.join(gaussian_only)} shape{'s' if len(gaussian_only) == 1 else ''} the Gaussian policy only, and "
             "dist='beta' is bounded already with its concentrations from the network; leave "
             f"{'it' if len(gaussian_only) == 1 else 'them'} unset or use dist='gaussian'"),
        ]


# -- the agent ------------------------------------------------------------------------------------
class ActorCritic(nn.Module):
    """The policy (:class:`GaussianActor` or :class:`BetaActor`, holding the observation statistics) and a separate
    value network ``V(obs: [B, obs_dim]) -> [B]`` on normalized observations."""

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray, cfg: OnPolicyConfig) -> None:
        super().__init__()
        self.actor = make_actor(obs_dim, action_dim, low, high, cfg)
        self.critic = orthogonal_init(mlp(obs_dim, cfg.hidden, 1, nn.Tanh), last_gain=1.0)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)


def make_actor(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray, cfg: OnPolicyConfig) -> OnPolicyActor:
    """The policy ``cfg.dist`` names, on ``[-1, 1]^A`` (also what a checkpoint's weights load into)."""
    if cfg.dist == "beta":
        return BetaActor(obs_dim, action_dim, low, high, cfg.hidden, cfg.norm_obs)
    return GaussianActor(obs_dim, action_dim, low, high, cfg.hidden, cfg.squash, cfg.state_dependent_std,
                         cfg.init_log_std, cfg.norm_obs, cfg.gsde)


class RolloutBatch(NamedTuple):
    """A flattened rollout (or a minibatch of it); ``B`` = transitions."""

    obs: torch.Tensor  # [B, obs_dim], normalized as the policy saw it
    sample: torch.Tensor  # [B, A], unclipped Gaussian sample, pre-tanh u, or the Beta's x in (0, 1)
    log_prob: torch.Tensor  # [B], log pi_old(sample | obs)
    value: torch.Tensor  # [B], V_old(obs)
    advantage: torch.Tensor  # [B]
    returns: torch.Tensor  # [B], value targets
    next_obs: torch.Tensor | None = None  # [B, obs_dim], the next obs (true final at an episode's end), normalized as obs

    def index(self, idx: torch.Tensor) -> RolloutBatch:
        return RolloutBatch(*(None if x is None else x[idx] for x in self))

    def minibatches(self, size: int) -> list[RolloutBatch]:
        """A random partition into minibatches of ``size`` (the last may be smaller)."""
        perm = torch.randperm(self.obs.shape[0], device=self.obs.device)
        return [self.index(perm[i : i + size]) for i in range(0, len(perm), size)]


def explained_variance(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``1 - Var[target - prediction] / Var[target]`` (1: perfect, 0: no better than a constant)."""
    var = target.var(unbiased=False)
    return torch.where(var > 0, 1.0 - (target - prediction).var(unbiased=False) / var, torch.zeros_like(var))


def policy_metrics(actor: OnPolicyActor, dist: Any) -> dict[str, torch.Tensor]:
    """``train/entropy`` (analytic: of the Gaussian under the policy, or of the Beta's action) and
    ``train/log_std_mean`` (the Gaussian's log-std; the log of the Beta action's standard deviation)."""
    base = actor.base_dist(dist)
    return {"train/entropy": base.entropy().mean().detach(), "train/log_std_mean": base.log_std.mean().detach()}


Targets = Callable[[dict[str, torch.Tensor], torch.Tensor, OnPolicyConfig], tuple[torch.Tensor, torch.Tensor]]


def gae_targets(rows: dict[str, torch.Tensor], next_values: torch.Tensor, cfg: OnPolicyConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """``(advantages, returns)`` ``[T, N]`` by :func:`helmsman.returns.gae`."""
    return gae(rows["reward"], rows["value"], next_values, rows["terminated"], rows["truncated"], cfg.gamma, cfg.gae_lambda)


@dataclass
class OnPolicyAlgorithm:
    """What an algorithm's ``build`` hands the loop: the agent, its optimizers, and
    ``update(agent, optimizers, rollout, cfg, progress_remaining) -> metrics`` (0-d tensors);
    ``targets`` turns a rollout's rows into ``(advantages, returns)``."""

    agent: ActorCritic
    optimizers: Any
    update: Callable[[ActorCritic, Any, RolloutBatch, Any, float], dict[str, torch.Tensor]]
    targets: Targets = gae_targets

    @property
    def policy(self) -> OnPolicyActor:
        return self.agent.actor


def builder(make_optimizers: Callable[[ActorCritic, Any], Any], update: Callable[..., dict[str, torch.Tensor]],
            targets: Targets = gae_targets) -> Callable[..., OnPolicyAlgorithm]:
    """The ``build`` of an on-policy algorithm: an :class:`ActorCritic`, ``make_optimizers(agent, cfg)``."""

    def build(cfg: OnPolicyConfig, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
              device: torch.device) -> OnPolicyAlgorithm:
        agent = ActorCritic(obs_dim, action_dim, low, high, cfg).to(device)
        return OnPolicyAlgorithm(agent, make_optimizers(agent, cfg), update, targets)

    return build


# -- training -------------------------------------------------------------------------------------
def train(cfg: OnPolicyConfig, spec: Any, resume: bool = False, stop_at: int | None = None,
          **session: Any) -> TrainResult:
    """Train ``spec``'s algorithm as ``cfg`` says (see :meth:`AlgorithmSpec.train`); a session that
    stops mid-rollout checkpoints the partly filled rollout."""
    with Session(cfg, spec.name, resume, stop_at, **session) as session:
        cfg, device = session.cfg, session.device
        N, T = cfg.num_envs, cfg.n_steps
        obs_dim, action_dim, low, high = session.open_env()
        algo = spec.build(cfg, obs_dim, action_dim, low, high, device)
        agent, actor = algo.agent, algo.agent.actor
        session.attach(agent, algo.optimizers, actor)
        buffer = RolloutBuffer(T, N, obs_dim, action_dim, device)
        scaler = RewardScaler(N, cfg.gamma, cfg.norm_reward)
        ep_return, ep_length = np.zeros(N), np.zeros(N, dtype=np.int64)

        def observe(raw: np.ndarray, update_stats: bool = True) -> torch.Tensor:
            # the normalized obs is a copy in torch's own (64-byte aligned) memory, never a view of
            # numpy's: MKL's products may differ in the last bit with their operands' alignment,
            # and a resumed session's observation comes from the checkpoint, so a view would make
            # the resume inexact. The statistics see the float32 values the policy does.
            raw32 = np.asarray(raw, dtype=np.float32)
            if update_stats:
                actor.obs_norm.update(raw32)
            return actor.obs_norm.normalized(raw32, device)

        ckpt = session.restore()
        if ckpt is None:
            vec = make_vec_env(EnvRef.of(cfg), N, cfg.vector)
            raw, _ = vec.reset(seed=cfg.seed)
            obs = observe(raw)
        else:
            buffer.load_state_dict(ckpt["buffer"])
            scaler.load_state_dict(ckpt["reward_scaler"])
            loop = ckpt["loop"]
            if ckpt["envs"] is not None and cfg.vector == "sync" and session.env_snapshot:
                vec = restore_vec_env(EnvRef.of(cfg), ckpt["envs"])
                ep_return, ep_length = loop["ep_return"].numpy().copy(), loop["ep_length"].numpy().copy()
                obs = loop["obs"].to(device)
            else:  # not snapshotted (async, an env that does not pickle) or not trusted: fresh episodes
                vec = make_vec_env(EnvRef.of(cfg), N, cfg.vector)
                with torch.no_grad():
                    cut_rollout(buffer, agent.value(loop["obs"].to(device)))
                raw, _ = vec.reset(seed=cfg.seed + session.step)
                obs = observe(raw)
                scaler.ret[:] = 0.0
        session.on_exit(vec.close)
        session.begin()

        theta = ckpt["loop"].get("gsde_theta") if ckpt is not None else None  # gSDE's noise matrices [N, H, A]
        theta = None if theta is None else theta.to(device)

        def snapshot(keep_envs: bool = True) -> tuple[dict, dict]:
            envs = snapshot_vec_env(vec) if keep_envs else None
            return ({"buffer": buffer.state_dict(), "reward_scaler": scaler.state_dict(), "envs": envs},
                    {"ep_return": torch.as_tensor(ep_return), "ep_length": torch.as_tensor(ep_length), "obs": obs.cpu(),
                     "gsde_theta": None if theta is None else theta.cpu()})

        action_dtype = vec.single_action_space.dtype
        while session.running():
            # COLLECT one step of every env
            with torch.no_grad():
                dist = actor.dist(obs)
                if cfg.gsde:
                    fresh = buffer.pos == 0 if cfg.gsde_sample_freq < 0 else (session.step // N) % cfg.gsde_sample_freq == 0
                    if fresh or theta is None:
                        theta = actor.gsde_matrix(N)
                    sample, log_prob = actor.gsde_sample(obs, dist, theta)
                else:
                    sample, log_prob = actor.sample(dist)
                value = agent.value(obs)
                env_action = actor.to_env(sample).cpu().numpy().astype(action_dtype)
            raw_next, reward, terminated, truncated, infos = vec.step(env_action)
            for i in range(N):
                problem = check_finite(session.step + i + 1, raw_next[i], float(reward[i]))
                if problem is not None:  # the last good state; the broken envs are not kept
                    raise session.broken_env(problem, lambda: snapshot(keep_envs=False))
            done = np.logical_or(terminated, truncated)
            next_obs = observe(raw_next)
            final_value = torch.zeros(N, device=device)
            true_next = next_obs  # s_{t+1} of each env's own trajectory
            if done.any():
                # SAME_STEP autoreset: raw_next[i] already starts the next episode; the true
                # final observation (for the truncation bootstrap) is in infos["final_obs"].
                ended = np.flatnonzero(infos["_final_obs"])
                final_raw = np.stack([infos["final_obs"][i] for i in ended])
                for i, row in zip(ended, final_raw, strict=True):
                    problem = check_finite(session.step + i + 1, row, 0.0)
                    if problem is not None:
                        raise session.broken_env(problem, lambda: snapshot(keep_envs=False))
                ended_t, final_obs = torch.as_tensor(ended, device=device), observe(final_raw, False)
                with torch.no_grad():
                    final_value[ended_t] = agent.value(final_obs)
                true_next = next_obs.clone()
                true_next[ended_t] = final_obs
            buffer.add(obs, sample, log_prob, scaler.scale(reward, done), value, terminated, truncated, final_value, true_next)
            session.step += N
            ep_return += reward
            ep_length += 1
            for i in np.flatnonzero(done):
                session.episode_done(ep_return[i], ep_length[i])
                ep_return[i], ep_length[i] = 0.0, 0
            obs = next_obs
            if not (buffer.full or session.step >= cfg.steps):
                session.show()  # the bar moves within a rollout too
                continue

            # ADVANTAGE
            with torch.no_grad():
                flat = rollout_batch(buffer.rows(), agent.value(obs), algo.targets, cfg)

            # UPDATE
            rollout_start = session.step - buffer.pos * N
            info = algo.update(agent, algo.optimizers, flat, cfg, 1.0 - rollout_start / cfg.steps)
            info["train/explained_variance"] = explained_variance(flat.value, flat.returns)
            session.acc.add(info)
            buffer.reset()
            session.periodic(snapshot)
        session.finish(snapshot)
    return session.result()


def cut_rollout(buffer: RolloutBuffer, value: torch.Tensor) -> None:
    """End a partly filled rollout where a resume without env snapshots cuts its episodes: in the
    last stored row, the envs whose episode was still running become truncations that bootstrap
    from ``value: [N]`` (V of the observation they had reached); those that had already ended keep
    their own flags and final value (a time limit's V(true final obs), say)."""
    if not buffer.pos:
        return
    last = buffer.pos - 1
    running = (buffer.terminated[last] + buffer.truncated[last]) == 0
    buffer.final_value[last] = torch.where(running, value, buffer.final_value[last])
    buffer.truncated[last] = torch.where(running, torch.ones_like(buffer.truncated[last]), buffer.truncated[last])


def rollout_batch(rows: dict[str, torch.Tensor], last_value: torch.Tensor, targets: Targets,
                  cfg: OnPolicyConfig) -> RolloutBatch:
    """The flat ``[T * N]`` batch of a rollout's ``[T, N]`` rows with its advantages and returns.

    ``V(s_{t+1})`` is the next row's value inside an episode, ``last_value: [N]`` after the last
    row, and the stored ``final_value`` (``V(true final obs)`` at a truncation, 0 at a
    termination) where an episode ended.
    """
    following = torch.cat([rows["value"][1:], last_value.unsqueeze(0)])
    ended = torch.maximum(rows["terminated"], rows["truncated"]).bool()
    advantages, returns = targets(rows, torch.where(ended, rows["final_value"], following), cfg)
    flat = [rows[k].flatten(0, 1) for k in ("obs", "sample", "log_prob", "value")]
    return RolloutBatch(*flat, advantages.reshape(-1), returns.reshape(-1), rows["next_obs"].flatten(0, 1))


def fit_value(agent: ActorCritic, opt: torch.optim.Optimizer, rollout: RolloutBatch, epochs: int, batch_size: int,
              loss_fn: Callable[[ActorCritic, RolloutBatch], tuple[torch.Tensor, dict[str, torch.Tensor]]]) -> torch.Tensor:
    """``epochs`` passes of minibatch steps of ``opt`` on ``loss_fn``; returns the mean loss."""
    total, n = torch.zeros((), device=rollout.obs.device), 0
    for _ in range(epochs):
        for mb in rollout.minibatches(batch_size):
            loss, _ = loss_fn(agent, mb)
            optimizer_step(opt, loss)
            total, n = total + loss.detach(), n + 1
    return total / n
