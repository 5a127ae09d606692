"""TD3: Twin Delayed DDPG (Fujimoto et al. 2018, arXiv 1802.09477), and DDPG as its special case.

A deterministic policy ``a = tanh(mu(s))`` on ``[-1, 1]^A`` (mapped onto the env's bounds only
when acting), trained by the deterministic policy gradient ``grad_a Q(s, a) grad_theta mu(s)``
(Silver et al. 2014). TD3's three changes to DDPG (Lillicrap et al. 2015, arXiv 1509.02971),
each a config field so DDPG is the same code with them off:

- clipped double-Q: the target takes the minimum of ``n_critics = 2`` target critics, held as one
  :class:`~helmsman.core.nets.CriticEnsemble` (the one SAC uses); DDPG has one critic;
- target policy smoothing: the target action is ``clip(mu'(s') + clip(N(0, target_noise),
  -target_noise_clip, target_noise_clip), -1, 1)``; DDPG uses ``mu'(s')`` itself;
- delayed updates: actor and target networks move once every ``policy_delay`` critic updates.

Exploration adds ``exploration_noise * n_t`` (on the ``[-1, 1]`` scale) to ``mu(s)``, clipped to
the bounds; ``n_t`` is white ``N(0, 1)`` by default, pink or Ornstein-Uhlenbeck with ``--noise``
(:mod:`helmsman.training.noise`). The actor loss is ``-Q_1(s, mu(s))`` with the critics' parameters
detached, so it leaves no gradient on them. Bellman targets bootstrap through time-limit
truncation, not through termination. CAPS (:mod:`helmsman.training.caps`), when on, joins the actor
loss on the delayed actor steps.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch
from torch import nn

from helmsman.core.buffers import Batch, continuation
from helmsman.core.nets import CriticEnsemble, DeterministicActor, EncoderFactory
from helmsman.core.optim import Optimizers, make_adam, own_parameters, polyak_
from helmsman.training.caps import DETERMINISTIC_ACTOR_WEIGHT, CapsSettings
from helmsman.training.networks import network
from helmsman.training.noise import NoiseBank, NoiseSettings
from helmsman.training.offpolicy import OffPolicyAlgorithm, OffPolicyConfig, tau_check
from helmsman.training.pixels import actor_encoder, encoded_once, pixel_encoder
from helmsman.training.registry import AlgorithmSpec
from helmsman.training.update import (
    CriticLoss,
    Metrics,
    QObjective,
    Steps,
    UpdateDefinition,
    metrics,
)


@dataclass(frozen=True)
class TD3Config(CapsSettings, NoiseSettings, OffPolicyConfig):
    """TD3: every field is a flag of ``helmsman train td3``."""

    caps_default: ClassVar[float] = DETERMINISTIC_ACTOR_WEIGHT
    caps_relative: ClassVar[bool] = True

    label = "TD3"
    pixel_networks = True

    tau: float = 0.005
    """Polyak step of the target networks towards the online ones (1 = hard copy)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics."""
    n_critics: int = 2
    """Critics in the ensemble; the target takes their minimum (DDPG: 1)."""
    exploration_noise: float = 0.1
    """Std of the noise (--noise) added to mu(s) when acting, on the [-1, 1] action scale."""
    target_noise: float = 0.2
    """Std of the target policy smoothing noise (DDPG: 0, no smoothing)."""
    target_noise_clip: float = 0.5
    """The smoothing noise is clipped to +-this."""
    policy_delay: int = 2
    """Critic updates per actor and target update (DDPG: 1)."""

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            tau_check(self.tau),
            (self.n_critics >= 1, "n_critics must be at least 1"),
            (min(self.actor_lr, self.critic_lr) > 0, "learning rates must be positive"),
            (self.exploration_noise >= 0, "exploration_noise must be 0 or more"),
            (self.target_noise >= 0, "target_noise must be 0 or more"),
            (self.target_noise_clip >= 0, "target_noise_clip must be 0 or more"),
            (self.policy_delay >= 1, "policy_delay must be at least 1"),
        ]


@dataclass(frozen=True)
class DDPGConfig(TD3Config):
    """DDPG: TD3 with one critic, no target smoothing and no delay; flags of ``helmsman train
    ddpg``."""

    label = "DDPG"

    n_critics: int = 1
    """Critics in the ensemble; the target takes their minimum (DDPG: 1)."""
    target_noise: float = 0.0
    """Std of the target policy smoothing noise (DDPG: 0, no smoothing)."""
    policy_delay: int = 1
    """Critic updates per actor and target update (DDPG: 1)."""


# Per-environment presets: only the values the field tunes differently from the defaults.
PRESETS: dict[str, dict[str, Any]] = {
    # Pendulum is short-horizon and cheap: a higher learning rate and early updates pay off
    # (RL Zoo's TD3 uses lr 1e-3 here).
    "pendulum": dict(actor_lr=1e-3, critic_lr=1e-3, learning_starts=1_000, eval_every=1_000,
                     buffer_size=100_000, checkpoint_every=10_000),
    # MuJoCo locomotion: the paper's settings (batch 256, lr 3e-4), with RL Zoo's 10k warm-up.
    "mujoco": dict(learning_starts=10_000),
}


# -- the agent ------------------------------------------------------------------------------------
def make_actor(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray, cfg: TD3Config,
               encoder: EncoderFactory | None = None) -> DeterministicActor:
    """``tanh(mu(s))`` over ``hidden`` ReLU layers (what a checkpoint's weights load into). A pixel
    run's actor reads the image encoder's features detached
    (:func:`~helmsman.training.pixels.actor_encoder`)."""
    encoder = encoder if encoder is not None else actor_encoder(cfg)
    net = network(cfg, "actor", encoder, norm_obs=cfg.norm_obs)
    return DeterministicActor(obs_dim, action_dim, low, high, net)


def make_critic(
    obs_dim: int, action_dim: int, cfg: TD3Config, encoder: EncoderFactory | None = None
) -> CriticEnsemble:
    """``n_critics`` Q networks of ``hidden`` widths; a pixel run's read one image encoder."""
    encoder = encoder if encoder is not None else pixel_encoder(cfg)
    return CriticEnsemble(obs_dim, action_dim, network(cfg, "critic", encoder), cfg.n_critics)


class TD3Agent(nn.Module):
    """Actor and critic ensemble with their Polyak-averaged targets; ``encoder`` builds each
    network's observation encoder (None: flat observations).

    From pixels (as DrQ-v2, Yarats et al. 2021, does for DDPG) the critic's image encoder is the
    actor's too, read detached, and trained by the critic's loss alone; the target actor reads
    the target critic's encoder the same way, which moves with the target critic's Polyak step
    (once: the target actor's step skips it)."""

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 cfg: TD3Config, encoder: EncoderFactory | None = None) -> None:
        super().__init__()
        self.shares_encoder = encoder is None and pixel_encoder(cfg) is not None
        if self.shares_encoder:
            self.critic = make_critic(obs_dim, action_dim, cfg)
            self.critic_target = make_critic(obs_dim, action_dim, cfg)
            self.actor = make_actor(obs_dim, action_dim, low, high, cfg,
                                    actor_encoder(cfg, self.critic.encoder))
            self.actor_target = make_actor(obs_dim, action_dim, low, high, cfg,
                                           actor_encoder(cfg, self.critic_target.encoder))
        else:
            self.actor = make_actor(obs_dim, action_dim, low, high, cfg, encoder)
            self.actor_target = make_actor(obs_dim, action_dim, low, high, cfg, encoder)
            self.critic = make_critic(obs_dim, action_dim, cfg, encoder)
            self.critic_target = make_critic(obs_dim, action_dim, cfg, encoder)
        for target, online in ((self.critic_target, self.critic), (self.actor_target, self.actor)):
            target.load_state_dict(online.state_dict())
            target.requires_grad_(False)


# -- losses ---------------------------------------------------------------------------------------
def target_action(agent: TD3Agent, next_obs: torch.Tensor, cfg: TD3Config) -> torch.Tensor:
    """``clip(mu'(s') + clip(eps, -c, c), -1, 1)``, ``eps ~ N(0, target_noise^2)``: ``[B, A]``."""
    action = agent.actor_target(next_obs)
    if cfg.target_noise > 0:
        clip = cfg.target_noise_clip
        noise = (torch.randn_like(action) * cfg.target_noise).clamp(-clip, clip)
        action = (action + noise).clamp(-1.0, 1.0)
    return action


def critic_loss(agent: TD3Agent, batch: Batch, cfg: TD3Config) -> CriticLoss:
    """Bellman error summed over the ensemble, ``sum_i E[(Q_i - y)^2]``, against the min target."""
    with torch.no_grad():
        next_action = target_action(agent, batch.next_obs, cfg)
        next_q = agent.critic_target(batch.next_obs, next_action).min(0).values
        # Truncated transitions bootstrap: only `terminated` zeroes the continuation.
        target = batch.reward + continuation(batch, cfg.gamma) * next_q  # [B]
    q = agent.critic(batch.obs, batch.action)  # [n, B]
    loss = (q - target).square().mean(1).sum()
    return CriticLoss(loss, q.detach().mean())


class DeterministicStats(NamedTuple):
    """What the actor objective measures of the deterministic actions (detached)."""

    action_abs_mean: torch.Tensor
    saturation: torch.Tensor
    """Share of action components within 1% of the range from a bound ([-1, 1] units)."""

    def metrics(self) -> Metrics:
        return {"train/action_abs_mean": self.action_abs_mean, "train/saturation": self.saturation}


def actor_objective(agent: TD3Agent, obs: torch.Tensor) -> QObjective:
    """``-E[Q_1(s, mu(s))]`` (formed by :func:`helmsman.training.update.q_actor_loss`); the critic's
    parameters are detached, so only the actor gets gradient."""
    seen, seen_q = encoded_once(agent.actor, agent.critic, obs)  # one pass of a shared encoder
    action = agent.actor(seen)
    with torch.no_grad():
        stats = DeterministicStats(action.abs().mean(), (action.abs() > 0.98).float().mean())
    return QObjective(action, lambda a: agent.critic(seen_q, a, detach=True, members=1)[0], stats)


# -- the update -----------------------------------------------------------------------------------
def update(agent: TD3Agent, cfg: TD3Config, steps: Steps, batch: Batch, index: int) -> Metrics:
    """One critic step; the actor and target steps too when ``index % policy_delay == 0``."""
    # CRITIC
    critic = steps("critic", critic_loss, agent, batch, cfg)
    if index % cfg.policy_delay != 0:
        return metrics(critic)
    # ACTOR (delayed; CAPS joins where the shared machinery forms the loss)
    actor = steps.actor(actor_objective, batch, agent, batch.obs)
    # TARGETS (delayed): theta_targ <- theta_targ + tau * (theta - theta_targ)
    polyak_(agent.critic_target, agent.critic, cfg.tau)
    polyak_(agent.actor_target, agent.actor, cfg.tau,
            shared=agent.critic_target if agent.shares_encoder else None)
    return metrics(critic, actor)


def definition(agent: TD3Agent, cfg: TD3Config) -> UpdateDefinition:
    """TD3's (or DDPG's) update of ``agent``: :func:`update`; CAPS regularizes ``mu(s)``."""
    modules = {"critic": agent.critic, "actor": agent.actor}
    return UpdateDefinition(partial(update, agent, cfg), modules, agent.actor, agent.actor.obs_norm)


# -- training -------------------------------------------------------------------------------------
def build(cfg: TD3Config, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
          device: torch.device) -> OffPolicyAlgorithm:
    """The TD3 (or DDPG) agent, its optimizers and its acting and update steps, for the shared
    loop."""
    agent = TD3Agent(obs_dim, action_dim, low, high, cfg).to(device)
    opt = Optimizers(actor=make_adam(own_parameters(agent.actor, agent.critic), cfg.actor_lr),
                     critic=make_adam(agent.critic.parameters(), cfg.critic_lr))

    def explore(obs: torch.Tensor, step: int, noise: NoiseBank) -> torch.Tensor:
        action = agent.actor(obs)  # [N, A], a row per env
        return (action + cfg.exploration_noise * noise.sample(action)).clamp(-1.0, 1.0)

    update = definition(agent, cfg)
    return OffPolicyAlgorithm.from_definition(agent, agent.actor, opt, explore, update, cfg)


SPEC = AlgorithmSpec(
    name="td3",
    summary="TD3: deterministic policy, clipped double-Q, target smoothing, delayed updates",
    config=TD3Config,
    loop="off-policy",
    build=build,
    make_policy=make_actor,
    presets=PRESETS,
)
# DDPG is TD3's spec with DDPG's config: the same build, policy and presets
DDPG = dataclasses.replace(
    SPEC, name="ddpg", config=DDPGConfig,
    summary="DDPG (Lillicrap et al. 2015, arXiv 1509.02971): TD3 with its three changes off")
