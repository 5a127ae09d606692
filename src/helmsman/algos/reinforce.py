"""REINFORCE with a learned value baseline (Williams 1992, "Simple statistical gradient-following
algorithms for connectionist reinforcement learning", Machine Learning 8).

The plain score-function estimator ``grad J = E[grad log pi(a_t|s_t) (G_t - b(s_t))]``: one
gradient step per rollout, no ratio, no clipping. ``G_t`` is the discounted Monte-Carlo return
(:func:`helmsman.returns.discounted_returns`): it stops at terminations and bootstraps from the
value of the true final observation at truncations and at the end of a rollout that cut an
episode. The baseline ``b = V`` is learned by regression on ``G_t``; subtracting it leaves the
gradient unbiased and lowers its variance.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from helmsman import onpolicy
from helmsman.nets import make_adam
from helmsman.onpolicy import ActorCritic, OnPolicyConfig, RolloutBatch, policy_metrics
from helmsman.returns import discounted_returns
from helmsman.runs import TrainResult, build_config, config_from_values

ALGO = "reinforce"


@dataclass(frozen=True)
class REINFORCEConfig(OnPolicyConfig):
    """REINFORCE with a value baseline: every field is a flag of ``helmsman train reinforce``."""

    policy_lr: float = 1e-3
    """Adam learning rate of the policy."""
    value_lr: float = 1e-3
    """Adam learning rate of the value baseline."""
    value_epochs: int = 5
    """Passes over the rollout when fitting the baseline."""
    batch_size: int = 256
    """Transitions per baseline minibatch."""
    norm_adv: bool = True
    """Normalize advantages G - V over the rollout (a per-rollout step size, still unbiased in direction)."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip of the policy step."""


Config = REINFORCEConfig

PRESETS: dict[str, dict[str, Any]] = {
    "mujoco": dict(norm_obs=True),
    "invertedpendulum": dict(norm_obs=True, n_steps=1024, eval_every=5_000),
}


def preset_for(env_id: str) -> str | None:
    return onpolicy.preset_for(env_id, PRESETS)


def make_config(env: str, preset: str | None = "auto", **overrides: Any) -> REINFORCEConfig:
    """A config for ``env``: defaults, then the preset (``"auto"``: by env id), then overrides."""
    return build_config(REINFORCEConfig, ALGO, PRESETS, preset_for(env) if preset == "auto" else preset, env, overrides)


def checks(cfg: REINFORCEConfig) -> list[tuple[bool, str]]:
    return [
        (cfg.policy_lr > 0 and cfg.value_lr > 0, "policy_lr and value_lr must be positive"),
        (cfg.value_epochs >= 1 and cfg.batch_size >= 1, "value_epochs and batch_size must be at least 1"),
        (cfg.max_grad_norm > 0, "max_grad_norm must be positive"),
    ]


def mc_targets(rows: dict[str, torch.Tensor], next_values: torch.Tensor, cfg: REINFORCEConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """``(G - V, G)`` ``[T, N]`` with Monte-Carlo returns ``G``."""
    returns = discounted_returns(rows["reward"], next_values, rows["terminated"], rows["truncated"], cfg.gamma)
    return returns - rows["value"], returns


# -- losses ---------------------------------------------------------------------------------------
def policy_loss(agent: ActorCritic, batch: RolloutBatch, advantage: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``-E[log pi(a|s) (G - b)]``: its gradient is the REINFORCE estimator."""
    dist = agent.actor.dist(batch.obs)
    log_prob = agent.actor.log_prob(dist, batch.sample)
    loss = -(log_prob * advantage).mean()
    log_ratio = (log_prob - batch.log_prob).detach()
    info = {"train/policy_loss": loss.detach(), "train/approx_kl": ((log_ratio.exp() - 1.0) - log_ratio).mean(),
            **policy_metrics(agent.actor, dist)}
    return loss, info


def value_loss(agent: ActorCritic, mb: RolloutBatch) -> torch.Tensor:
    return 0.5 * (agent.value(mb.obs) - mb.returns).square().mean()


# -- update ---------------------------------------------------------------------------------------
@dataclass
class Optimizers:
    policy: torch.optim.Optimizer
    value: torch.optim.Optimizer

    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "value": self.value.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.value.load_state_dict(state["value"])


def make_optimizers(agent: ActorCritic, cfg: REINFORCEConfig) -> Optimizers:
    return Optimizers(make_adam(agent.actor.parameters(), cfg.policy_lr), make_adam(agent.critic.parameters(), cfg.value_lr))


def update(agent: ActorCritic, opt: Optimizers, rollout: RolloutBatch, cfg: REINFORCEConfig,
           progress_remaining: float) -> dict[str, torch.Tensor]:
    """One policy-gradient step on the whole rollout, then the baseline fit."""
    adv = rollout.advantage
    if cfg.norm_adv and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    loss, info = policy_loss(agent, rollout, adv)
    opt.policy.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(agent.actor.parameters(), cfg.max_grad_norm)
    opt.policy.step()

    total, n = torch.zeros((), device=rollout.obs.device), 0
    for _ in range(cfg.value_epochs):
        for mb in rollout.minibatches(cfg.batch_size):
            v_loss = value_loss(agent, mb)
            opt.value.zero_grad(set_to_none=True)
            v_loss.backward()
            opt.value.step()
            total, n = total + v_loss.detach(), n + 1
    info["train/value_loss"] = total / n
    return info


ALGORITHM = onpolicy.OnPolicyAlgorithm(ALGO, make_optimizers, update, targets=mc_targets, checks=checks)


# -- training and loading -------------------------------------------------------------------------
def default_run_dir(cfg: REINFORCEConfig) -> str:
    return onpolicy.default_run_dir(cfg, ALGO)


def train(cfg: REINFORCEConfig, resume: bool = False, stop_at: int | None = None) -> TrainResult:
    """Train REINFORCE as ``cfg`` says (see :func:`helmsman.onpolicy.train`)."""
    return onpolicy.train(cfg, ALGORITHM, resume, stop_at)


def policy_from_checkpoint(ckpt: dict, source: str | Path = "checkpoint") -> Any:
    """The policy stored in a loaded REINFORCE checkpoint, observation normalization included."""
    return onpolicy.policy_from_checkpoint(ckpt, REINFORCEConfig, ALGO, source)


def config_from_run(run_dir: str | Path, **overrides: Any) -> REINFORCEConfig:
    """The config a run folder was started with, with ``overrides`` (say, more ``steps``)."""
    return config_from_values(REINFORCEConfig, ALGO, run_dir, overrides)
