"""CAPS: smoothness regularization of a policy's actions (Mysore et al., ICRA 2021,
arXiv 2012.06644), its settings, and the :class:`Caps` an update attaches once.

Two terms on the deterministic action ``pi(s)``, added to the actor's loss:

    L_T = E ||pi(s_t) - pi(s_{t+1})||_2      (temporal: consecutive states, consecutive actions)
    L_S = E ||pi(s) - pi(s~)||_2,  s~ ~ N(s, sigma^2 I)   (spatial: nearby states, nearby actions)
    loss_actor += c (lambda_T L_T + lambda_S L_S)

``pi`` is the deterministic action on the normalized ``[-1, 1]`` scale (``tanh(mu)`` for a squashed
actor, the clipped mean for a Gaussian one), as the paper applies it to the mean of a stochastic
policy. ``sigma`` is in the env's observation units. At an episode's end ``s_{t+1}`` is the true
final observation, still the next state of that trajectory.

The scale ``c`` makes a lambda mean the same on every env:

- For an actor whose loss is a Q-value (TD3/DDPG, SAC, CrossQ, TQC), ``c = E ||dQ/da||``, the
  batch's mean slope of the actor loss's Q estimate in the ``[-1, 1]`` action, detached. The Q
  term pulls each action with ``||dQ/da||`` per sample and a distance with 1, so lambda is the
  smoothness pull relative to the Q term's mean pull: ``lambda = 1`` weighs them alike on any
  reward scale, and a constant offset in Q (an alive bonus) does not count. A fixed lambda does
  not transfer: Q's slope in the action differs several-fold between envs, and a weight that
  smooths one env can freeze another's policy (benchmarks/RESULTS.md, "CAPS weights").
- For PPO ``c = 1``: its loss is a normalized advantage, already on one scale on every env.

Where it attaches: no off-policy algorithm mentions CAPS. The shared update machinery
(:mod:`helmsman.training.update`) attaches a :class:`Caps` once, at build, from the config and the
action the actor deploys, and adds its terms where every Q-valued actor loss is formed
(:func:`helmsman.training.update.q_actor_loss`), measuring ``E ||dQ/da||`` there; PPO adds them to
its own loss with :func:`with_caps`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import torch
from torch import nn

from helmsman.core.normalize import EPS, ObsNormalizer
from helmsman.training.config import RunSettings

# The weight --caps gives each term where an algorithm's config does not say otherwise
# (``CapsSettings.caps_default``): a unit weight on each distance (the gradient of a Euclidean
# distance has unit norm, so lambda = 1 trades a unit of actor loss per sample against a unit of
# action distance). The perturbation is 0.05 observation units.
DEFAULT_TEMPORAL = 1.0
DEFAULT_SPATIAL = 1.0
DEFAULT_SIGMA = 0.05
DETERMINISTIC_ACTOR_WEIGHT = 0.3
"""--caps's weight for TD3/DDPG's deterministic actor, relative to E||dQ/da||: the mildest weight
of the smoothness study's grid that removes Pendulum's bang-bang chatter; on the locomotion envs
it smooths at a cost in return (benchmarks/RESULTS.md, "CAPS weights relative to Q's slope" and
the smoothness study)."""
MAX_ENTROPY_ACTOR_WEIGHT = 0.3
"""--caps's weight for the squashed-Gaussian actors of SAC, CrossQ and TQC, relative to
E||dQ/da||: the weight of the smoothness study's grid that smoothed every env within a few percent
of the return; the earlier default, 1, kept HalfCheetah from learning its gait
(benchmarks/RESULTS.md, the smoothness study's CAPS grids)."""
ADVANTAGE_ACTOR_WEIGHT = 0.1
"""--caps's weight for PPO, whose actor loss is a normalized advantage (absolute, not relative to a
slope): PPO's per-sample policy gradient on the mean is mostly noise that averages out, while the
distance's pull is consistent, so a larger absolute weight dominates it and holds the mean action
still (benchmarks/RESULTS.md, the smoothness study's PPO grid)."""
Q_SLOPE = "train/caps_q_slope"
"""The metric a Q-valued actor's loss reports under CAPS: ``E ||dQ/da||`` on the ``[-1, 1]``
action scale, the scale ``c`` of its CAPS terms."""


@dataclass(frozen=True)
class CapsSettings(RunSettings):
    """The CAPS fields of the algorithms that take them (SAC, TD3/DDPG, CrossQ, TQC, PPO); off by
    default."""

    caps_default: ClassVar[float] = DEFAULT_TEMPORAL
    """The weight --caps gives each term (an algorithm's config may set its own)."""
    caps_relative: ClassVar[bool] = False
    """Whether the weights are relative to the actor loss's ``E ||dQ/da||`` (:data:`Q_SLOPE`), as
    for every actor whose loss is a Q-value; else they weigh the distances as they are (PPO)."""

    caps: bool = False
    """CAPS smoothness regularization with the algorithm's default weights (lambda_T = lambda_S =
    0.3 for TD3/DDPG, SAC, CrossQ and TQC, relative to E||dQ/da||; 0.1 for PPO), for the weights not
    given."""
    caps_temporal: float | None = None
    """CAPS lambda_T: weight of ||pi(s_t) - pi(s_t+1)|| ([-1, 1] actions) in the actor loss, times
    E||dQ/da|| for a Q-valued actor (unset: 0, or the default with --caps)."""
    caps_spatial: float | None = None
    """CAPS lambda_S: weight of ||pi(s) - pi(s + N(0, caps_sigma^2))|| in the actor loss, times
    E||dQ/da|| for a Q-valued actor (unset: 0, or the default with --caps)."""
    caps_sigma: float = DEFAULT_SIGMA
    """Std of CAPS's spatial perturbation of the observation, in the env's observation units."""

    def caps_weights(self) -> tuple[float, float]:
        """``(lambda_T, lambda_S)``: the given ones, else the defaults under ``caps``, else 0."""
        default_t = default_s = self.caps_default if self.caps else 0.0
        return (
            default_t if self.caps_temporal is None else self.caps_temporal,
            default_s if self.caps_spatial is None else self.caps_spatial,
        )

    @property
    def caps_active(self) -> bool:
        """Whether either CAPS term has a positive weight (else it costs nothing)."""
        return any(w > 0 for w in self.caps_weights())

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (min(self.caps_weights()) >= 0, "caps_temporal and caps_spatial must be 0 or more"),
            (self.caps_sigma > 0, "caps_sigma must be positive (a std in observation units)"),
        ]

    def warnings(self) -> list[str]:
        found = super().warnings()
        if self.caps_sigma != DEFAULT_SIGMA and self.caps_weights()[1] == 0:
            found.append(
                "caps_sigma is the spread of CAPS's spatial term, whose weight is 0 here, "
                "so it does "
                "nothing; add --caps or --caps-spatial W."
            )
        return found


class CapsTerms(NamedTuple):
    """CAPS's term of an actor loss and its distances (a distance is ``None`` where its weight is
    0, and so not computed)."""

    loss: torch.Tensor
    """``scale (lambda_T L_T + lambda_S L_S)``, a 0-d tensor to add to the actor loss."""
    temporal: torch.Tensor | None
    """``L_T``, the mean distance of consecutive actions, unweighted and detached."""
    spatial: torch.Tensor | None
    """``L_S``, the mean distance of actions at perturbed states, unweighted and detached."""

    def metrics(self) -> dict[str, torch.Tensor]:
        found = (("train/caps_temporal", self.temporal), ("train/caps_spatial", self.spatial))
        return {name: value for name, value in found if value is not None}


def caps_loss(
    policy: Callable[[torch.Tensor], torch.Tensor],
    obs: torch.Tensor,
    next_obs: torch.Tensor,
    cfg: CapsSettings,
    sigma: float | torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    scale: float | torch.Tensor = 1.0,
) -> CapsTerms:
    """``scale (lambda_T L_T + lambda_S L_S)`` and the mean distances, unweighted.

    ``policy(obs: [B', obs_dim]) -> [B', A]`` is the deterministic action on ``[-1, 1]``, with
    gradient; ``obs, next_obs: [B, obs_dim]`` as the policy takes them. ``sigma`` overrides
    ``cfg.caps_sigma`` (a float or a per-dimension ``[obs_dim]`` std, for a policy that sees
    normalized observations); ``generator`` draws the perturbation (default: torch's global RNG);
    ``scale`` (a detached 0-d tensor or a float) multiplies both weights. A term whose weight is 0
    is not computed; with both 0 the policy is not called at all.
    The needed inputs go through the policy as one ``[k B]`` forward.
    """
    lambda_t, lambda_s = cfg.caps_weights()
    if lambda_t <= 0 and lambda_s <= 0:
        return CapsTerms(torch.zeros((), device=obs.device), None, None)
    inputs = [obs]
    if lambda_t > 0:
        inputs.append(next_obs)
    if lambda_s > 0:
        noise = torch.randn(obs.shape, generator=generator, dtype=obs.dtype, device=obs.device)
        inputs.append(obs + noise * (cfg.caps_sigma if sigma is None else sigma))
    action, *others = policy(torch.cat(inputs)).split(obs.shape[0])
    loss = torch.zeros((), device=obs.device)
    distances: dict[str, torch.Tensor] = {}
    for name, weight in (("temporal", lambda_t), ("spatial", lambda_s)):
        if weight > 0:
            # The norm's gradient at a zero distance is 0 (no NaN): identical states are harmless.
            distance = torch.linalg.vector_norm(action - others.pop(0), dim=-1).mean()
            loss = loss + (weight * scale) * distance
            distances[name] = distance.detach()
    return CapsTerms(loss, distances.get("temporal"), distances.get("spatial"))


def q_and_slope(
    q_value: Callable[[torch.Tensor], torch.Tensor], action: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(Q(a), E ||dQ/da||)`` from one forward of ``q_value(action: [B, A]) -> [B]``: ``Q`` with
    its gradient, as ``q_value(action)`` gives it, and the mean norm of its slope in ``action``,
    detached, the scale of a Q-valued actor's CAPS terms (:data:`Q_SLOPE`). A vector-Jacobian
    product, so it nests in the ``torch.func`` gradients of a compiled update."""
    from torch.func import vjp

    q, pullback = vjp(q_value, action)  # type: ignore[misc]  # a pair without has_aux
    (slope,) = pullback(torch.ones_like(q))
    return q, torch.linalg.vector_norm(slope.detach(), dim=-1).mean()


def caps_sigma(cfg: CapsSettings, obs_norm: nn.Module | None = None) -> float | torch.Tensor:
    """``caps_sigma`` (raw observation units, for every algorithm) on the observations a policy
    sees: behind an enabled :class:`~helmsman.core.normalize.ObsNormalizer` the same raw
    perturbation is ``sigma / std`` per dimension (the normalizer's clip is ignored)."""
    if not isinstance(obs_norm, ObsNormalizer) or not obs_norm.enabled:
        return cfg.caps_sigma
    return (cfg.caps_sigma / torch.sqrt(obs_norm.var + EPS)).to(torch.float32)


@dataclass(frozen=True)
class Caps:
    """CAPS attached to one actor: its settings, the deterministic action it regularizes
    (``policy(obs: [B, obs_dim]) -> [B, A]`` on ``[-1, 1]``, with gradient) and the actor's
    observation normalizer (for :func:`caps_sigma`). Made once, by :meth:`attach`, where an
    algorithm's update is built; the actor loss then calls :meth:`terms`."""

    settings: CapsSettings
    policy: Callable[[torch.Tensor], torch.Tensor]
    obs_norm: nn.Module | None = None

    @classmethod
    def attach(cls, cfg: object, policy: Callable[[torch.Tensor], torch.Tensor],
               obs_norm: nn.Module | None = None) -> Caps | None:
        """CAPS for ``cfg``'s weights, or ``None`` where they are 0 (or the config has no CAPS
        fields): then it costs nothing, not even the slope of Q."""
        if not isinstance(cfg, CapsSettings) or not cfg.caps_active:
            return None
        return cls(cfg, policy, obs_norm)

    @property
    def relative(self) -> bool:
        """Whether the weights scale by ``E ||dQ/da||`` (a Q-valued actor's loss measures it)."""
        return self.settings.caps_relative

    def terms(
        self, obs: torch.Tensor, next_obs: torch.Tensor, scale: float | torch.Tensor = 1.0
    ) -> CapsTerms:
        """:func:`caps_loss` of the attached policy at ``obs`` and ``next_obs`` (as it sees
        them)."""
        sigma = caps_sigma(self.settings, self.obs_norm)
        return caps_loss(self.policy, obs, next_obs, self.settings, sigma, scale=scale)


def with_caps(
    loss_info: tuple[torch.Tensor, dict[str, torch.Tensor]],
    policy: Callable[[torch.Tensor], torch.Tensor],
    obs: torch.Tensor,
    next_obs: torch.Tensor,
    cfg: CapsSettings,
    obs_norm: nn.Module | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """A loss that is not a Q-value (PPO's) as ``(loss, info)``, with CAPS's term added at its
    absolute weights and its metrics merged in; returned unchanged when CAPS is off. ``obs_norm``
    is the actor's observation normalizer, when ``obs`` went through it (see :func:`caps_sigma`)."""
    caps = Caps.attach(cfg, policy, obs_norm)
    if caps is None:
        return loss_info
    if caps.relative:
        raise ValueError(
            "with_caps: a Q-valued actor's CAPS is added by helmsman.training.update.q_actor_loss"
        )
    loss, info = loss_info
    terms = caps.terms(obs, next_obs)
    return loss + terms.loss, {**info, **terms.metrics()}
