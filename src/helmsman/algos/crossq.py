"""CrossQ: SAC without target networks, with Batch Renormalization (Bhatt et al., ICLR 2024,
arXiv 1902.05605).

Naive BatchNorm in SAC fails because the critic sees ``(s, a)`` from the replay buffer and
``(s', a' ~ pi)`` from the policy, normalized apart. CrossQ drops the target networks and puts
both halves through the critic in *one* training-mode forward (:func:`joint_q`), so the
statistics are those of the mixture; the ``s'`` half is detached for the target. The details:

- :class:`~helmsman.core.nets.BatchRenorm` (arXiv 1702.03275) before every linear layer of the
  critics
  and the actor, as the reference does: plain BatchNorm for ``renorm_warmup_steps`` forwards,
  then ``r_max``/``d_max`` grow linearly to 3 and 5 over ``renorm_relax_steps``.
- Modes: ``a'`` and acting use the actor in eval mode; the actor loss runs the actor in training
  mode and the critics in eval mode with detached parameters (no gradient on them).
- The actor and temperature step once per ``policy_delay`` (3) critic steps; Adam ``beta1 = 0.5``.
- CAPS (:mod:`helmsman.training.caps`), when on, reads the actor in eval mode (:func:`caps_action`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from helmsman.algos import maxent
from helmsman.algos.maxent import (
    MaxEntropyConfig,
    log_alpha_parameter,
)
from helmsman.core.buffers import Batch, continuation
from helmsman.core.nets import (
    CriticEnsemble,
    EncoderFactory,
    RenormSettings,
    SquashedGaussianActor,
)
from helmsman.training.compile import set_training
from helmsman.training.networks import network
from helmsman.training.noise import NoiseBank
from helmsman.training.offpolicy import OffPolicyAlgorithm
from helmsman.training.pixels import actor_and_critic, actor_encoder, encoded_once, pixel_encoder
from helmsman.training.registry import AlgorithmSpec
from helmsman.training.update import CriticLoss, QObjective, UpdateDefinition


@dataclass(frozen=True)
class CrossQConfig(MaxEntropyConfig):
    """CrossQ: every field is a flag of ``helmsman train crossq`` (``hidden`` is the actor's;
    there is no ``tau``: there are no target networks)."""

    label = "CrossQ"
    pixel_networks = True
    retired = {"tau": "it has no target networks"}  # older runs stored the unused tau
    residual_conflict = "do not combine with CrossQ's batch renormalization of every layer"

    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critics."""
    alpha_lr: float = 1e-3
    """Adam learning rate of log alpha."""
    adam_beta1: float = 0.5
    """Adam's beta1 for every optimizer (CrossQ: 0.5)."""
    critic_hidden: tuple[int, ...] = (512, 512)
    """Hidden widths of the critics (the paper: 2048 2048, far dearer per update on a CPU)."""
    policy_delay: int = 3
    """Critic steps per actor and temperature step."""
    renorm_momentum: float = 0.01
    """Step of the BatchRenorm running statistics towards each batch's."""
    renorm_warmup_steps: int = 100_000
    """Training forwards of each BatchRenorm layer as plain BatchNorm (r_max 1, d_max 0)."""
    renorm_relax_steps: int = 40_000
    """Forwards over which r_max and d_max then grow linearly to 3 and 5 (0: at once)."""

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (
                self.batch_size >= 2,
                "batch_size must be at least 2 (BatchRenorm needs a batch variance)",
            ),
            (
                len(self.critic_hidden) >= 1 and min(self.critic_hidden) >= 1,
                "critic_hidden needs at least one positive width",
            ),
            (self.policy_delay >= 1, "policy_delay must be at least 1"),
            (0.0 <= self.adam_beta1 < 1.0, "adam_beta1 must lie in [0, 1)"),
            (0.0 < self.renorm_momentum <= 1.0, "renorm_momentum must lie in (0, 1]"),
            (self.renorm_warmup_steps >= 0, "renorm_warmup_steps must be 0 or more"),
            (self.renorm_relax_steps >= 0, "renorm_relax_steps must be 0 or more"),
        ]


# Per-environment presets: only the values the field tunes differently from the defaults.
PRESETS: dict[str, dict[str, Any]] = {
    # Pendulum is short-horizon and cheap: early updates (lr 1e-3 is CrossQ's default already)
    # and 256-wide critics, cheaper per update than 512 and as good here (benchmarks/RESULTS.md).
    "pendulum": dict(learning_starts=1_000, critic_hidden=(256, 256), eval_every=1_000,
                     buffer_size=100_000, checkpoint_every=10_000),
    # MuJoCo locomotion: the paper's settings are the defaults (but for the critic width).
    "mujoco": dict(),
}


# -- the agent ------------------------------------------------------------------------------------
def renorm_settings(cfg: CrossQConfig) -> RenormSettings:
    return RenormSettings(momentum=cfg.renorm_momentum, warmup_steps=cfg.renorm_warmup_steps,
                          relax_steps=cfg.renorm_relax_steps)


def make_actor(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray, cfg: CrossQConfig,
               encoder: EncoderFactory | None = None) -> SquashedGaussianActor:
    """SAC's actor with a :class:`~helmsman.core.nets.BatchRenorm` before each linear layer of its
    trunk and its head."""
    encoder = encoder if encoder is not None else actor_encoder(cfg)
    net = network(cfg, "actor", encoder, batch_renorm=renorm_settings(cfg), norm_obs=cfg.norm_obs)
    return SquashedGaussianActor(obs_dim, action_dim, low, high, net)


def make_critic(
    obs_dim: int, action_dim: int, cfg: CrossQConfig, encoder: EncoderFactory | None = None
) -> CriticEnsemble:
    """``n_critics`` Q networks of ``critic_hidden`` widths, batch-renormalized."""
    encoder = encoder if encoder is not None else pixel_encoder(cfg)
    net = network(cfg, "critic", encoder, batch_renorm=renorm_settings(cfg))
    return CriticEnsemble(obs_dim, action_dim, net, cfg.n_critics)


class CrossQAgent(nn.Module):
    """Actor, critic ensemble and log alpha; no target networks. ``encoder`` builds each
    network's observation encoder (None: flat observations). From pixels or image keys the
    critic's encoder is the actor's too, read detached, as in SAC
    (:func:`~helmsman.training.pixels.actor_and_critic`); it sees ``[s; s']`` in the critic's one
    joint forward, and is trained by the ``s`` half's Bellman error."""

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 cfg: CrossQConfig, encoder: EncoderFactory | None = None) -> None:
        super().__init__()
        self.actor, self.critic = actor_and_critic(
            lambda enc: make_actor(obs_dim, action_dim, low, high, cfg, enc),
            lambda enc: make_critic(obs_dim, action_dim, cfg, enc), cfg, encoder)
        self.log_alpha = log_alpha_parameter(cfg)


# -- losses ---------------------------------------------------------------------------------------
def joint_q(critic: CriticEnsemble, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor,
            next_action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``Q(s, a)`` and the detached ``Q(s', a')``, each ``[n, B]``, from ONE training-mode forward
    of the ``[2B]`` batch ``[s; s'], [a; a']``: both halves are normalized with the mixture's
    statistics (the point of CrossQ), and the running statistics move once, towards them."""
    set_training(critic, True)
    q_all = critic(torch.cat([obs, next_obs]), torch.cat([action, next_action]))  # [n, 2B]
    q, next_q = q_all.split(obs.shape[0], dim=1)
    return q, next_q.detach()


def critic_loss(agent: CrossQAgent, batch: Batch, gamma: float, alpha: torch.Tensor) -> CriticLoss:
    """Soft Bellman error summed over the ensemble, ``1/2 sum_i E[(Q_i - y)^2]``, no target
    network."""
    with torch.no_grad():
        # a' from the running statistics, which this does not update
        set_training(agent.actor, False)
        next_action, next_log_prob = agent.actor.dist(batch.next_obs).rsample()
    q, next_q = joint_q(agent.critic, batch.obs, batch.action, batch.next_obs, next_action)
    # Truncated transitions bootstrap: only `terminated` zeroes the continuation.
    soft_next_q = next_q.min(0).values - alpha * next_log_prob
    target = batch.reward + continuation(batch, gamma) * soft_next_q
    loss = 0.5 * (q - target).square().mean(1).sum()
    return CriticLoss(loss, q.detach().mean())


def actor_objective(agent: CrossQAgent, obs: torch.Tensor, alpha: torch.Tensor) -> QObjective:
    """``E[alpha log pi(a|s) - min_i Q_i(s, a)]``: the actor in training mode, the critics in eval
    mode with detached parameters (no gradient, no statistics update on them)."""
    set_training(agent.actor, True)
    set_training(agent.critic, False)
    seen, seen_q = encoded_once(agent.actor, agent.critic, obs)  # one pass of a shared encoder
    q_value = lambda action: agent.critic(seen_q, action, detach=True).min(0).values  # noqa: E731
    return maxent.actor_objective(agent.actor, seen, alpha, q_value)


def caps_action(agent: CrossQAgent, obs: torch.Tensor) -> torch.Tensor:
    """The deterministic action CAPS regularizes, from the actor in eval mode: the running
    statistics are those of the policy that acts and is evaluated, and these extra forwards must
    not move them (nor advance the renorm schedule). The actor loss's graph is built already."""
    set_training(agent.actor, False)
    return maxent.deterministic_unit(agent.actor, obs)


# -- the update -----------------------------------------------------------------------------------
def definition(agent: CrossQAgent, cfg: CrossQConfig, target_entropy: float) -> UpdateDefinition:
    """CrossQ's update: the maximum-entropy one, the actor and temperature steps once every
    ``policy_delay`` critic steps, and no target networks to update. CAPS reads the actor in
    eval mode (:func:`caps_action`)."""
    return maxent.definition(agent, cfg, target_entropy,
                             lambda batch, alpha: critic_loss(agent, batch, cfg.gamma, alpha),
                             actor_objective,
                             policy=lambda obs: caps_action(agent, obs))


def build(cfg: CrossQConfig, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
          device: torch.device) -> OffPolicyAlgorithm:
    """The CrossQ agent, its optimizers and its acting and update steps, for the shared loop."""
    agent = CrossQAgent(obs_dim, action_dim, low, high, cfg).to(device)
    opt = maxent.max_entropy_optimizers(agent, cfg, betas=(cfg.adam_beta1, 0.999))

    def explore(obs: torch.Tensor, step: int, noise: NoiseBank) -> torch.Tensor:
        agent.actor.eval()  # one observation: the running statistics, as when evaluating
        return maxent.squashed_sample(agent.actor, obs, noise)

    update = definition(agent, cfg, maxent.target_entropy_for(cfg, action_dim))
    return OffPolicyAlgorithm.from_definition(agent, agent.actor, opt, explore, update, cfg)


SPEC = AlgorithmSpec(
    name="crossq",
    summary="CrossQ: SAC without target networks, Batch Renormalization in actor and critics",
    config=CrossQConfig,
    loop="off-policy",
    build=build,
    make_policy=make_actor,
    presets=PRESETS,
)
