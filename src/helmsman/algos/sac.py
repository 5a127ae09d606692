"""Soft Actor-Critic with a learned temperature (Haarnoja et al. 2018, arXiv 1812.05905).

The pathwise policy gradient: the actor draws ``u = mu + sigma * eps``, squashes it with tanh
and is trained to maximise ``min_i Q_i(s, a) - alpha log pi(a|s)`` by backpropagating through
the sample (the reparameterization trick). The details that matter:

- Twin critics as one :class:`~helmsman.core.nets.CriticEnsemble` (one batched matmul); the Bellman
  target takes the minimum over the Polyak-averaged target critics (clipped double-Q, Fujimoto
  et al. 2018), and bootstraps through time-limit truncation but not through termination.
- ``log pi`` carries the exact change-of-variables term (:class:`SquashedGaussian`,
  ``jacobian="exact"``), evaluated on the very ``u`` that was drawn.
- The temperature is learned on ``log alpha`` towards a target entropy of ``-dim(A)``
  (measured on the normalized action space ``[-1, 1]``, so it means the same on every env).
- The actor loss reads the critics with detached parameters: it never leaves a gradient on
  them, and the critic step is taken before the actor step, as in the paper's Algorithm 1.
- ``--dist beta`` replaces the squashed Gaussian by a Beta on the bounds (Chou et al. 2017), the
  pathwise gradient then flowing through torch's implicit reparameterization of the Beta draw
  (Figurnov et al. 2018, arXiv 1805.08498); the target entropy keeps its meaning on ``[-1, 1]``.

DroQ (Hiraoka et al. 2021, arXiv 2110.02034) for high update-to-data ratios: ``critic_dropout``
and ``critic_layer_norm`` give every critic ``Linear -> Dropout -> LayerNorm -> ReLU`` layers
(dropout active in the target and the actor loss too), ``policy_delay`` steps the actor once per
that many critic steps; the ``droq`` preset is the paper's recipe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from helmsman.algos import maxent
from helmsman.algos.maxent import (
    MaxEntropyConfig,
    log_alpha_parameter,
)
from helmsman.core.buffers import Batch, continuation
from helmsman.core.distributions import LOG_STD_MAX, LOG_STD_MIN
from helmsman.core.nets import (
    BetaActor,
    CriticEnsemble,
    EncoderFactory,
    SquashedGaussianActor,
    SquashedGaussianHead,
    gsde_rescaled,
)
from helmsman.core.optim import polyak_
from helmsman.core.recurrent import Memory, RecurrentPolicy
from helmsman.core.sequence_replay import Sequence, SequenceBatch
from helmsman.training.networks import network
from helmsman.training.noise import NoiseBank, gsde_warnings
from helmsman.training.offpolicy import OffPolicyAlgorithm, tau_check
from helmsman.training.pixels import (
    actor_and_critic,
    actor_encoder,
    copies,
    encoded_once,
    pixel_encoder,
)
from helmsman.training.recurrent_replay import MemoryCarry, RecurrentReplaySettings
from helmsman.training.registry import AlgorithmSpec
from helmsman.training.update import CriticLoss, QObjective, UpdateDefinition


@dataclass(frozen=True)
class SACConfig(MaxEntropyConfig, RecurrentReplaySettings):
    """Soft Actor-Critic: every field is a flag of ``helmsman train sac`` (the learning rates,
    critics and temperature are :class:`~helmsman.algos.maxent.MaxEntropyConfig`'s)."""

    label = "SAC"
    pixel_networks = True

    tau: float = 0.005
    """Polyak step of the target critics towards the online ones (1 = hard copy)."""
    target_every: int = 1
    """Updates between the target critics' Polyak steps (Stable-Baselines3's
    target_update_interval; DrQ: 2)."""

    dist: Literal["gaussian", "beta"] = "gaussian"
    """Actor distribution: 'gaussian' (tanh-squashed) or 'beta' (Chou et al. 2017: a Beta on the
    bounds, alpha, beta = 1 + softplus(network), trained through the implicit reparameterization
    gradient; deterministic action = its mean; dearer per update than the Gaussian:
    benchmarks/RESULTS.md)."""
    jacobian: Literal["exact", "epsilon"] = "exact"
    """How log(1 - tanh(u)^2) is computed: the stable identity or the seed's +1e-6 (Gaussian
    only)."""
    log_std_clamp: bool = True
    """Clamp the actor's log-std to [-20, 2] (off only to study what the clamp prevents; Gaussian
    only)."""
    critic_layer_norm: bool = False
    """LayerNorm after every hidden linear layer of the critics (DroQ)."""
    critic_dropout: float = 0.0
    """Dropout rate on every hidden layer of the critics, before the LayerNorm (DroQ: 0.01)."""
    policy_delay: int = 1
    """Critic steps per actor and temperature step (DroQ: one actor step per env step)."""
    gsde: bool = False
    """Generalized state-dependent exploration (Raffin et al. 2022): explore with z(s) @ theta, the
    actor's features times a noise matrix held for gsde_sample_freq steps; the policy is the
    Gaussian of that noise (std from a [features, A] parameter)."""
    gsde_sample_freq: int = -1
    """gSDE: env steps between fresh noise matrices (-1: one per episode)."""
    augment_k: int = 1
    """DrQ's K with --augment shift: the Bellman target averaged over K shifted copies of each
    next observation (1: one shift)."""
    augment_m: int = 1
    """DrQ's M with --augment shift: the critic loss averaged over M shifted copies of each
    observation against that one target; the actor reads the first copy (1: one shift)."""

    def warnings(self) -> list[str]:
        return super().warnings() + gsde_warnings(self)

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            tau_check(self.tau),
            (self.target_every >= 1, "target_every must be at least 1"),
            (0.0 <= self.critic_dropout < 1.0, "critic_dropout must lie in [0, 1)"),
            (self.policy_delay >= 1, "policy_delay must be at least 1"),
            (
                self.dist == "gaussian" or (self.jacobian == "exact" and self.log_std_clamp),
                "jacobian and log_std_clamp shape the squashed Gaussian only, and dist='beta' has "
                "no tanh and no "
                "log-std; leave them unset or use dist='gaussian'",
            ),
            (
                not self.gsde or (self.dist == "gaussian" and self.noise == "white"),
                "gsde is the exploration noise of the squashed Gaussian; leave noise white and "
                "dist gaussian",
            ),
            (
                self.gsde_sample_freq == -1 or self.gsde_sample_freq >= 1,
                "gsde_sample_freq must be -1 or at least 1",
            ),
            (
                self.dist == "gaussian" or self.noise == "white",
                "colored exploration noise shapes the Gaussian's eps, and dist='beta' draws no "
                "eps; use noise='white'",
            ),
            (min(self.augment_k, self.augment_m) >= 1,
             "augment_k and augment_m must be at least 1"),
            (
                max(self.augment_k, self.augment_m) == 1 or self.augment == "shift",
                "--augment-k and --augment-m average over shifted copies; add --augment shift",
            ),
            (
                max(self.augment_k, self.augment_m) == 1 or not self.caps,
                "CAPS does not take DrQ's stacked copies yet; drop --caps or --augment-k/-m",
            ),
        ]


# Per-environment presets: only the values the field tunes differently from the defaults.
PRESETS: dict[str, dict[str, Any]] = {
    # Pendulum is short-horizon and cheap: a higher learning rate and early updates pay off
    # (RL Zoo uses lr 1e-3 for SAC here).
    "pendulum": dict(actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, learning_starts=1_000,
                     eval_every=1_000, buffer_size=100_000, checkpoint_every=10_000),
    # MuJoCo locomotion (RL Zoo / CleanRL): the defaults, with a longer random warm-up.
    "mujoco": dict(learning_starts=10_000),
}
# Gymnasium-Robotics' Fetch tasks with HER and normalized observations, as RL Zoo tunes SAC for
# FetchReach (gamma 0.95, lr 1e-3, 1,000 warm-up steps, 64x64 networks, VecNormalize).
PRESETS["fetch"] = dict(her=True, norm_obs=True, gamma=0.95, actor_lr=1e-3, critic_lr=1e-3,
                        alpha_lr=1e-3, learning_starts=1_000, hidden=(64, 64), eval_every=2_000,
                        eval_episodes=20)
# DroQ (Hiraoka et al. 2021): 20 critic steps per env step with dropout-0.01 LayerNorm critics
# and, as in REDQ's loop it keeps, one actor step per env step.
PRESETS["droq"] = dict(utd_ratio=20, policy_delay=20, critic_dropout=0.01, critic_layer_norm=True)
# The Pendulum preset with DroQ's critics on top (a named preset replaces the env's, so both are
# here), at 10 critic steps per env step from 500 env steps on: the recipe that held on 5 of 5
# seeds (benchmarks/RESULTS.md, the Pendulum recipes).
PRESETS["pendulum-droq"] = {
    **PRESETS["pendulum"],
    **PRESETS["droq"],
    "learning_starts": 500,
    "utd_ratio": 10,
    "policy_delay": 10,
}

# DrQ (Kostrikov, Yarats and Fergus 2020, arXiv 2004.13649) from pixels, as its released config
# sets it (github.com/denisyarats/drq, config.yaml): 84x84 frames stacked 3, random shift, 1024-wide
# actor and critics, lr 1e-3, initial temperature 0.1, a batch of 128 (the paper's tables used
# 512; the config notes 128 works as well), the actor stepped every second update, the target
# critics (their encoder too) moved at tau 0.01 every second update, the actor's own projection
# of the shared convolutions (--actor-head own), and 1,000 random agent steps first. The action
# repeat is the PlaNet benchmark's per task (DMC_DRQ).
PRESETS["drq"] = dict(pixels="on", pixels_size=84, frame_stack=3, action_repeat=8,
                      augment="shift", hidden=(1024, 1024), actor_lr=1e-3, critic_lr=1e-3,
                      alpha_lr=1e-3, init_alpha=0.1, batch_size=128, buffer_size=100_000,
                      learning_starts=1_000, tau=0.01, target_every=2, policy_delay=2,
                      eval_episodes=10, actor_head="own")
DMC_DRQ: dict[str, dict[str, Any]] = {
    family: dict(action_repeat=k)
    for family, k in {"cartpole-swingup": 8, "reacher-easy": 4, "cheetah-run": 4,
                      "finger-spin": 2, "ball_in_cup-catch": 4, "walker-walk": 2}.items()
}
"""The ``drq`` preset's action repeat per DeepMind Control task (PlaNet's benchmark, which DrQ's
table at 100k env steps follows)."""

# -- the agent ------------------------------------------------------------------------------------
def make_actor(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray, cfg: SACConfig,
               encoder: EncoderFactory | None = None) -> SquashedGaussianActor | BetaActor:
    """The policy ``cfg.dist`` names over ``hidden`` ReLU layers (what a checkpoint's weights
    load into). A pixel run's actor reads the image encoder's features detached
    (:func:`~helmsman.training.pixels.actor_encoder`)."""
    encoder = encoder if encoder is not None else actor_encoder(cfg)
    net = network(cfg, "actor", encoder, norm_obs=cfg.norm_obs)
    if cfg.dist == "beta":
        return BetaActor(obs_dim, action_dim, low, high, net)
    bounds = (LOG_STD_MIN, LOG_STD_MAX) if cfg.log_std_clamp else (-math.inf, math.inf)
    return SquashedGaussianActor(obs_dim, action_dim, low, high, net,
                                 SquashedGaussianHead(cfg.jacobian, *bounds, gsde=cfg.gsde))


def make_critic(
    obs_dim: int, action_dim: int, cfg: SACConfig, encoder: EncoderFactory | None = None
) -> CriticEnsemble:
    """``n_critics`` Q networks of ``hidden`` widths, DroQ's dropout and LayerNorm where set; a
    pixel run's read DrQ's image encoder (one, shared by the members)."""
    encoder = encoder if encoder is not None else pixel_encoder(cfg)
    net = network(cfg, "critic", encoder, layer_norm=cfg.critic_layer_norm,
                  dropout=cfg.critic_dropout)
    return CriticEnsemble(obs_dim, action_dim, net, cfg.n_critics)


class SACAgent(maxent.TargetCriticAgent):
    """Actor, critic ensemble, its Polyak-averaged target, and log alpha; ``encoder`` builds
    each network's observation encoder (None: flat observations).

    From pixels (DrQ, Kostrikov et al. 2020; SAC-AE, Yarats et al. 2019) the critic's image
    encoder is the actor's too, read detached: only the critic's loss trains it (the actor's
    optimizer does not hold it). The target critic has its own encoder, Polyak-averaged with the
    target's other weights at ``tau`` (one tau for both, as DrQ's released code does; SAC-AE
    moves the encoder at 0.05). A multi-input run (a Dict with image keys, ``--pixels keep-state``)
    shares its one encoder per key the same way (:mod:`helmsman.training.multi_input`)."""

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 cfg: SACConfig, encoder: EncoderFactory | None = None) -> None:
        actor, critic = actor_and_critic(
            lambda enc: make_actor(obs_dim, action_dim, low, high, cfg, enc),
            lambda enc: make_critic(obs_dim, action_dim, cfg, enc), cfg, encoder)
        super().__init__(actor, critic, make_critic(obs_dim, action_dim, cfg, encoder),
                         log_alpha_parameter(cfg))


def gsde_sample(actor: SquashedGaussianActor, obs: torch.Tensor, noise: NoiseBank) -> torch.Tensor:
    """Exploratory actions ``[N, A]`` with gSDE: ``tanh(mu(s) + z(s) @ theta)``, each env's matrix
    held by its :class:`~helmsman.training.noise.GsdeNoise`. The updates sample the policy's
    Gaussian (of variance ``z^2 @ sigma^2``) with fresh ``eps`` per transition: the same
    distribution at every state, with lower-variance gradients than SB3's one matrix shared across a
    batch. Where that Gaussian clamps its std, the noise is rescaled to it
    (:func:`~helmsman.core.nets.gsde_rescaled`): the explored actions are its samples."""
    dist = actor.dist(obs)
    z = actor.trunk(obs)  # [N, H]
    drawn = gsde_rescaled(noise.gsde(z, actor.log_std.exp()), z, actor.log_std, dist.base.log_std)
    return dist.squash(dist.base.mean + drawn)


# -- losses ---------------------------------------------------------------------------------------
def critic_loss(agent: SACAgent, batch: Batch, gamma: float, alpha: torch.Tensor) -> CriticLoss:
    """Soft Bellman error summed over the ensemble, ``1/2 sum_i E[(Q_i - y)^2]``. A batch with
    DrQ's augmented copies (:func:`~helmsman.training.pixels.copies`) averages the soft value over
    its ``K`` next observations and the error over its ``M`` observations."""
    m, k = copies(batch)
    with torch.no_grad():
        next_action, next_log_prob = agent.actor.dist(batch.next_obs).rsample()
        next_q = agent.critic_target(batch.next_obs, next_action).min(0).values  # [K * B]
        soft = next_q - alpha * next_log_prob
        soft = soft if k == 1 else soft.reshape(k, -1).mean(0)  # [B]
        # Truncated transitions bootstrap: only `terminated` zeroes the continuation.
        target = batch.reward + continuation(batch, gamma) * soft
    action = batch.action if m == 1 else batch.action.repeat(m, 1)
    q = agent.critic(batch.obs, action)  # [n, M * B]
    loss = 0.5 * (q - (target if m == 1 else target.repeat(m))).square().mean(1).sum()
    return CriticLoss(loss, q.detach().mean())


def actor_objective(agent: SACAgent, obs: torch.Tensor, alpha: torch.Tensor) -> QObjective:
    """``E[alpha log pi(a|s) - min_i Q_i(s, a)]`` with ``a`` reparameterized."""
    seen, seen_q = encoded_once(agent.actor, agent.critic, obs)  # one pass of a shared encoder
    q_value = lambda action: agent.critic(seen_q, action, detach=True).min(0).values  # noqa: E731
    return maxent.actor_objective(agent.actor, seen, alpha, q_value)


# -- the update -----------------------------------------------------------------------------------
def definition(agent: SACAgent, cfg: SACConfig, target_entropy: float) -> UpdateDefinition:
    """SAC's update: the maximum-entropy one (a critic step, then every ``policy_delay`` updates
    an actor and a temperature step), then the Polyak step of the target critics,
    ``theta_targ <- theta_targ + tau * (theta - theta_targ)``."""
    def actor_step(agent: SACAgent, obs: torch.Tensor, alpha: torch.Tensor) -> QObjective:
        # with DrQ's M augmented copies stacked, the actor reads the first
        first = obs if cfg.augment_m == 1 else obs[:len(obs) // cfg.augment_m]
        return actor_objective(agent, first, alpha)

    return maxent.definition(agent, cfg, target_entropy,
                             lambda batch, alpha: critic_loss(agent, batch, cfg.gamma, alpha),
                             actor_step,
                             lambda: polyak_(agent.critic_target, agent.critic, cfg.tau))


def build(cfg: SACConfig, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
          device: torch.device) -> OffPolicyAlgorithm:
    """The SAC agent, its optimizers and its acting and update steps, for the shared loop."""
    if cfg.recurrent != "none":
        return build_recurrent(cfg, obs_dim, action_dim, low, high, device)
    agent = SACAgent(obs_dim, action_dim, low, high, cfg).to(device)
    sample = (
        maxent.beta_sample
        if cfg.dist == "beta"
        else gsde_sample
        if cfg.gsde
        else maxent.squashed_sample
    )

    def explore(obs: torch.Tensor, step: int, noise: NoiseBank) -> torch.Tensor:
        return sample(agent.actor, obs, noise)

    update = definition(agent, cfg, maxent.target_entropy_for(cfg, action_dim))
    opt = maxent.max_entropy_optimizers(agent, cfg)
    return OffPolicyAlgorithm.from_definition(agent, agent.actor, opt, explore, update, cfg)


# -- recurrent SAC --------------------------------------------------------------------------------
# R2D2's replay (Kapturowski et al. 2019) for SAC: one memory reads the observations, the critics
# and the actor read its features. As a pixel run's encoder, it is the critics' (their loss trains
# it through time) and the actor reads it detached: Ni et al. (2022, arXiv 2110.05038) found an
# RNN that both losses pull on unstable, and gave each its own; one memory trained by the critics
# gives the actor the features that predict return, at one unroll per loss.
class RecurrentCritic(nn.Module):
    """The memory (``--recurrent`` cell over the observations) and the critic ensemble over its
    features; ``forward`` is the ensemble's, at features."""

    def __init__(self, memory: Memory, ensemble: CriticEnsemble) -> None:
        super().__init__()
        self.memory, self.ensemble = memory, ensemble

    def forward(self, features: torch.Tensor, action: torch.Tensor,
                detach: bool = False) -> torch.Tensor:
        return self.ensemble(features, action, detach=detach)

    def states(self, seq: Sequence, burn_in: int) -> torch.Tensor:
        """The memory's state after each step past the burn-in, ``[T - burn_in, B, S]``, from the
        stored state, the burn-in read without a gradient."""
        state = seq.state
        if burn_in:
            with torch.no_grad():
                state = self.memory.trace(seq.obs[:burn_in], state, seq.start[:burn_in])[-1]
        return self.memory.trace(seq.obs[burn_in:], state, seq.start[burn_in:])

    def next_features(self, states: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """The features ``[R, H]`` at each step's true next observation ``[R, obs_dim]``, read from
        the state ``[R, S]`` after that step (the same episode: never zeroed)."""
        return self.memory.features(self.memory.step(next_obs, states)[1])


def make_memory(obs_dim: int, cfg: SACConfig) -> Memory:
    return Memory(cfg.recurrent, obs_dim, cfg.recurrent_hidden)  # type: ignore[arg-type]


def make_recurrent_policy(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                          cfg: SACConfig, memory: Memory | None = None,
                          actor: Any = None) -> RecurrentPolicy:
    """Recurrent SAC's policy for evaluation and export: the memory, then the squashed-Gaussian
    actor over its features (what a saved policy's weights load into)."""
    memory = memory if memory is not None else make_memory(obs_dim, cfg)
    actor = actor if actor is not None else recurrent_actor(action_dim, low, high, cfg)
    return RecurrentPolicy(obs_dim, memory, actor, norm_obs=False)


def recurrent_actor(action_dim: int, low: np.ndarray, high: np.ndarray,
                    cfg: SACConfig) -> SquashedGaussianActor | BetaActor:
    """The actor over the memory's features (``--recurrent-hidden`` wide, not normalized)."""
    return make_actor(cfg.recurrent_hidden, action_dim, low, high, replace(cfg, norm_obs=False))


class RecurrentSACAgent(maxent.TargetCriticAgent):
    """The actor over the memory's features, the :class:`RecurrentCritic` (memory and ensemble),
    its Polyak-averaged target (memory included) and log alpha."""

    critic: RecurrentCritic
    critic_target: RecurrentCritic

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 cfg: SACConfig) -> None:
        def critic() -> RecurrentCritic:
            return RecurrentCritic(make_memory(obs_dim, cfg),
                                   make_critic(cfg.recurrent_hidden, action_dim, cfg))

        online = critic()
        actor = recurrent_actor(action_dim, low, high, cfg)
        super().__init__(actor, online, critic(), log_alpha_parameter(cfg))


def recurrent_critic_loss(agent: RecurrentSACAgent, batch: SequenceBatch, gamma: float,
                          alpha: torch.Tensor, burn_in: int) -> CriticLoss:
    """The soft Bellman error of every step past the burn-in, the memory unrolled through them
    (its gradient through time), the target's memory beside it; each step's next features read
    ``next_obs`` from the state that step reached."""
    seq, rows = batch.obs, slice(burn_in, None)
    states = agent.critic.states(seq, burn_in)  # [L, B, S]
    flat = lambda x: x[rows].reshape(-1, *x.shape[2:])  # noqa: E731  [L * B, ...]
    next_obs, reward = flat(batch.next_obs), flat(batch.reward)
    with torch.no_grad():
        target_states = agent.critic_target.states(seq, burn_in).reshape(len(reward), -1)
        features = agent.critic.next_features(states.detach().reshape(len(reward), -1), next_obs)
        next_action, next_log_prob = agent.actor.dist(features).rsample()
        next_q = agent.critic_target(agent.critic_target.next_features(target_states, next_obs),
                                     next_action).min(0).values
        discount = gamma * (1.0 - flat(batch.terminated))  # truncations bootstrap
        target = reward + discount * (next_q - alpha * next_log_prob)
    q = agent.critic(agent.critic.memory.features(states).reshape(len(reward), -1),
                     flat(batch.action))
    loss = 0.5 * (q - target).square().mean(1).sum()
    return CriticLoss(loss, q.detach().mean())


def recurrent_actor_objective(agent: RecurrentSACAgent, seq: Sequence, alpha: torch.Tensor,
                              burn_in: int) -> QObjective:
    """SAC's actor objective at every step past the burn-in, at the features of the memory the
    critic step just moved, read detached."""
    with torch.no_grad():
        states = agent.critic.states(seq, burn_in)
    seen = agent.critic.memory.features(states).reshape(-1, agent.critic.memory.hidden)
    q_value = lambda action: agent.critic(seen, action, detach=True).min(0).values  # noqa: E731
    return maxent.actor_objective(agent.actor, seen, alpha, q_value)


def build_recurrent(cfg: SACConfig, obs_dim: int, action_dim: int, low: np.ndarray,
                    high: np.ndarray, device: torch.device) -> OffPolicyAlgorithm:
    """Recurrent SAC for the shared loop: the explorer acts on the carried memory's features
    (:class:`~helmsman.training.recurrent_replay.MemoryCarry`), the update replays sequences."""
    agent = RecurrentSACAgent(obs_dim, action_dim, low, high, cfg).to(device)
    carry = MemoryCarry(agent.critic.memory, cfg.num_envs, device)
    policy = make_recurrent_policy(obs_dim, action_dim, low, high, cfg, agent.critic.memory,
                                   agent.actor).to(device)  # the critic's memory, the actor

    def explore(features: torch.Tensor, step: int, noise: NoiseBank) -> torch.Tensor:
        return maxent.squashed_sample(agent.actor, features, noise)

    burn_in = cfg.burn_in

    def critic_loss(batch: Any, alpha: torch.Tensor) -> CriticLoss:  # a SequenceBatch
        return recurrent_critic_loss(agent, batch, cfg.gamma, alpha, burn_in)

    def actor_objective(agent: Any, seq: Any, alpha: torch.Tensor) -> QObjective:
        return recurrent_actor_objective(agent, seq, alpha, burn_in)

    update = maxent.definition(
        agent, cfg, maxent.target_entropy_for(cfg, action_dim), critic_loss, actor_objective,
        lambda: polyak_(agent.critic_target, agent.critic, cfg.tau))
    opt = maxent.max_entropy_optimizers(agent, cfg)
    eager = update.update(opt, cfg)
    return OffPolicyAlgorithm(agent, policy, opt, explore, eager, carry=carry)


def make_policy(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray, cfg: SACConfig,
                encoder: EncoderFactory | None = None) -> Any:
    """SAC's policy as a saved run's weights load into it: :func:`make_actor`'s, or with
    ``--recurrent`` :func:`make_recurrent_policy`'s."""
    if cfg.recurrent != "none":
        return make_recurrent_policy(obs_dim, action_dim, low, high, cfg)
    return make_actor(obs_dim, action_dim, low, high, cfg, encoder)


SPEC = AlgorithmSpec(
    name="sac",
    summary=(
        "Soft Actor-Critic: squashed Gaussian, pathwise gradient, learned temperature (DroQ preset)"
    ),
    config=SACConfig,
    loop="off-policy",
    build=build,
    make_policy=make_policy,
    presets=PRESETS,
    env_presets={"drq": DMC_DRQ},
)
