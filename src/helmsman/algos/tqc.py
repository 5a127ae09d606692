"""TQC: Truncated Quantile Critics (Kuznetsov et al. 2020, arXiv 2005.04269).

SAC's actor and learned temperature over an ensemble of ``n_critics`` distributional critics,
each predicting ``n_quantiles`` quantiles of the return at the fractions ``tau_m = (2m - 1) /
(2M)`` (QR-DQN's, Dabney et al. 2018). Overestimation is controlled by truncating the pooled
target distribution instead of taking a minimum. The details that matter:

- The critics are one :class:`~helmsman.core.nets.CriticEnsemble` with ``out_dim = n_quantiles``
  (one batched matmul per layer, ``[n, B, M]``) and its Polyak-averaged target.
- The target (:func:`truncated_atoms`) pools the ``n * M`` target atoms at ``(s', a')``, sorts
  them, drops the largest ``top_quantiles_to_drop_per_net * n_critics``, and subtracts
  ``alpha log pi(a'|s')`` from each: ``y = r + gamma (1 - terminated) (z_(k) - alpha log pi)``.
  Every critic regresses on the same truncated atoms; truncation bootstraps, termination not.
- The loss is the quantile Huber loss (:func:`quantile_huber_loss`, kappa = 1) averaged over
  critics, quantiles, target atoms and the batch, as the authors' code does.
- The actor maximises the mean of all quantiles of all critics minus ``alpha log pi``, with the
  critics' parameters detached (no gradient on them); the temperature is learned as in SAC.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from helmsman.algos import maxent
from helmsman.algos.maxent import (
    MaxEntropyConfig,
    log_alpha_parameter,
)
from helmsman.core.buffers import Batch, continuation
from helmsman.core.nets import CriticEnsemble, EncoderFactory, SquashedGaussianActor
from helmsman.core.optim import polyak_
from helmsman.training.networks import network
from helmsman.training.offpolicy import OffPolicyAlgorithm, tau_check
from helmsman.training.pixels import actor_and_critic, actor_encoder, encoded_once, pixel_encoder
from helmsman.training.registry import AlgorithmSpec
from helmsman.training.update import CriticLoss, QObjective, UpdateDefinition


@dataclass(frozen=True)
class TQCConfig(MaxEntropyConfig):
    """TQC: every field is a flag of ``helmsman train tqc`` (``hidden`` is the actor's)."""

    label = "TQC"
    pixel_networks = True

    tau: float = 0.005
    """Polyak step of the target critics towards the online ones (1 = hard copy)."""

    n_critics: int = 2
    """Distributional critics in the ensemble; the target pools their atoms (no minimum)."""
    n_quantiles: int = 25
    """Quantiles each critic predicts."""
    top_quantiles_to_drop_per_net: int = 2
    """Target atoms dropped per critic: the largest d * n_critics of the pooled ones."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of each critic (sb3-contrib's; the paper's are 512, 512, 512)."""

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            tau_check(self.tau),
            (self.n_quantiles >= 1, "n_quantiles must be at least 1"),
            (
                0 <= self.top_quantiles_to_drop_per_net < self.n_quantiles,
                "top_quantiles_to_drop_per_net must lie in [0, n_quantiles)",
            ),
            (
                len(self.critic_hidden) >= 1 and min(self.critic_hidden) >= 1,
                "critic_hidden needs at least one positive width",
            ),
        ]


# Per-environment presets: only the values the field tunes differently from the defaults. The
# defaults are sb3-contrib's TQC (two 256x256 critics of 25 quantiles, 2 atoms dropped per
# critic); the paper's five 3x512 critics, far dearer per update on a CPU, are one preset away.
PRESETS: dict[str, dict[str, Any]] = {
    # Pendulum is short-horizon and cheap: a higher learning rate and early updates pay off (as
    # for SAC here); five 256x256 critics are what benchmarks/RESULTS.md measured.
    "pendulum": dict(actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, learning_starts=1_000,
                     n_critics=5, eval_every=1_000, buffer_size=100_000, checkpoint_every=10_000),
    # MuJoCo locomotion: RL Zoo's TQC (the recipe of its 12,090 on HalfCheetah at 1M): the
    # defaults, a 10k warm-up, and the env's truncation from ZOO_DROP_PER_NET.
    "mujoco": dict(learning_starts=10_000),
    # The paper's (Kuznetsov et al. 2020): five critics of three 512 layers, the truncation of
    # its table for the env (PAPER_DROP_PER_NET).
    "mujoco-paper": dict(learning_starts=10_000, n_critics=5, critic_hidden=(512, 512, 512)),
}
# Target atoms dropped per critic, by env family, on top of a preset; an env not listed keeps
# the default, 2. RL Zoo (rl_zoo3 2.9.2, hyperparams/tqc.yml) changes it for Hopper only; the
# paper's table has less truncation where overestimation hurts less.
ENV_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "mujoco": {"Hopper": dict(top_quantiles_to_drop_per_net=5)},
    "mujoco-paper": {
        family: dict(top_quantiles_to_drop_per_net=d)
        for family, d in {
            "Hopper": 5,
            "HalfCheetah": 0,
            "Walker2d": 2,
            "Ant": 2,
            "Humanoid": 2,
            "Swimmer": 2,
        }.items()
    },
}


# -- the agent ------------------------------------------------------------------------------------
def make_actor(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray, cfg: TQCConfig,
               encoder: EncoderFactory | None = None) -> SquashedGaussianActor:
    """SAC's squashed Gaussian over ``hidden`` ReLU layers (what a checkpoint's weights load
    into)."""
    encoder = encoder if encoder is not None else actor_encoder(cfg)
    net = network(cfg, "actor", encoder, norm_obs=cfg.norm_obs)
    return SquashedGaussianActor(obs_dim, action_dim, low, high, net)


def make_critic(
    obs_dim: int, action_dim: int, cfg: TQCConfig, encoder: EncoderFactory | None = None
) -> CriticEnsemble:
    """``n_critics`` distributional critics of ``critic_hidden`` widths, ``n_quantiles`` outputs
    each."""
    encoder = encoder if encoder is not None else pixel_encoder(cfg)
    net = network(cfg, "critic", encoder)
    return CriticEnsemble(obs_dim, action_dim, net, cfg.n_critics, cfg.n_quantiles)


class TQCAgent(maxent.TargetCriticAgent):
    """Actor, distributional critic ensemble, its Polyak-averaged target, and log alpha;
    ``encoder`` builds each network's observation encoder (None: flat observations). From pixels
    or image keys the critic's encoder is the actor's too, read detached, as in SAC
    (:func:`~helmsman.training.pixels.actor_and_critic`)."""

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 cfg: TQCConfig, encoder: EncoderFactory | None = None) -> None:
        actor, critic = actor_and_critic(
            lambda enc: make_actor(obs_dim, action_dim, low, high, cfg, enc),
            lambda enc: make_critic(obs_dim, action_dim, cfg, enc), cfg, encoder)
        super().__init__(actor, critic, make_critic(obs_dim, action_dim, cfg, encoder),
                         log_alpha_parameter(cfg))


# -- losses ---------------------------------------------------------------------------------------
def quantile_huber_loss(
    quantiles: torch.Tensor, target: torch.Tensor, kappa: float = 1.0
) -> torch.Tensor:
    """``mean |tau_m - 1{u < 0}| L_kappa(u) / kappa`` over all pairs, ``u = target_k - quantile_m``.

    ``quantiles: [..., B, M]`` at ``tau_m = (2m - 1) / (2M)`` (``[n, B, M]`` for an ensemble),
    ``target: [B, K]`` atoms (no gradient needed); ``L_kappa`` is the Huber loss, ``u^2 / 2``
    within ``kappa`` and ``kappa (|u| - kappa / 2)`` beyond. The mean runs over the ensemble,
    the batch, the ``M`` quantiles and the ``K`` atoms.
    """
    m = quantiles.shape[-1]
    fractions = torch.arange(m, dtype=quantiles.dtype, device=quantiles.device)
    tau = ((fractions + 0.5) / m).unsqueeze(-1)  # [M, 1]
    pred, atoms = quantiles.unsqueeze(-1), target.unsqueeze(-2)  # [..., B, M, 1], [B, 1, K]
    pairs = torch.broadcast_shapes(pred.shape, atoms.shape)  # [..., B, M, K]: the update's largest
    with torch.no_grad():
        # |tau - 1{u < 0}|: a quantile below an atom is pushed up with weight tau, one above it
        # down with 1 - tau.
        weight = torch.where(atoms < pred, 1.0 - tau, tau)
    huber = F.huber_loss(pred.expand(pairs), atoms.expand(pairs), reduction="none", delta=kappa)
    # The weighted mean as one dot product: on CPU this loss is memory-bound, and this form
    # (with the fused Huber kernel) is several times faster than the elementwise formula.
    return torch.dot(weight.reshape(-1), huber.reshape(-1)) / (huber.numel() * kappa)


def truncated_atoms(quantiles: torch.Tensor, drop: int) -> torch.Tensor:
    """The pooled ``[n, B, M]`` atoms of every critic, sorted per sample, without the largest
    ``drop``: ``[B, n * M - drop]``."""
    n, b, m = quantiles.shape
    pooled = quantiles.transpose(0, 1).reshape(b, n * m)
    return pooled.sort(dim=1).values[:, : n * m - drop]


def critic_loss(agent: TQCAgent, batch: Batch, cfg: TQCConfig, alpha: torch.Tensor) -> CriticLoss:
    """Quantile Huber loss of every critic against the truncated, entropy-corrected target atoms."""
    with torch.no_grad():
        next_action, next_log_prob = agent.actor.dist(batch.next_obs).rsample()
        atoms = truncated_atoms(
            agent.critic_target(batch.next_obs, next_action),
            cfg.top_quantiles_to_drop_per_net * cfg.n_critics,
        )  # [B, K]
        # Truncated transitions bootstrap: only `terminated` zeroes the continuation.
        bootstrap = continuation(batch, cfg.gamma).unsqueeze(1)  # [B, 1]
        soft_atoms = atoms - alpha * next_log_prob.unsqueeze(1)
        target = batch.reward.unsqueeze(1) + bootstrap * soft_atoms
    quantiles = agent.critic(batch.obs, batch.action)  # [n, B, M]
    loss = quantile_huber_loss(quantiles, target)
    return CriticLoss(loss, quantiles.detach().mean())


def actor_objective(agent: TQCAgent, obs: torch.Tensor, alpha: torch.Tensor) -> QObjective:
    """``E[alpha log pi(a|s) - mean_{n,m} Z_nm(s, a)]`` with ``a`` reparameterized."""
    # [n, B, M] -> [B]: the mean over all quantiles of all critics
    seen, seen_q = encoded_once(agent.actor, agent.critic, obs)  # one pass of a shared encoder
    q_value = lambda action: agent.critic(seen_q, action, detach=True).mean(dim=(0, 2))  # noqa: E731
    return maxent.actor_objective(agent.actor, seen, alpha, q_value)


# -- the update -----------------------------------------------------------------------------------
def definition(agent: TQCAgent, cfg: TQCConfig, target_entropy: float) -> UpdateDefinition:
    """TQC's update: the maximum-entropy one with an actor and a temperature step at every
    update, then the Polyak step of the target critics."""
    return maxent.definition(agent, cfg, target_entropy,
                             lambda batch, alpha: critic_loss(agent, batch, cfg, alpha),
                             actor_objective,
                             lambda: polyak_(agent.critic_target, agent.critic, cfg.tau))


def build(cfg: TQCConfig, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
          device: torch.device) -> OffPolicyAlgorithm:
    """The TQC agent, its optimizers and its acting and update steps, for the shared loop."""
    agent = TQCAgent(obs_dim, action_dim, low, high, cfg).to(device)
    explore = lambda obs, step, noise: maxent.squashed_sample(agent.actor, obs, noise)  # noqa: E731
    return OffPolicyAlgorithm.from_definition(
        agent,
        agent.actor,
        maxent.max_entropy_optimizers(agent, cfg),
        explore,
        definition(agent, cfg, maxent.target_entropy_for(cfg, action_dim)),
        cfg,
    )


SPEC = AlgorithmSpec(
    name="tqc",
    summary=(
        "TQC: SAC's actor over truncated quantile critics "
        "(sb3-contrib's; --preset mujoco-paper)"
    ),
    config=TQCConfig,
    loop="off-policy",
    build=build,
    make_policy=make_actor,
    presets=PRESETS,
    env_presets=ENV_PRESETS,
)
