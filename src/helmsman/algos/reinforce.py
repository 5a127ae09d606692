"""REINFORCE with a learned value baseline (Williams 1992, "Simple statistical gradient-following
algorithms for connectionist reinforcement learning", Machine Learning 8).

The plain score-function estimator ``grad J = E[grad log pi(a_t|s_t) (G_t - b(s_t))]``: one
gradient step per rollout, no ratio, no clipping. ``G_t`` is the discounted Monte-Carlo return
(:func:`helmsman.core.returns.discounted_returns`): it stops at terminations and bootstraps from the
value of the true final observation at truncations and at the end of a rollout that cut an
episode. The baseline ``b = V`` is learned by regression on ``G_t``; subtracting it leaves the
gradient unbiased and lowers its variance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from helmsman.core.optim import Optimizers, make_adam, optimizer_step
from helmsman.core.returns import discounted_returns
from helmsman.training import onpolicy
from helmsman.training.onpolicy import ActorCritic, OnPolicyConfig, RolloutBatch, policy_metrics
from helmsman.training.registry import AlgorithmSpec


@dataclass(frozen=True)
class REINFORCEConfig(OnPolicyConfig):
    """REINFORCE with a value baseline: every field is a flag of ``helmsman train reinforce``."""

    label = "REINFORCE"
    pixel_networks = True
    renamed = {"policy_lr": "actor_lr", "value_lr": "critic_lr"}

    actor_lr: float = 1e-3
    """Adam learning rate of the policy (was --policy-lr)."""
    critic_lr: float = 1e-3
    """Adam learning rate of the value baseline (was --value-lr)."""
    value_epochs: int = 5
    """Passes over the rollout when fitting the baseline."""
    batch_size: int = 256
    """Transitions per baseline minibatch."""
    norm_adv: bool = True
    """Normalize advantages G - V over the rollout (a per-rollout step size, still unbiased in
    direction)."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip of the policy step."""

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (self.actor_lr > 0 and self.critic_lr > 0, "actor_lr and critic_lr must be positive"),
            (
                self.value_epochs >= 1 and self.batch_size >= 1,
                "value_epochs and batch_size must be at least 1",
            ),
            (self.max_grad_norm > 0, "max_grad_norm must be positive"),
        ]


PRESETS: dict[str, dict[str, Any]] = {
    "mujoco": dict(norm_obs=True),
    "invertedpendulum": dict(norm_obs=True, n_steps=1024, eval_every=5_000),
}


def mc_targets(
    rows: dict[str, torch.Tensor], next_values: torch.Tensor, cfg: REINFORCEConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(G - V, G)`` ``[T, N]`` with Monte-Carlo returns ``G``."""
    returns = discounted_returns(
        rows["reward"], next_values, rows["terminated"], rows["truncated"], cfg.gamma
    )
    return returns - rows["value"], returns


# -- losses ---------------------------------------------------------------------------------------
def policy_loss(
    agent: ActorCritic, batch: RolloutBatch, advantage: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``-E[log pi(a|s) (G - b)]``: its gradient is the REINFORCE estimator."""
    dist: Any = agent.actor.dist(batch.obs)  # the actor's own kind (mypy pairs no union)
    log_prob = agent.actor.log_prob(dist, batch.sample)
    loss = -(log_prob * advantage).mean()
    log_ratio = (log_prob - batch.log_prob).detach()
    info = {
        "train/policy_loss": loss.detach(),
        "train/approx_kl": ((log_ratio.exp() - 1.0) - log_ratio).mean(),
        **policy_metrics(agent.actor, dist),
    }
    return loss, info


def value_loss(
    agent: ActorCritic, mb: RolloutBatch
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``1/2 E[(V(s) - G)^2]``: the baseline's regression on the returns."""
    loss = 0.5 * (agent.value(mb.obs) - mb.returns).square().mean()
    return loss, {"train/value_loss": loss.detach()}


# -- update ---------------------------------------------------------------------------------------
def make_optimizers(agent: ActorCritic, cfg: REINFORCEConfig) -> Optimizers:
    return Optimizers(policy=make_adam(agent.actor.parameters(), cfg.actor_lr),
                      value=make_adam(agent.critic.parameters(), cfg.critic_lr))


def update(agent: ActorCritic, opt: Optimizers, rollout: RolloutBatch, cfg: REINFORCEConfig,
           progress_remaining: float) -> dict[str, torch.Tensor]:
    """One policy-gradient step on the whole rollout, then the baseline fit."""
    adv = rollout.advantage
    if cfg.norm_adv and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    loss, info = policy_loss(agent, rollout, adv)
    optimizer_step(opt["policy"], loss, agent.actor.parameters(), cfg.max_grad_norm)
    info["train/value_loss"] = onpolicy.fit_value(
        agent, opt["value"], rollout, cfg.value_epochs, cfg.batch_size, value_loss
    )
    return info


SPEC = AlgorithmSpec(
    name="reinforce",
    summary="REINFORCE with a learned value baseline: the plain score-function gradient",
    config=REINFORCEConfig,
    loop="on-policy",
    build=onpolicy.builder(make_optimizers, update, targets=mc_targets),
    make_policy=onpolicy.make_actor,
    presets=PRESETS,
)
