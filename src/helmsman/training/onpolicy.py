"""The on-policy loop of REINFORCE, PPO and TRPO: collect ``[T, N]``, estimate, update.

``N`` parallel envs stepped by the :class:`~helmsman.training.collector.Collector` (Gymnasium's
vector API in ``SAME_STEP`` autoreset mode): each row of the rollout keeps the true final
observation of an episode that ended, so a truncation bootstraps from ``V(final obs)`` and a
termination from nothing. The policy samples on ``[-1, 1]``; the env gets the sample clipped (or
squashed, or for the Beta policy mapped from ``[0, 1]``) and mapped onto its bounds, the buffer
keeps the sample itself; observations are normalized as they are collected
(:class:`~helmsman.training.collector.NormalizedObservations`). The run's lifecycle is
:class:`~helmsman.training.lifecycle.Session`'s; with a sync vector env on CPU a resumed run equals
an uninterrupted one (an async one cannot be snapshotted and starts fresh episodes).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple, cast

import numpy as np
import torch
from torch import nn

from helmsman.core.buffers import RolloutBuffer, RolloutRow
from helmsman.core.nets import (
    ON_POLICY_NET,
    VALUE_GAIN,
    BetaActor,
    EncoderFactory,
    GaussianActor,
    GaussianHead,
    NetSpec,
    OnPolicyActor,
)
from helmsman.core.normalize import RewardScaler
from helmsman.core.optim import optimizer_step
from helmsman.core.returns import gae
from helmsman.core.schedules import LearningRates, remaining
from helmsman.training.collector import Collector, NormalizedObservations, Transitions
from helmsman.training.config import ScheduleSettings
from helmsman.training.lifecycle import Session, TrainResult
from helmsman.training.networks import Activation, NetworkSettings, Role, network
from helmsman.training.noise import GsdeMatrices, gsde_warnings
from helmsman.training.pixels import frames_only, pixel_encoder


@dataclass(frozen=True)
class OnPolicyConfig(NetworkSettings, ScheduleSettings):
    """Settings every on-policy algorithm shares (each algorithm's config adds its own)."""

    env: str = "InvertedPendulum-v5"
    """Gymnasium environment id with a finite Box action space; package.module:EnvId imports the
    module that registers it."""
    log_every: int = 2_048
    """Env steps between rows of training metrics (written at rollout ends)."""
    n_steps: int = 2048
    """Steps per env per rollout: a rollout holds n_steps * num_envs transitions."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda (1 = Monte-Carlo returns with bootstrap, 0 = one-step TD)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the policy and of the value network (where --actor-hidden and
    --critic-hidden are not given)."""
    activation: Activation = "tanh"
    """Nonlinearity of the hidden layers: relu, tanh, elu, silu or gelu."""
    dist: Literal["gaussian", "beta"] = "gaussian"
    """Policy distribution: 'gaussian' (clipped to the bounds, or tanh-squashed with --squash) or
    'beta' (Chou et al. 2017: a Beta on the bounds, alpha, beta = 1 + softplus(network) so unimodal;
    no clipping; deterministic action = its mean)."""
    squash: bool = False
    """Tanh-squashed Gaussian policy (stores the pre-tanh sample) instead of a clipped Gaussian
    (Gaussian only)."""
    state_dependent_std: bool = False
    """Log-std from a network head instead of a state-independent parameter (Gaussian only; the
    Beta's concentrations are always state-dependent)."""
    init_log_std: float = 0.0
    """Initial log-std of the policy, on the normalized action scale [-1, 1] (Gaussian only; the
    Beta starts at alpha = beta = 1 + log 2, std 0.48). With gsde, the log-std of the action for
    features of unit root-mean-square: each of the noise matrix's H stds starts at exp(init_log_std)
    / sqrt(H)."""
    gsde: bool = False
    """Generalized state-dependent exploration (Raffin et al. 2022; Gaussian only): noise z(s) @
    theta with the trunk's features z and a noise matrix theta held for gsde_sample_freq steps."""
    gsde_sample_freq: int = 4
    """gSDE: env steps between fresh noise matrices (-1: one per rollout, SB3's default for PPO). 4
    as in the RL Zoo's gSDE recipes, which learnt where one matrix per rollout fell far below plain
    PPO (benchmarks/RESULTS.md, gSDE on Reacher-v5)."""
    norm_obs: bool = False
    """Running observation normalization (saved in checkpoints, applied by the loaded policy)."""
    norm_reward: bool = False
    """Scale rewards by the running std of the discounted return (learner only; logs stay raw)."""

    def warnings(self) -> list[str]:
        return super().warnings() + gsde_warnings(self)

    def checks(self) -> list[tuple[bool, str]]:
        gaussian_only = [
            name
            for name, given in (
                ("squash", self.squash),
                ("state_dependent_std", self.state_dependent_std),
                ("init_log_std", self.init_log_std != 0.0),
                ("gsde", self.gsde),
            )
            if given
        ]
        return super().checks() + [
            (
                not (self.gsde and self.state_dependent_std),
                "gsde makes the std state-dependent through the features already; drop "
                "state_dependent_std",
            ),
            (
                self.gsde_sample_freq == -1 or self.gsde_sample_freq >= 1,
                "gsde_sample_freq must be -1 or at least 1",
            ),
            (self.n_steps >= 1, "n_steps must be at least 1"),
            (0.0 <= self.gamma <= 1.0, "gamma must lie in [0, 1]"),
            (0.0 <= self.gae_lambda <= 1.0, "gae_lambda must lie in [0, 1]"),
            (
                len(self.hidden) >= 1 and min(self.hidden) >= 1,
                "hidden needs at least one positive width",
            ),
            (
                self.dist == "gaussian" or not gaussian_only,
                f"{' and '.join(gaussian_only)} shape{'s' if len(gaussian_only) == 1 else ''} the "
                "Gaussian policy only, and "
                "dist='beta' is bounded already with its concentrations from the network; leave "
                f"{'it' if len(gaussian_only) == 1 else 'them'} unset or use dist='gaussian'",
            ),
        ]


# -- the agent ------------------------------------------------------------------------------------
class ActorCritic(nn.Module):
    """The policy (:class:`GaussianActor` or :class:`BetaActor`, holding the observation
    statistics) and a separate value network ``V(obs: [B, obs_dim]) -> [B]`` on normalized
    observations, both from :func:`network_spec`; ``encoder`` builds each one's observation encoder
    (None: flat observations)."""

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 cfg: OnPolicyConfig, encoder: EncoderFactory | None = None) -> None:
        super().__init__()
        self.actor = make_actor(obs_dim, action_dim, low, high, cfg, encoder)
        encoder = encoder if encoder is not None else pixel_encoder(cfg)  # images: its own CNN
        net = network_spec(cfg, encoder, "critic")
        self.critic = net.init_(net.body(obs_dim, 1), last_gain=VALUE_GAIN)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def policy_dist(self, mb: RolloutBatch) -> Any:
        """The policy at a minibatch's observations (a recurrent agent reads its sequences)."""
        return self.actor.dist(mb.obs)

    def batch_value(self, mb: RolloutBatch) -> torch.Tensor:
        """``V [B]`` at a minibatch's observations."""
        return self.value(mb.obs)


def network_spec(cfg: OnPolicyConfig, encoder: EncoderFactory | None = None,
                 role: Role = "actor") -> NetSpec:
    """The policy's or the value network's spec: orthogonal weights, ``hidden`` tanh layers
    unless the config chooses others (:func:`~helmsman.training.networks.network`)."""
    return network(cfg, role, encoder, ON_POLICY_NET, norm_obs=cfg.norm_obs)


def make_actor(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
               cfg: OnPolicyConfig, encoder: EncoderFactory | None = None) -> OnPolicyActor:
    """The policy ``cfg.dist`` names, on ``[-1, 1]^A`` (also what a checkpoint's weights load
    into). From images the policy and the value network each have their own image encoder,
    trained by their own losses (SB3's ``CnnPolicy`` for PPO with its features extractor not
    shared)."""
    net = network_spec(cfg, encoder if encoder is not None else pixel_encoder(cfg))
    if cfg.dist == "beta":
        return BetaActor(obs_dim, action_dim, low, high, net)
    head = GaussianHead(cfg.squash, cfg.state_dependent_std, cfg.init_log_std, cfg.gsde)
    return GaussianActor(obs_dim, action_dim, low, high, net, head)


class RolloutBatch(NamedTuple):
    """A flattened rollout (or a minibatch of it); ``B`` = transitions."""

    obs: torch.Tensor  # [B, obs_dim], normalized as the policy saw it
    sample: torch.Tensor  # [B, A], unclipped Gaussian sample, pre-tanh u, or the Beta's x in (0, 1)
    log_prob: torch.Tensor  # [B], log pi_old(sample | obs)
    value: torch.Tensor  # [B], V_old(obs)
    advantage: torch.Tensor  # [B]
    returns: torch.Tensor  # [B], value targets
    next_obs: torch.Tensor | None = (
        None  # [B, obs_dim], the next obs (true final at an episode's end), normalized as obs
    )

    def index(self, idx: torch.Tensor) -> RolloutBatch:  # type: ignore[override]
        return RolloutBatch._make(None if x is None else x[idx] for x in self)

    def minibatches(self, size: int) -> list[RolloutBatch]:
        """A random partition into minibatches of ``size`` (the last may be smaller)."""
        perm = torch.randperm(self.obs.shape[0], device=self.obs.device)
        return [self.index(perm[i : i + size]) for i in range(0, len(perm), size)]


def explained_variance(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``1 - Var[target - prediction] / Var[target]`` (1: perfect, 0: no better than a constant)."""
    var = target.var(unbiased=False)
    return torch.where(
        var > 0, 1.0 - (target - prediction).var(unbiased=False) / var, torch.zeros_like(var)
    )


def policy_metrics(actor: OnPolicyActor, dist: Any) -> dict[str, torch.Tensor]:
    """``train/entropy`` (analytic: of the Gaussian under the policy, or of the Beta's action) and
    ``train/log_std_mean`` (the Gaussian's log-std; the log of the Beta action's standard
    deviation)."""
    base = actor.base_dist(dist)
    return {
        "train/entropy": base.entropy().mean().detach(),
        "train/log_std_mean": base.log_std.mean().detach(),
    }


Targets = Callable[
    # the config is the algorithm's own (an OnPolicyConfig subclass)
    [dict[str, torch.Tensor], torch.Tensor, Any], tuple[torch.Tensor, torch.Tensor]
]


def gae_targets(
    rows: dict[str, torch.Tensor], next_values: torch.Tensor, cfg: OnPolicyConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(advantages, returns)`` ``[T, N]`` by :func:`helmsman.core.returns.gae`."""
    return gae(
        rows["reward"],
        rows["value"],
        next_values,
        rows["terminated"],
        rows["truncated"],
        cfg.gamma,
        cfg.gae_lambda,
    )


@dataclass
class OnPolicyAlgorithm:
    """What an algorithm's ``build`` hands the loop: the agent, its optimizers, and
    ``update(agent, optimizers, rollout, cfg, progress_remaining) -> metrics`` (0-d tensors);
    ``targets`` turns a rollout's rows into ``(advantages, returns)``; ``rollout`` makes what the
    loop fills (:meth:`Rollout.of` when None; a recurrent agent's carries its memories' states)."""

    agent: ActorCritic
    optimizers: Any
    update: Callable[[ActorCritic, Any, RolloutBatch, Any, float], dict[str, torch.Tensor]]
    targets: Targets = gae_targets
    rollout: Callable[..., Rollout] | None = None

    @property
    def policy(self) -> OnPolicyActor:
        return self.agent.actor


def builder(
    make_optimizers: Callable[[ActorCritic, Any], Any],
    update: Callable[..., dict[str, torch.Tensor]],
    targets: Targets = gae_targets,
) -> Callable[..., OnPolicyAlgorithm]:
    """The ``build`` of an on-policy algorithm: an :class:`ActorCritic`, ``make_optimizers(agent,
    cfg)``."""

    def build(cfg: OnPolicyConfig, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
              device: torch.device) -> OnPolicyAlgorithm:
        agent = ActorCritic(obs_dim, action_dim, low, high, cfg).to(device)
        return OnPolicyAlgorithm(agent, make_optimizers(agent, cfg), update, targets)

    return build


# -- training -------------------------------------------------------------------------------------
def train(
    cfg: OnPolicyConfig, spec: Any, resume: bool = False, stop_at: int | None = None, **options: Any
) -> TrainResult:
    """Train ``spec``'s algorithm as ``cfg`` says (see :meth:`AlgorithmSpec.train`); a session that
    stops mid-rollout checkpoints the partly filled rollout."""
    with Session(cfg, spec.name, resume, stop_at, **options) as session:
        cfg, device, N = session.cfg, session.device, session.cfg.num_envs
        obs_dim, action_dim, low, high = session.open_env()
        cfg = session.cfg  # with the env's multi-input layout, where it has one
        algo = spec.build(cfg, obs_dim, action_dim, low, high, device)
        agent, actor = algo.agent, algo.agent.actor
        session.attach(agent, algo.optimizers, actor)
        rates = LearningRates(algo.optimizers, cfg.lr_schedule)  # before a resume loads them
        rollout = (algo.rollout or Rollout.of)(agent, cfg, obs_dim, action_dim, device)
        view = NormalizedObservations(actor.obs_norm, device)
        envs = Collector(session, view, state=rollout.state)

        ckpt = session.restore()
        if ckpt is not None:
            rollout.load(ckpt)
        envs.start(ckpt, on_fresh=rollout.cut)
        session.begin()
        buffer, gsde = rollout.buffer, rollout.gsde
        while session.running():
            # COLLECT one step of every env
            with torch.no_grad():
                theta = None if gsde is None else gsde.matrices(N, session.step // N, buffer.pos)
                sample, log_prob, value = rollout.act(envs.obs, theta)
                env_action = actor.to_env(sample).cpu().numpy()
            rollout.add(envs.step(env_action), sample, log_prob, value)
            if not (buffer.full or session.step >= cfg.steps):
                session.show()  # the bar moves within a rollout too
                continue

            # ADVANTAGE
            with torch.no_grad():
                flat = rollout.batch(envs.obs, algo.targets, cfg)
            if session.rollout_hooks:  # the callbacks' on_rollout_end, when one has it
                session.rollout_end(rollout_stats(buffer.rows(), flat))

            # UPDATE
            ahead = remaining(session.step - buffer.pos * N, cfg.steps)  # at the rollout's start
            rates.apply(ahead)
            info = algo.update(agent, algo.optimizers, flat, cfg, ahead)
            info["train/explained_variance"] = explained_variance(flat.value, flat.returns)
            session.acc.add(info)
            buffer.reset()
            session.periodic(envs.snapshot)
        session.finish(envs.snapshot)
    return session.result()


def explore(
    actor: OnPolicyActor, obs: torch.Tensor, theta: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(stored sample, log_prob)`` of the policy at ``obs: [N, obs_dim]`` (normalized): drawn from
    it, or with gSDE's noise matrices ``theta: [N, H, A]`` ``mu(s) + z(s) @ theta``."""
    dist: Any = actor.dist(obs)  # the actor's own kind (mypy cannot pair a union's members)
    if theta is None:
        return actor.sample(dist)
    return cast(GaussianActor, actor).gsde_sample(obs, dist, theta)  # gSDE is Gaussian-only


@dataclass
class Rollout:
    """What the on-policy loop fills from the collector: the rollout ``[T, N]``, the reward scaler
    (``--norm-reward``) and gSDE's noise matrices, with their part of a checkpoint."""

    agent: ActorCritic
    buffer: RolloutBuffer
    scaler: RewardScaler
    gsde: GsdeMatrices | None

    @classmethod
    def of(cls, agent: ActorCritic, cfg: OnPolicyConfig, obs_dim: int, action_dim: int,
           device: torch.device) -> Rollout:
        actor = cast(GaussianActor, agent.actor)  # gSDE is Gaussian-only (config's checks)
        gsde = GsdeMatrices(cfg.gsde_sample_freq, actor.gsde_matrix) if cfg.gsde else None
        frames = torch.uint8 if frames_only(cfg) else torch.float32  # pixels: a quarter the memory
        buffer = RolloutBuffer(cfg.n_steps, cfg.num_envs, obs_dim, action_dim, device, frames)
        return cls(agent, buffer,
                   RewardScaler(cfg.num_envs, cfg.gamma, cfg.norm_reward), gsde)

    def act(self, obs: torch.Tensor, theta: torch.Tensor | None
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(stored sample, log_prob, value)`` ``[N, ...]`` at normalized ``obs`` (no grad):
        :func:`explore`, then ``V(obs)``."""
        sample, log_prob = explore(self.agent.actor, obs, theta)
        return sample, log_prob, self.agent.value(obs)

    def add(
        self, step: Transitions, sample: torch.Tensor, log_prob: torch.Tensor, value: torch.Tensor
    ) -> None:
        """The row of ``step``, taken with ``sample``, ``log_prob`` and ``value`` (``[N, ...]``):
        the rewards scaled, ``V(true final obs)`` where an episode ended (:meth:`final_values`)."""
        reward = self.scaler.scale(step.reward, np.logical_or(step.terminated, step.truncated))
        self.buffer.add(
            RolloutRow(step.obs, sample, log_prob, reward, value, step.terminated, step.truncated,
                       self.final_values(step), step.next_obs)
        )

    def final_values(self, step: Transitions) -> torch.Tensor:
        """:func:`final_values` of the agent at ``step``."""
        return final_values(self.agent, step)

    def batch(self, obs: torch.Tensor, targets: Targets, cfg: OnPolicyConfig) -> Any:
        """The filled rollout for the update, with its advantages and returns
        (:func:`rollout_batch`; ``obs``: where the envs are now, bootstrapped from)."""
        return rollout_batch(self.buffer.rows(), self.agent.value(obs), targets, cfg)

    def state(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """``(checkpoint entries, loop entries)``: the rollout so far, scaler, gSDE's matrices."""
        entries = {"buffer": self.buffer.state_dict(), "reward_scaler": self.scaler.state_dict()}
        return entries, {"gsde_theta": None if self.gsde is None else self.gsde.state()}

    def load(self, ckpt: dict[str, Any]) -> None:
        self.buffer.load_state_dict(ckpt["buffer"])
        self.scaler.load_state_dict(ckpt["reward_scaler"])
        if self.gsde is not None:
            self.gsde.load(ckpt["loop"].get("gsde_theta"), self.buffer.device)

    def cut(self, obs: torch.Tensor) -> None:
        """A resume into fresh episodes (the envs were not snapshotted, or not trusted): the
        rollout's running episodes end where they had reached ``obs: [N, obs_dim]``
        (:func:`cut_rollout`), and the reward scaler's discounted returns start again."""
        with torch.no_grad():
            cut_rollout(self.buffer, self.agent.value(obs))
        self.scaler.ret[:] = 0.0


def final_values(agent: ActorCritic, step: Transitions) -> torch.Tensor:
    """``[N]``: ``V(true final obs)`` where an episode ended at ``step`` (a truncation bootstraps
    from it; :func:`rollout_batch` drops it at a termination), 0 elsewhere."""
    final_value = torch.zeros(len(step.reward), device=step.obs.device)
    if len(step.ended):
        ended = torch.as_tensor(step.ended, device=step.obs.device)
        with torch.no_grad():
            final_value[ended] = agent.value(step.next_obs[ended])
    return final_value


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
    truncated = buffer.truncated[last]
    buffer.truncated[last] = torch.where(running, torch.ones_like(truncated), truncated)


def rollout_batch(
    rows: dict[str, torch.Tensor], last_value: torch.Tensor, targets: Targets, cfg: OnPolicyConfig
) -> RolloutBatch:
    """The flat ``[T * N]`` batch of a rollout's ``[T, N]`` rows with its advantages and returns.

    ``V(s_{t+1})`` is the next row's value inside an episode, ``last_value: [N]`` after the last
    row, and the stored ``final_value`` (``V(true final obs)`` at a truncation, 0 at a
    termination) where an episode ended.
    """
    following = torch.cat([rows["value"][1:], last_value.unsqueeze(0)])
    ended = torch.maximum(rows["terminated"], rows["truncated"]).bool()
    advantages, returns = targets(rows, torch.where(ended, rows["final_value"], following), cfg)
    flat = [rows[k].flatten(0, 1) for k in ("obs", "sample", "log_prob", "value")]
    return RolloutBatch._make(
        [*flat, advantages.reshape(-1), returns.reshape(-1), rows["next_obs"].flatten(0, 1)]
    )


def rollout_stats(rows: dict[str, torch.Tensor], flat: RolloutBatch) -> dict[str, float]:
    """The ``on_rollout_end`` stats of a rollout: its ``[T, N]`` rows and their flat batch."""
    ended = torch.maximum(rows["terminated"], rows["truncated"])
    return {
        "rollout/transitions": float(flat.obs.shape[0]),
        "rollout/episodes": float(ended.sum()),
        "rollout/reward_mean": float(rows["reward"].mean()),
        "rollout/value_mean": float(flat.value.mean()),
        "rollout/advantage_mean": float(flat.advantage.mean()),
        "rollout/return_mean": float(flat.returns.mean()),
    }


ValueLoss = Callable[[ActorCritic, RolloutBatch], tuple[torch.Tensor, dict[str, torch.Tensor]]]
"""``(agent, minibatch) -> (loss, metrics)`` of a value network."""


def fit_value(agent: ActorCritic, opt: torch.optim.Optimizer, rollout: RolloutBatch, epochs: int,
              batch_size: int, loss_fn: ValueLoss) -> torch.Tensor:
    """``epochs`` passes of minibatch steps of ``opt`` on ``loss_fn``; returns the mean loss."""
    total, n = torch.zeros((), device=rollout.obs.device), 0
    for _ in range(epochs):
        for mb in rollout.minibatches(batch_size):
            loss, _ = loss_fn(agent, mb)
            optimizer_step(opt, loss)
            total, n = total + loss.detach(), n + 1
    return total / n
