"""The maximum-entropy family (SAC, CrossQ, TQC): their shared config fields and losses.

All three train a squashed-Gaussian actor (SAC also a Beta one) by the pathwise gradient of
``E[alpha log pi(a|s) - Q(s, a)]`` and learn the temperature ``alpha`` on ``log alpha`` towards a
target entropy (Haarnoja et al. 2018, arXiv 1812.05905); they differ in their critics.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from helmsman.buffers import Batch
from helmsman.caps import MAX_ENTROPY_ACTOR_WEIGHT, CapsSettings, actor_q
from helmsman.distributions import Beta
from helmsman.nets import GradientStep, Optimizers, make_adam, optimizer_step
from helmsman.noise import NoiseBank, NoiseSettings
from helmsman.offpolicy import OffPolicyConfig


@dataclass(frozen=True)
class MaxEntropyConfig(CapsSettings, NoiseSettings, OffPolicyConfig):
    """The fields SAC, CrossQ and TQC share: a squashed-Gaussian actor, a critic ensemble, a
    learned (or fixed) entropy temperature, CAPS (:mod:`helmsman.caps`) on the actor and the
    exploration noise of collection (:mod:`helmsman.noise`). An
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

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (min(self.actor_lr, self.critic_lr, self.alpha_lr) > 0, "learning rates must be positive"),
            (self.n_critics >= 1, "n_critics must be at least 1"),
            (self.alpha is None or self.alpha > 0, "a fixed alpha must be positive"),
            (self.init_alpha > 0, "init_alpha must be positive"),
        ]


def log_alpha_parameter(cfg: MaxEntropyConfig) -> nn.Parameter:
    """``log alpha`` at the initial (or fixed) temperature; trainable only when alpha is learned."""
    init = cfg.init_alpha if cfg.alpha is None else cfg.alpha
    return nn.Parameter(torch.tensor(math.log(init)), requires_grad=cfg.alpha is None)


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


def squashed_sample(actor: nn.Module, obs: torch.Tensor, noise: NoiseBank) -> torch.Tensor:
    """Exploratory actions ``[N, A]`` on ``[-1, 1]`` from a squashed-Gaussian actor at ``obs: [N, obs_dim]``
    (a row per env): ``tanh(mu + sigma * n_t)`` with ``n_t`` each env's exploration draw (white: the
    ``eps`` of ``sample()``, the same numbers; the update's ``rsample`` stays white). No log-prob:
    acting needs none."""
    dist = actor.dist(obs)
    mean, std = dist.base.mean, dist.base.std  # [N, A]
    return dist.squash(mean + std * noise.sample(mean))


def deterministic_unit(actor: nn.Module, obs: torch.Tensor) -> torch.Tensor:
    """``tanh(mu(obs))``: the squashed-Gaussian actor's deterministic action on ``[-1, 1]``,
    ``[B, obs_dim] -> [B, A]``, with gradient (what CAPS regularizes)."""
    if hasattr(actor, "base_dist"):  # a Beta actor: its mean on [-1, 1]
        return actor.dist(obs).mean
    return torch.tanh(actor(obs)[0])


def beta_sample(actor: nn.Module, obs: torch.Tensor, noise: NoiseBank) -> torch.Tensor:
    """Exploratory actions ``[N, A]`` on ``[-1, 1]`` from a Beta actor at ``obs: [N, obs_dim]``, strictly
    inside the bounds (no log-prob: acting needs none). A Beta draw has no Gaussian ``eps`` to color,
    so only white ``noise`` is accepted (the config refuses the others)."""
    dist = actor.dist(obs)
    return dist.to_action(dist.sample_latent())


# -- losses ---------------------------------------------------------------------------------------
def actor_loss(
    actor: nn.Module, obs: torch.Tensor, alpha: torch.Tensor, q_value: Callable[[torch.Tensor], torch.Tensor],
    q_slope: bool = False,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``E[alpha log pi(a|s) - Q(s, a)]`` with ``a`` reparameterized from the squashed-Gaussian
    ``actor`` (or, through the implicit reparameterization gradient, from a Beta actor); returns
    the loss and its metrics, ``train/entropy = -E[log pi]`` among them (the temperature loss reads
    it). ``train/log_std_mean`` is the Gaussian's log-std, or the log of the Beta action's standard
    deviation.

    ``q_value(action: [B, A]) -> [B]`` is the algorithm's estimate at ``obs`` (the ensemble's
    minimum for SAC and CrossQ, the mean of every quantile for TQC); it must read the critics'
    parameters detached, so the actor loss leaves no gradient on them. With ``q_slope`` the
    metrics also hold ``E ||dQ/da||`` at the drawn actions (``train/caps_q_slope``, the scale of
    CAPS's terms, :func:`helmsman.caps.q_and_slope`); the loss is the same.
    """
    dist = actor.dist(obs)
    latent, action, log_prob = dist.rsample_latent()  # log pi of the very u (or x) drawn: no atanh
    q, info = actor_q(q_value, action, q_slope)
    loss = (alpha * log_prob - q).mean()
    with torch.no_grad():
        info.update({
            "train/actor_loss": loss.detach(),
            "train/entropy": -log_prob.mean(),
            # share of action components within 1% of the range from a bound ([-1, 1] units)
            "train/saturation": (action.abs() > 0.98).float().mean(),
        })
        if isinstance(dist, Beta):
            info["train/log_std_mean"] = dist.log_std.mean()
            info["train/concentration_max"] = torch.maximum(dist.alpha, dist.beta).max()
        else:
            info["train/log_std_mean"] = dist.base.log_std.mean()
            info["train/u_abs_mean"] = latent.abs().mean()
    return loss, info


def alpha_loss(log_alpha: torch.Tensor, entropy: torch.Tensor, target_entropy: float) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``-log alpha * E[log pi + target] = log alpha * (H - target)``: raises alpha while the
    entropy ``H`` (detached) is below target."""
    loss = log_alpha * (entropy.detach() - target_entropy)
    return loss, {"train/alpha_loss": loss.detach()}


def temperature_step(log_alpha: torch.Tensor, opt: Optimizers, entropy: torch.Tensor, target_entropy: float,
                     info: dict[str, torch.Tensor]) -> None:
    """Step a learned temperature (``opt["alpha"]``, absent when alpha is fixed), adding its metrics."""
    if "alpha" in opt:
        loss, alpha_info = alpha_loss(log_alpha, entropy, target_entropy)
        optimizer_step(opt["alpha"], loss)
        info.update(alpha_info)


Loss = Callable[..., tuple[torch.Tensor, dict[str, torch.Tensor]]]


def traceable_update(agent: nn.Module, opt: Optimizers, cfg: MaxEntropyConfig, target_entropy: float,
                     critic_loss: Loss, actor_loss: Loss, after: Callable[[], None] | None = None,
                     policy_delay: int = 1) -> Callable:
    """The update of SAC, CrossQ and TQC written for ``--compile``: ``critic_loss(batch, alpha)``
    and ``actor_loss(obs, next_obs, alpha)`` (CAPS included) as the eager update computes them, each
    stepped by a :class:`~helmsman.nets.GradientStep` (``torch.func`` gradients, Adam on the
    optimizers' own state), then ``after()`` (a Polyak update, say). Dynamo
    traces it as one graph instead of breaking at every ``zero_grad`` and ``backward``. The actor
    and the temperature step when ``index % policy_delay == 0``. Returns ``step(batch, index)``."""
    critic = GradientStep(agent.critic, dict(agent.critic.named_parameters()), critic_loss, opt["critic"])
    actor = GradientStep(agent.actor, {k: v for k, v in agent.actor.named_parameters() if v.requires_grad},
                         actor_loss, opt["actor"])
    # log alpha alone in a module of its own: functional_call over the whole agent would walk
    # modules whose train/eval flags the step has just set (CrossQ), where dynamo breaks the graph
    holder = nn.Module()
    holder.log_alpha = agent.log_alpha
    temperature = (GradientStep(holder, {"log_alpha": agent.log_alpha},
                                lambda entropy: alpha_loss(holder.log_alpha, entropy, target_entropy), opt["alpha"])
                   if "alpha" in opt else None)

    def step(batch: Batch, index: int) -> dict[str, torch.Tensor]:
        alpha = agent.log_alpha.detach().exp()
        info = critic(batch, alpha)
        if index % policy_delay == 0:
            info.update(actor(batch.obs, batch.next_obs, alpha))
            if temperature is not None:
                info.update(temperature(info["train/entropy"]))
        info["train/alpha"] = alpha
        if after is not None:
            after()
        return info

    return step
