"""Proximal Policy Optimization with the clipped surrogate (Schulman et al. 2017, arXiv 1707.06347).

The score-function gradient ``E[grad log pi(a|s) A(s, a)]``, taken for several epochs of
minibatches on one rollout; the clipped ratio keeps the new policy near the one that collected it:

    L = E[min(r A, clip(r, 1 - eps, 1 + eps) A)],   r = pi(a|s) / pi_old(a|s)

The details that matter (Engstrom et al. 2020, arXiv 2005.12729; Huang et al. 2022, "The 37
implementation details of PPO"):

- GAE(lambda) advantages over ``[T, N]``, cut at terminations and truncations alike, bootstrapped
  from ``V(true final obs)`` at truncations (:mod:`helmsman.core.returns`); advantages
  normalized per minibatch.
- The ratio is of the stored sample: the *unclipped* Gaussian sample (the env got it clipped), for
  ``--squash`` the pre-tanh ``u``, for ``--dist beta`` the Beta's ``x`` in ``(0, 1)``, so the ratio
  is exact. On the first minibatch of an update it is 1 up to float32 rounding, about 1e-6 (the same
  parameters score the same samples; the collection pass and the minibatch pass differ only in
  matmul batch shapes).
- Optional value clipping, an entropy bonus, global gradient-norm clipping, Adam with ``eps=1e-5``,
  linear learning-rate annealing (``--lr-schedule``, :mod:`helmsman.core.schedules`; the clip
  range and the entropy weight have schedules too), and an optional early stop of the epochs once
  the approximate KL ``E[(r - 1) - log r]`` (Schulman's k3 estimator) passes ``target_kl``.
- Optional recurrent policy and value network (``--recurrent lstm|gru``,
  :mod:`helmsman.training.recurrent`): the loss reads minibatches of whole sequences replayed from
  the states the rollout stored, through the agent's ``policy_dist`` and ``batch_value``.
- Optional CAPS (:mod:`helmsman.training.caps`) on the policy's mean action, per minibatch; its
  ``caps_sigma`` is in raw observation units also under ``norm_obs``
  (:func:`helmsman.training.caps.caps_sigma`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, ClassVar, Literal, cast

import torch

from helmsman.core.distributions import SquashedGaussian
from helmsman.core.optim import Optimizers, make_adam, optimizer_step
from helmsman.core.schedules import factor
from helmsman.training import onpolicy
from helmsman.training.caps import ADVANTAGE_ACTOR_WEIGHT, CapsSettings, with_caps
from helmsman.training.onpolicy import (
    ActorCritic,
    OnPolicyAlgorithm,
    OnPolicyConfig,
    RolloutBatch,
    policy_metrics,
)
from helmsman.training.recurrent import RecurrentRollout, RecurrentSettings, make_agent, make_policy
from helmsman.training.registry import AlgorithmSpec


@dataclass(frozen=True)
class PPOConfig(RecurrentSettings, CapsSettings, OnPolicyConfig):
    """PPO: every field is a flag of ``helmsman train ppo``."""

    label = "PPO"
    pixel_networks = True
    renamed = {"learning_rate": "lr"}
    aliases = {"anneal_lr": ("lr_schedule", {True: "linear", False: "constant"})}
    caps_default: ClassVar[float] = ADVANTAGE_ACTOR_WEIGHT

    lr: float = 3e-4
    """Adam learning rate of policy and value network (one optimizer, as in CleanRL; was
    --learning-rate)."""
    lr_schedule: Literal["constant", "linear", "cosine"] = "linear"
    """Learning rate over the run: constant, linear (to 0) or cosine (to 0), by env steps done /
    total steps (--anneal-lr is linear, --no-anneal-lr constant)."""
    n_epochs: int = 10
    """Passes over each rollout."""
    batch_size: int = 64
    """Transitions per minibatch."""
    clip_coef: float = 0.2
    """Clip range eps of the probability ratio."""
    clip_schedule: Literal["constant", "linear", "cosine"] = "constant"
    """Clip range over the run, as --lr-schedule (SB3's clip_range schedule; the value clip
    too)."""
    clip_value: bool = False
    """Clip the value update to +-clip_coef around the old value (PPO2 style)."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus."""
    ent_coef_schedule: Literal["constant", "linear", "cosine"] = "constant"
    """Entropy weight over the run, as --lr-schedule."""
    vf_coef: float = 0.5
    """Weight of the value loss, a plain mean squared error (SB3 / RL Zoo convention)."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    norm_adv: bool = True
    """Normalize advantages per minibatch."""
    target_kl: float | None = None
    """Stop the epochs early once the approximate KL exceeds this (unset: never)."""

    @property
    def anneal_lr(self) -> bool:
        """The old spelling of ``lr_schedule == 'linear'`` (runs before schedules stored it)."""
        return self.lr_schedule == "linear"

    def scheduled(self, remaining: float) -> PPOConfig:
        """This config with ``clip_coef`` and ``ent_coef`` at their schedules' values with
        ``remaining`` of the run ahead (itself when both are constant, so nothing moves)."""
        if self.clip_schedule == self.ent_coef_schedule == "constant":
            return self
        return replace(self, clip_coef=self.clip_coef * factor(self.clip_schedule, remaining),
                       ent_coef=self.ent_coef * factor(self.ent_coef_schedule, remaining))

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (self.lr > 0, "lr must be positive"),
            (self.n_epochs >= 1, "n_epochs must be at least 1"),
            (self.batch_size >= 1, "batch_size must be at least 1"),
            (self.clip_coef > 0, "clip_coef must be positive"),
            (self.max_grad_norm > 0, "max_grad_norm must be positive"),
            (self.target_kl is None or self.target_kl > 0, "target_kl must be positive"),
        ]


# Only the values that differ from the defaults above.
PRESETS: dict[str, dict[str, Any]] = {
    # MuJoCo (RL Zoo / CleanRL): n_steps 2048, batch 64, 10 epochs, lr 3e-4 annealed, gamma 0.99,
    # lambda 0.95, clip 0.2, observation and reward normalization.
    "mujoco": dict(norm_obs=True, norm_reward=True),
    # InvertedPendulum is solved quickly; shorter rollouts give ~5x more updates in 100k steps.
    "invertedpendulum": dict(norm_obs=True, norm_reward=True, n_steps=512, eval_every=5_000),
}


# -- losses ---------------------------------------------------------------------------------------
def ppo_loss(
    agent: ActorCritic, mb: RolloutBatch, cfg: PPOConfig
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``-L_clip + vf_coef * L_V - ent_coef * H`` on one minibatch, with its metrics."""
    dist: Any = agent.policy_dist(mb)  # the actor's own kind (mypy pairs no union)
    new_log_prob = agent.actor.log_prob(dist, mb.sample)  # [B]
    log_ratio = new_log_prob - mb.log_prob
    ratio = log_ratio.exp()
    adv = mb.advantage
    if cfg.norm_adv and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    policy_loss = torch.maximum(
        -adv * ratio, -adv * ratio.clamp(1.0 - cfg.clip_coef, 1.0 + cfg.clip_coef)
    ).mean()

    value = agent.batch_value(mb)
    if cfg.clip_value:
        clipped = mb.value + (value - mb.value).clamp(-cfg.clip_coef, cfg.clip_coef)
        value_loss = torch.maximum(
            (value - mb.returns).square(), (clipped - mb.returns).square()
        ).mean()
    else:
        # A plain MSE, no 1/2 (SB3's convention; CleanRL's 1/2 halves the value weight at equal
        # vf_coef, which cost HalfCheetah-v5 half its return at 200k steps: benchmarks/RESULTS.md).
        value_loss = (value - mb.returns).square().mean()

    # The Gaussian's and the Beta's entropies are analytic; the squashed Gaussian has none, so its
    # entropy is estimated by -log pi of the stored samples (as SB3 does).
    entropy = (
        -new_log_prob.mean()
        if isinstance(dist, SquashedGaussian)
        else agent.actor.base_dist(dist).entropy().mean()
    )
    loss = policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * entropy
    with torch.no_grad():
        info = {
            "train/policy_loss": policy_loss.detach(),
            "train/value_loss": value_loss.detach(),
            "train/approx_kl": ((ratio - 1.0) - log_ratio).mean(),
            "train/clip_fraction": ((ratio - 1.0).abs() > cfg.clip_coef).float().mean(),
            "train/ratio_max_dev": (ratio - 1.0).abs().max(),
            **policy_metrics(agent.actor, dist),
        }
    return with_caps(
        (loss, info),
        lambda o: mean_action(agent, o),
        mb.obs,
        cast(torch.Tensor, mb.next_obs),  # a rollout's batches carry it
        cfg,
        agent.actor.obs_norm,
    )


def mean_action(agent: ActorCritic, obs: torch.Tensor) -> torch.Tensor:
    """The deterministic action on ``[-1, 1]`` (the mean, clipped or squashed) at normalized
    ``obs``:
    what CAPS regularizes, as the paper does for a stochastic policy."""
    actor = agent.actor
    dist: Any = actor.dist(obs)  # the actor's own kind (mypy pairs no union)
    return actor.to_unit(actor.base_dist(dist).mean)


# -- update ---------------------------------------------------------------------------------------
def make_optimizers(agent: ActorCritic, cfg: PPOConfig) -> Optimizers:
    """One Adam for policy and value network, as in CleanRL."""
    return Optimizers(model=make_adam(agent.parameters(), cfg.lr, eps=1e-5))


def update(agent: ActorCritic, opt: Optimizers, rollout: RolloutBatch, cfg: PPOConfig,
           progress_remaining: float) -> dict[str, torch.Tensor]:
    """``n_epochs`` passes of minibatch steps on one rollout; returns the means of their metrics.
    The loop has set the learning rate by ``lr_schedule``; the clip range and the entropy weight
    follow theirs here (:meth:`PPOConfig.scheduled`)."""
    lr = opt["model"].param_groups[0]["lr"]
    cfg = cfg.scheduled(progress_remaining)
    sums: dict[str, torch.Tensor] = {}
    n, epochs = 0, 0
    for _ in range(cfg.n_epochs):
        epochs += 1
        for mb in rollout.minibatches(cfg.batch_size):
            loss, info = ppo_loss(agent, mb, cfg)
            optimizer_step(opt["model"], loss, agent.parameters(), cfg.max_grad_norm)
            for k, v in info.items():
                sums[k] = sums[k] + v if k in sums else v
            n += 1
        # one host sync per epoch, only when the early stop is asked for
        if cfg.target_kl is not None and float(info["train/approx_kl"]) > cfg.target_kl:
            break
    metrics = {k: v / n for k, v in sums.items()}
    device = rollout.obs.device
    metrics["train/epochs"] = torch.tensor(float(epochs), device=device)
    metrics["train/learning_rate"] = torch.tensor(lr, device=device)
    return metrics


def build(cfg: PPOConfig, obs_dim: int, action_dim: int, low: Any, high: Any,
          device: torch.device) -> OnPolicyAlgorithm:
    """The on-policy loop's :class:`ActorCritic`, or with ``--recurrent`` the recurrent agent and
    its rollout (:mod:`helmsman.training.recurrent`)."""
    if cfg.recurrent == "none":
        return onpolicy.builder(make_optimizers, update)(cfg, obs_dim, action_dim, low, high,
                                                         device)
    # the loop and the loss call the agent's interface (value, policy_dist, batch_value), which
    # the recurrent agent has for its own rollout and sequences
    agent = cast(ActorCritic, make_agent(obs_dim, action_dim, low, high, cfg).to(device))
    return OnPolicyAlgorithm(agent, make_optimizers(agent, cfg), update,
                             rollout=RecurrentRollout.of)


SPEC = AlgorithmSpec(
    name="ppo",
    summary="PPO: clipped surrogate, GAE, parallel envs, observation and reward normalization",
    config=PPOConfig,
    loop="on-policy",
    build=build,
    make_policy=make_policy,
    presets=PRESETS,
)
