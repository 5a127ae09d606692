"""Advantage Actor-Critic, the synchronous A2C of Mnih et al. 2016 ("Asynchronous methods for deep
reinforcement learning", arXiv 1602.01783) as OpenAI Baselines and Stable-Baselines3 run it.

One gradient step per short rollout (5 steps per env), on the whole rollout, of

    L = -E[log pi(a|s) A] + vf_coef E[(V(s) - R)^2] - ent_coef H

with the advantages ``A`` and returns ``R`` of GAE (:mod:`helmsman.core.returns`; ``gae_lambda`` 1
gives the n-step returns of the paper, bootstrapped from ``V`` at the rollout's end and from
``V(true final obs)`` at truncations, cut at terminations). The defaults are SB3's, so a run
compares with SB3's ``A2C("MlpPolicy", env)``: ``n_steps`` 5, RMSprop (``alpha`` 0.99, ``eps``
1e-5, lr 7e-4), ``gae_lambda`` 1, ``ent_coef`` 0, ``vf_coef`` 0.5, gradient-norm clip 0.5, no
advantage normalization, separate 64x64 tanh policy and value networks with orthogonal weights and
a state-independent log-std starting at 0. Unlike PPO there is no ratio: the rollout was collected
by the very parameters that take the step, so the plain score-function gradient is unbiased.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from helmsman.core.distributions import SquashedGaussian
from helmsman.core.optim import Optimizers, make_adam, optimizer_step
from helmsman.training import onpolicy
from helmsman.training.onpolicy import ActorCritic, OnPolicyConfig, RolloutBatch, policy_metrics
from helmsman.training.registry import AlgorithmSpec


@dataclass(frozen=True)
class A2CConfig(OnPolicyConfig):
    """A2C: every field is a flag of ``helmsman train a2c`` (defaults: Stable-Baselines3's)."""

    label = "A2C"
    pixel_networks = True

    n_steps: int = 5
    """Steps per env per rollout: a rollout holds n_steps * num_envs transitions, one gradient
    step each."""
    gae_lambda: float = 1.0
    """GAE lambda (1 = the n-step returns of A2C, bootstrapped from V at the rollout's end)."""
    lr: float = 7e-4
    """Learning rate of the one optimizer of policy and value network."""
    use_rms_prop: bool = True
    """RMSprop (alpha 0.99, eps rms_prop_eps) as SB3 and the paper; --no-use-rms-prop: Adam."""
    rms_prop_eps: float = 1e-5
    """RMSprop's epsilon (also Adam's under --no-use-rms-prop)."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the value loss, a plain mean squared error."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    norm_adv: bool = False
    """Normalize advantages over the rollout (SB3's normalize_advantage)."""

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (self.lr > 0, "lr must be positive"),
            (self.rms_prop_eps > 0, "rms_prop_eps must be positive"),
            (self.max_grad_norm > 0, "max_grad_norm must be positive"),
            (self.vf_coef >= 0 and self.ent_coef >= 0, "vf_coef and ent_coef must be 0 or more"),
        ]


# -- losses ---------------------------------------------------------------------------------------
def a2c_loss(
    agent: ActorCritic, batch: RolloutBatch, cfg: A2CConfig
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``-E[log pi A] + vf_coef * E[(V - R)^2] - ent_coef * H`` on the whole rollout."""
    dist: Any = agent.actor.dist(batch.obs)  # the actor's own kind (mypy pairs no union)
    log_prob = agent.actor.log_prob(dist, batch.sample)  # [B]
    adv = batch.advantage
    if cfg.norm_adv and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    policy_loss = -(adv * log_prob).mean()
    value_loss = (agent.value(batch.obs) - batch.returns).square().mean()
    # The squashed Gaussian has no analytic entropy: -log pi of the samples estimates it (as SB3).
    entropy = (
        -log_prob.mean()
        if isinstance(dist, SquashedGaussian)
        else agent.actor.base_dist(dist).entropy().mean()
    )
    loss = policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * entropy
    with torch.no_grad():
        log_ratio = log_prob - batch.log_prob  # 0 up to rounding: the same parameters collected
        info = {
            "train/policy_loss": policy_loss.detach(),
            "train/value_loss": value_loss.detach(),
            "train/approx_kl": ((log_ratio.exp() - 1.0) - log_ratio).mean(),
            **policy_metrics(agent.actor, dist),
        }
    return loss, info


# -- update ---------------------------------------------------------------------------------------
def make_optimizers(agent: ActorCritic, cfg: A2CConfig) -> Optimizers:
    """One optimizer for policy and value network: RMSprop as SB3 (``alpha`` 0.99, no momentum),
    or Adam."""
    if not cfg.use_rms_prop:
        return Optimizers(model=make_adam(agent.parameters(), cfg.lr, eps=cfg.rms_prop_eps))
    return Optimizers(model=torch.optim.RMSprop(agent.parameters(), lr=cfg.lr, alpha=0.99,
                                                eps=cfg.rms_prop_eps))


def update(agent: ActorCritic, opt: Optimizers, rollout: RolloutBatch, cfg: A2CConfig,
           progress_remaining: float) -> dict[str, torch.Tensor]:
    """One gradient step on the whole rollout (the loop has set the learning rate by
    ``lr_schedule``)."""
    loss, info = a2c_loss(agent, rollout, cfg)
    optimizer_step(opt["model"], loss, agent.parameters(), cfg.max_grad_norm)
    info["train/learning_rate"] = torch.tensor(
        opt["model"].param_groups[0]["lr"], device=rollout.obs.device
    )
    return info


PRESETS: dict[str, dict[str, Any]] = {}
"""None: the defaults are Stable-Baselines3's, so a run compares with SB3's A2C as it stands."""

SPEC = AlgorithmSpec(
    name="a2c",
    summary="A2C: one gradient step per 5-step rollout, RMSprop, n-step returns (SB3's defaults)",
    config=A2CConfig,
    loop="on-policy",
    build=onpolicy.builder(make_optimizers, update),
    make_policy=onpolicy.make_actor,
    presets=PRESETS,
)
