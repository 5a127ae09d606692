"""Trust Region Policy Optimization (Schulman et al. 2015, arXiv 1502.05477).

Maximise the surrogate ``L(theta) = E[pi_theta(a|s) / pi_old(a|s) A]`` subject to
``E[KL(pi_old || pi_theta)] <= max_kl``:

1. ``g = grad L`` at ``theta_old``; the natural-gradient direction ``x = F^-1 g`` by
   :func:`conjugate_gradient` on Fisher-vector products ``F v = grad (grad KL . v) + damping v``,
   with the *analytic* KL of the policy's distribution (:meth:`DiagGaussian.kl`; tanh is a
   bijection, so the squashed policy's KL is that of its Gaussian; :meth:`Beta.kl` for ``--dist
   beta``).
2. The step ``sqrt(2 max_kl / x^T F x) x`` reaches the KL bound under the quadratic model.
3. :func:`line_search` backtracks from it and accepts the first step that improves the surrogate
   *and* whose measured KL is within ``max_kl``; if none does, the old parameters are kept.
4. The value function is fitted separately, by Adam on minibatches (as in sb3-contrib).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from helmsman.core.distributions import Beta, DiagGaussian
from helmsman.core.optim import Optimizers, make_adam
from helmsman.training import onpolicy
from helmsman.training.onpolicy import ActorCritic, OnPolicyConfig, RolloutBatch, policy_metrics
from helmsman.training.registry import AlgorithmSpec


@dataclass(frozen=True)
class TRPOConfig(OnPolicyConfig):
    """TRPO: every field is a flag of ``helmsman train trpo``."""

    label = "TRPO"
    pixel_networks = True
    renamed = {"value_lr": "critic_lr"}

    max_kl: float = 0.01
    """Trust-region radius: the bound on the mean KL(old || new) of a policy step."""
    cg_iters: int = 15
    """Conjugate-gradient iterations for F^-1 g."""
    cg_damping: float = 0.1
    """Damping added to the Fisher-vector product (F + damping I)."""
    backtrack_coef: float = 0.8
    """Line-search shrink factor of the step."""
    backtrack_iters: int = 10
    """Line-search tries before keeping the old parameters."""
    critic_lr: float = 1e-3
    """Adam learning rate of the value network (was --value-lr)."""
    value_epochs: int = 10
    """Passes over the rollout when fitting the value network."""
    batch_size: int = 128
    """Transitions per value minibatch."""
    norm_adv: bool = True
    """Normalize advantages over the rollout."""

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (self.max_kl > 0, "max_kl must be positive"),
            (self.cg_iters >= 1, "cg_iters must be at least 1"),
            (self.cg_damping >= 0, "cg_damping must be non-negative"),
            (0 < self.backtrack_coef < 1, "backtrack_coef must lie in (0, 1)"),
            (self.backtrack_iters >= 1, "backtrack_iters must be at least 1"),
            (self.critic_lr > 0, "critic_lr must be positive"),
            (
                self.value_epochs >= 1 and self.batch_size >= 1,
                "value_epochs and batch_size must be at least 1",
            ),
        ]


# sb3-contrib's defaults (lr 1e-3, n_steps 2048, batch 128, cg 15 steps, damping 0.1, line search
# 0.8 x 10, 10 critic epochs, lambda 0.95, target KL 0.01), with RL Zoo's normalization on MuJoCo.
PRESETS: dict[str, dict[str, Any]] = {
    "mujoco": dict(norm_obs=True, norm_reward=True),
    "invertedpendulum": dict(norm_obs=True, norm_reward=True, n_steps=1024, eval_every=5_000),
}


# -- pure pieces ----------------------------------------------------------------------------------
def conjugate_gradient(avp: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor,
                       iters: int = 15, tol: float = 1e-10) -> torch.Tensor:
    """Approximately solve ``A x = b`` for symmetric positive-definite ``A`` given only ``v -> A
    v``.

    ``b: [P]``; returns ``x: [P]``. Exact in at most ``P`` iterations in exact arithmetic; stops
    early once the squared residual falls below ``tol``.
    """
    x = torch.zeros_like(b)
    r = b.clone()  # residual b - A x, with x = 0
    p = r.clone()
    rr = r.dot(r)
    for _ in range(iters):
        if rr <= tol:
            break
        ap = avp(p)
        alpha = rr / p.dot(ap)
        x += alpha * p
        r -= alpha * ap
        rr_new = r.dot(r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def line_search(
    evaluate: Callable[[torch.Tensor], tuple[float, float]],
    old_params: torch.Tensor,
    full_step: torch.Tensor,
    old_surrogate: float,
    max_kl: float,
    backtrack_coef: float = 0.8,
    backtrack_iters: int = 10,
) -> tuple[torch.Tensor, bool, float]:
    """Backtracking search along ``full_step`` from ``old_params``.

    ``evaluate(params) -> (surrogate, kl)`` at candidate parameters. Tries ``old + c^k full_step``
    for ``k = 0, 1, ...`` and accepts the first that improves the surrogate (``> old_surrogate``)
    with ``kl <= max_kl``. Returns ``(params, accepted, step_fraction)``; with no acceptable step,
    ``(old_params, False, 0.0)``.
    """
    fraction = 1.0
    for _ in range(backtrack_iters):
        candidate = old_params + fraction * full_step
        surrogate, kl = evaluate(candidate)
        if surrogate > old_surrogate and kl <= max_kl:
            return candidate, True, fraction
        fraction *= backtrack_coef
    return old_params, False, 0.0


# -- losses ---------------------------------------------------------------------------------------
def surrogate(agent: ActorCritic, batch: RolloutBatch, advantage: torch.Tensor) -> torch.Tensor:
    """``E[exp(log pi(a|s) - log pi_old(a|s)) A]`` (to maximise)."""
    dist: Any = agent.actor.dist(batch.obs)  # the actor's own kind (mypy pairs no union)
    return ((agent.actor.log_prob(dist, batch.sample) - batch.log_prob).exp() * advantage).mean()


def mean_kl(agent: ActorCritic, batch: RolloutBatch, old: DiagGaussian | Beta) -> torch.Tensor:
    """Analytic ``E[KL(pi_old || pi)]``: of the Gaussians (under tanh, too) or of the Betas. ``old``
    is the policy's :meth:`base_dist` on ``batch.obs`` before the step, detached."""
    dist: Any = agent.actor.dist(batch.obs)  # the actor's own kind (mypy pairs no union)
    new: Any = agent.actor.base_dist(dist)
    return old.kl(new).mean()


def value_loss(
    agent: ActorCritic, mb: RolloutBatch
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``1/2 E[(V(s) - G)^2]``."""
    loss = 0.5 * (agent.value(mb.obs) - mb.returns).square().mean()
    return loss, {"train/value_loss": loss.detach()}


# -- update ---------------------------------------------------------------------------------------
def flat(tensors: Sequence[torch.Tensor]) -> torch.Tensor:
    """``tensors`` as one vector, each in its logical (row-major) order whatever its memory
    layout: torch's ``parameters_to_vector`` views each, which fails on an image encoder's
    channels-last convolution weights."""
    return torch.cat([t.reshape(-1) for t in tensors])


@torch.no_grad()
def assign_(params: Sequence[torch.Tensor], vector: torch.Tensor) -> None:
    """Copy a flat ``vector`` into ``params`` in place. torch's ``vector_to_parameters`` instead
    makes each parameter a view into the vector, at an offset that leaves it unaligned; MKL's
    products then differ in the last bit from those of the same values in their own (aligned)
    storage, which a resumed run's loaded parameters have, so the resume was inexact."""
    for p, chunk in zip(params, vector.split([p.numel() for p in params]), strict=True):
        p.copy_(chunk.view_as(p))


def policy_step(
    agent: ActorCritic, batch: RolloutBatch, cfg: TRPOConfig
) -> dict[str, torch.Tensor]:
    """One trust-region step of the policy on ``batch``; returns its metrics."""
    actor = agent.actor
    params = [p for p in actor.parameters() if p.requires_grad]
    adv = batch.advantage
    if cfg.norm_adv and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    with torch.no_grad():  # its tensors carry no graph: the KL's gradient is the new policy's
        dist: Any = actor.dist(batch.obs)  # the actor's own kind (mypy pairs no union)
        old = actor.base_dist(dist)

    loss = surrogate(agent, batch, adv)
    grad = flat(torch.autograd.grad(loss, params))

    def fisher_vector(v: torch.Tensor) -> torch.Tensor:
        kl = mean_kl(agent, batch, old)
        g_kl = flat(torch.autograd.grad(kl, params, create_graph=True))
        return flat(torch.autograd.grad(g_kl.dot(v), params)) + cfg.cg_damping * v

    direction = conjugate_gradient(fisher_vector, grad, cfg.cg_iters)
    shs = direction.dot(fisher_vector(direction))
    full_step = torch.sqrt(2.0 * cfg.max_kl / shs.clamp_min(1e-12)) * direction
    old_params = flat(params).detach()

    @torch.no_grad()
    def evaluate(candidate: torch.Tensor) -> tuple[float, float]:
        assign_(params, candidate)
        return float(surrogate(agent, batch, adv)), float(mean_kl(agent, batch, old))

    new_params, accepted, fraction = line_search(
        evaluate,
        old_params,
        full_step,
        float(loss.detach()),
        cfg.max_kl,
        cfg.backtrack_coef,
        cfg.backtrack_iters,
    )
    with torch.no_grad():
        assign_(params, new_params)
        dist = actor.dist(batch.obs)
        new_log_prob = actor.log_prob(dist, batch.sample)
        log_ratio = new_log_prob - batch.log_prob
        ratio = log_ratio.exp()
        return {
            "train/policy_loss": -surrogate(agent, batch, adv),
            "train/kl": mean_kl(agent, batch, old),
            "train/approx_kl": ((ratio - 1.0) - log_ratio).mean(),
            "train/clip_fraction": ((ratio - 1.0).abs() > 0.2).float().mean(),
            "train/step_accepted": torch.tensor(float(accepted), device=batch.obs.device),
            "train/step_fraction": torch.tensor(fraction, device=batch.obs.device),
            **policy_metrics(actor, dist),
        }


def make_optimizers(agent: ActorCritic, cfg: TRPOConfig) -> Optimizers:
    """Adam for the value network only: the policy moves by the trust-region step."""
    return Optimizers(critic=make_adam(agent.critic.parameters(), cfg.critic_lr))


def update(agent: ActorCritic, opt: Optimizers, rollout: RolloutBatch, cfg: TRPOConfig,
           progress_remaining: float) -> dict[str, torch.Tensor]:
    """The policy step, then ``value_epochs`` of minibatch Adam on the value network."""
    info = policy_step(agent, rollout, cfg)
    info["train/value_loss"] = onpolicy.fit_value(
        agent, opt["critic"], rollout, cfg.value_epochs, cfg.batch_size, value_loss
    )
    return info


SPEC = AlgorithmSpec(
    name="trpo",
    summary="TRPO: natural-gradient step in a KL trust region (conjugate gradient, line search)",
    config=TRPOConfig,
    loop="on-policy",
    build=onpolicy.builder(make_optimizers, update),
    make_policy=onpolicy.make_actor,
    presets=PRESETS,
)
