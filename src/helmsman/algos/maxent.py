"""The maximum-entropy family (SAC, CrossQ, TQC): their shared config fields, losses and update.

All three train a squashed-Gaussian actor (SAC also a Beta one) by the pathwise gradient of
``E[alpha log pi(a|s) - Q(s, a)]`` and learn the temperature ``alpha`` on ``log alpha`` towards a
target entropy (Haarnoja et al. 2018, arXiv 1812.05905); they differ in their critics, and so
state their update as :class:`MaxEntropyUpdate` with their own critic loss, Q estimate, delay
and target update.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any, ClassVar, NamedTuple

import torch
from torch import nn

from helmsman.core.buffers import Batch
from helmsman.core.distributions import Beta
from helmsman.core.nets import BetaActor, Observations, SquashedGaussianActor
from helmsman.core.optim import Optimizers, make_adam, own_parameters
from helmsman.training.caps import MAX_ENTROPY_ACTOR_WEIGHT, CapsSettings
from helmsman.training.noise import NoiseBank, NoiseSettings
from helmsman.training.offpolicy import OffPolicyConfig
from helmsman.training.update import (
    CriticLoss,
    Metrics,
    QObjective,
    Steps,
    Temperature,
    UpdateDefinition,
    metrics,
)


@dataclass(frozen=True)
class MaxEntropyConfig(CapsSettings, NoiseSettings, OffPolicyConfig):
    """The fields SAC, CrossQ and TQC share: a squashed-Gaussian actor, a critic ensemble, a
    learned (or fixed) entropy temperature, CAPS (:mod:`helmsman.training.caps`) on the actor and
    the exploration noise of collection (:mod:`helmsman.training.noise`). An
    algorithm redeclares a field to change its default."""

    caps_default: ClassVar[float] = MAX_ENTROPY_ACTOR_WEIGHT
    caps_relative: ClassVar[bool] = True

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

    @property
    def learns_alpha(self) -> bool:
        """Whether the temperature is learned (no fixed ``alpha`` given)."""
        return self.alpha is None

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (
                min(self.actor_lr, self.critic_lr, self.alpha_lr) > 0,
                "learning rates must be positive",
            ),
            (self.n_critics >= 1, "n_critics must be at least 1"),
            (self.alpha is None or self.alpha > 0, "a fixed alpha must be positive"),
            (self.init_alpha > 0, "init_alpha must be positive"),
        ]


class TargetCriticAgent(nn.Module):
    """An actor, a critic ensemble, its Polyak-averaged target (a frozen copy that only
    :func:`~helmsman.core.optim.polyak_` moves) and ``log alpha``: the agent of SAC and TQC, whose
    critics differ. The networks are made by the caller, in this order, so their initial draws
    come in that order too."""

    def __init__(self, actor: Any, critic: nn.Module, critic_target: nn.Module,
                 log_alpha: nn.Parameter) -> None:  # actor: a SquashedGaussianActor or BetaActor
        super().__init__()
        self.actor, self.critic, self.critic_target = actor, critic, critic_target
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = log_alpha


def log_alpha_parameter(cfg: MaxEntropyConfig) -> nn.Parameter:
    """``log alpha`` at the initial (or fixed) temperature; trainable only when alpha is learned."""
    init = cfg.init_alpha if cfg.alpha is None else cfg.alpha  # None: alpha is learned
    return nn.Parameter(torch.tensor(math.log(init)), requires_grad=cfg.learns_alpha)


def max_entropy_optimizers(
    agent: Any, cfg: MaxEntropyConfig, betas: tuple[float, float] = (0.9, 0.999)
) -> Optimizers:
    """Adam for ``agent.actor``, ``agent.critic`` and (when alpha is learned) ``agent.log_alpha``,
    at ``cfg.actor_lr``, ``cfg.critic_lr`` and ``cfg.alpha_lr``."""
    return Optimizers(
        actor=make_adam(own_parameters(agent.actor, agent.critic), cfg.actor_lr, betas=betas),
        critic=make_adam(agent.critic.parameters(), cfg.critic_lr, betas=betas),
        alpha=make_adam([agent.log_alpha], cfg.alpha_lr, betas=betas) if cfg.learns_alpha else None,
    )


def target_entropy_for(cfg: MaxEntropyConfig, action_dim: int) -> float:
    """``cfg.target_entropy``, or ``-dim(A)`` (on the normalized action space) when unset."""
    return -float(action_dim) if cfg.target_entropy is None else cfg.target_entropy


def squashed_sample(
    actor: SquashedGaussianActor, obs: torch.Tensor, noise: NoiseBank
) -> torch.Tensor:
    """Exploratory actions ``[N, A]`` on ``[-1, 1]`` from a squashed-Gaussian actor at
    ``obs: [N, obs_dim]`` (a row per env): ``tanh(mu + sigma * n_t)`` with ``n_t`` each env's
    exploration draw (white: the ``eps`` of ``sample()``, the same numbers; the update's
    ``rsample`` stays white). No log-prob: acting needs none."""
    dist = actor.dist(obs)
    mean, std = dist.base.mean, dist.base.std  # [N, A]
    return dist.squash(mean + std * noise.sample(mean))


def deterministic_unit(actor: Any, obs: torch.Tensor) -> torch.Tensor:
    """``tanh(mu(obs))``: the squashed-Gaussian actor's deterministic action on ``[-1, 1]``,
    ``[B, obs_dim] -> [B, A]``, with gradient (what CAPS regularizes)."""
    if hasattr(actor, "base_dist"):  # a Beta actor: its mean on [-1, 1]
        return actor.dist(obs).mean
    return torch.tanh(actor(obs)[0])


def beta_sample(actor: BetaActor, obs: torch.Tensor, noise: NoiseBank) -> torch.Tensor:
    """Exploratory actions ``[N, A]`` on ``[-1, 1]`` from a Beta actor at ``obs: [N, obs_dim]``,
    strictly inside the bounds (no log-prob: acting needs none). A Beta draw has no Gaussian
    ``eps`` to color,
    so only white ``noise`` is accepted (the config refuses the others)."""
    dist = actor.dist(obs)
    return dist.to_action(dist.sample_latent())


# -- losses ---------------------------------------------------------------------------------------
class MaxEntropyStats(NamedTuple):
    """What the actor objective measures of the policy at the batch's states (detached)."""

    entropy: torch.Tensor
    """``-E[log pi(a|s)]`` of the drawn actions: the temperature loss reads it."""
    saturation: torch.Tensor
    """Share of action components within 1% of the range from a bound (``[-1, 1]`` units)."""
    log_std_mean: torch.Tensor
    """The Gaussian's mean log-std, or the log of the Beta action's standard deviation."""
    u_abs_mean: torch.Tensor | None = None
    """The Gaussian's mean ``|u|`` before tanh (``None`` for a Beta actor)."""
    concentration_max: torch.Tensor | None = None
    """The Beta's largest concentration (``None`` for a Gaussian actor)."""

    def metrics(self) -> Metrics:
        found = {
            "train/entropy": self.entropy,
            "train/saturation": self.saturation,
            "train/log_std_mean": self.log_std_mean,
        }
        if self.concentration_max is not None:
            found["train/concentration_max"] = self.concentration_max
        if self.u_abs_mean is not None:
            found["train/u_abs_mean"] = self.u_abs_mean
        return found


def actor_objective(actor: Any, obs: Observations, alpha: torch.Tensor,
                    q_value: Callable[[torch.Tensor], torch.Tensor]) -> QObjective:
    """``E[alpha log pi(a|s) - Q(s, a)]`` with ``a`` reparameterized from the squashed-Gaussian
    ``actor`` (or, through the implicit reparameterization gradient, from a Beta actor), as the
    parts :func:`helmsman.training.update.q_actor_loss` forms the loss from: the actions,
    ``q_value``, the policy's statistics (:class:`MaxEntropyStats`), ``log pi`` and ``alpha``.

    ``q_value(action: [B, A]) -> [B]`` is the algorithm's estimate at ``obs`` (the ensemble's
    minimum for SAC and CrossQ, the mean of every quantile for TQC); it must read the critics'
    parameters detached, so the actor loss leaves no gradient on them.
    """
    dist = actor.dist(obs)
    latent, action, log_prob = dist.rsample_latent()  # log pi of the very u (or x) drawn: no atanh
    with torch.no_grad():
        entropy, saturation = -log_prob.mean(), (action.abs() > 0.98).float().mean()
        if isinstance(dist, Beta):
            stats = MaxEntropyStats(entropy, saturation, dist.log_std.mean(),
                                    concentration_max=torch.maximum(dist.alpha, dist.beta).max())
        else:
            stats = MaxEntropyStats(
                entropy, saturation, dist.base.log_std.mean(), u_abs_mean=latent.abs().mean()
            )
    return QObjective(action, q_value, stats, log_prob, alpha)


class TemperatureLoss(NamedTuple):
    """The temperature's loss."""

    loss: torch.Tensor

    def metrics(self) -> Metrics:
        return {"train/alpha_loss": self.loss}


def alpha_loss(
    log_alpha: torch.Tensor, entropy: torch.Tensor, target_entropy: float
) -> TemperatureLoss:
    """``-log alpha * E[log pi + target] = log alpha * (H - target)``: raises alpha while the
    entropy ``H`` (detached) is below target."""
    return TemperatureLoss(log_alpha * (entropy.detach() - target_entropy))


def temperature_loss(
    temperature: Temperature, entropy: torch.Tensor, target_entropy: float
) -> TemperatureLoss:
    """:func:`alpha_loss` of the ``log alpha`` that ``temperature`` holds (the step's module)."""
    return alpha_loss(temperature.log_alpha, entropy, target_entropy)


# -- the update -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class MaxEntropyUpdate:
    """The update of SAC, CrossQ and TQC, stated once: a critic step on ``critic_loss(batch,
    alpha)``; then, every ``policy_delay`` updates, an actor step on ``actor_objective(agent,
    obs, alpha)`` (:meth:`Steps.actor` forms its loss) and, where the temperature is learned, a
    temperature step on the entropy the actor step measured; then, every ``target_every``
    updates, ``target_update()`` (a Polyak update, say). ``alpha`` is read once, before the
    critic step, and logged as ``train/alpha``."""

    agent: Any  # duck-typed: an actor, a critic and log_alpha
    critic_loss: Callable[[Batch, torch.Tensor], CriticLoss]
    actor_objective: Callable[[Any, torch.Tensor, torch.Tensor], QObjective]
    temperature: Temperature
    target_entropy: float
    learns_alpha: bool
    policy_delay: int = 1
    target_update: Callable[[], None] | None = None
    target_every: int = 1

    def __call__(self, steps: Steps, batch: Batch, index: int) -> Metrics:
        alpha = self.temperature.log_alpha.detach().exp()
        # CRITIC
        critic = steps("critic", self.critic_loss, batch, alpha)
        actor = temperature = None
        if index % self.policy_delay == 0:
            # ACTOR (CAPS joins where the shared machinery forms the loss)
            actor = steps.actor(self.actor_objective, batch, self.agent, batch.obs, alpha)
            # TEMPERATURE (delayed with the actor, whose entropy it reads)
            if self.learns_alpha:
                temperature = steps("alpha", temperature_loss, self.temperature,
                                    actor.stats.entropy, self.target_entropy)
        # TARGET (every ``target_every`` updates: SB3's target_update_interval, DrQ's 2)
        if self.target_update is not None and index % self.target_every == 0:
            self.target_update()
        return metrics(critic, actor, temperature, alpha=alpha)


def definition(
    agent: Any,
    cfg: MaxEntropyConfig,
    target_entropy: float,
    critic_loss: Callable[[Batch, torch.Tensor], CriticLoss],
    actor_objective: Callable[[Any, torch.Tensor, torch.Tensor], QObjective],
    target_update: Callable[[], None] | None = None,
    policy: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> UpdateDefinition:
    """The :class:`MaxEntropyUpdate` of ``agent`` (its ``critic``, ``actor`` and ``log_alpha``)
    with ``cfg``'s temperature and ``policy_delay`` (1 where it has none); ``policy`` is the
    deterministic action CAPS regularizes (default: :func:`deterministic_unit`)."""
    temperature = Temperature(agent.log_alpha)
    update = MaxEntropyUpdate(agent, critic_loss, actor_objective, temperature, target_entropy,
                              cfg.learns_alpha, getattr(cfg, "policy_delay", 1), target_update,
                              getattr(cfg, "target_every", 1))
    modules = {"critic": agent.critic, "actor": agent.actor, "alpha": temperature}
    if policy is None:
        policy = partial(deterministic_unit, agent.actor)
    return UpdateDefinition(update, modules, policy, agent.actor.obs_norm)
