"""The one update definition of an off-policy algorithm, and the steps it is run with.

An algorithm states its update once, as a function ``definition(steps, batch, index) -> metrics``:
its losses, which optimizer steps on which loss (``steps("critic", critic_loss, ...)``), the
delays and the target update. Its losses return typed results (``NamedTuple``\\ s of tensors
whose first field is the ``loss``); a later step reads their fields, and :func:`metrics` turns
them into the logged metrics in one place. :class:`UpdateDefinition` makes the two updates from
it (compiling is a switch over the same definition, as LeanRL does with CleanRL's code):

- eager (:class:`EagerSteps`): ``backward`` and ``torch.optim.Adam``, the default update;
- functional (:class:`FunctionalSteps`): ``torch.func`` gradients and Adam on the optimizers' own
  state (:class:`~helmsman.core.optim.GradientStep`), which dynamo traces as one graph;
  ``--compile`` compiles it (:mod:`helmsman.training.compile`). It makes no host sync and updates
  every state tensor in place, the form a CUDA graph capture replays.

Cross-cutting options attach here, not in the algorithms: a Q-valued actor's loss is formed by
:func:`q_actor_loss` from what the algorithm's actor objective gives (the action and its Q), and
CAPS (:class:`~helmsman.training.caps.Caps`, attached once from the config) joins it there.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple, cast

import torch
from torch import nn

from helmsman.core.buffers import Batch
from helmsman.core.optim import GradientStep, Optimizers, Result, eager_step
from helmsman.training.caps import Q_SLOPE, Caps, CapsTerms, q_and_slope

Metrics = dict[str, torch.Tensor]
"""An update's metrics: namespaced names (``train/critic_loss``) to 0-d tensors (no host sync)."""


# -- typed results --------------------------------------------------------------------------------
class CriticLoss(NamedTuple):
    """A critic's regression loss and the mean of its estimates."""

    loss: torch.Tensor
    q_mean: torch.Tensor

    def metrics(self) -> Metrics:
        return {"train/critic_loss": self.loss, "train/q_mean": self.q_mean}


class QObjective(NamedTuple):
    """What a Q-valued actor's loss ``E[alpha log pi(a|s) - Q(s, a)]`` is made of, as an
    algorithm's actor objective gives it: the actions drawn at the batch's states ``[B, A]`` on
    ``[-1, 1]`` (with gradient to the actor), the Q estimate ``q_value(action) -> [B]`` (the
    critics' parameters detached), the actor's own statistics (a typed result with
    ``metrics()``, detached) and, for a maximum-entropy actor, ``log pi`` of the drawn actions
    ``[B]`` and the temperature (a deterministic actor has neither: its loss is ``-E[Q]``)."""

    action: torch.Tensor
    q_value: Callable[[torch.Tensor], torch.Tensor]
    stats: Any
    log_prob: torch.Tensor | None = None
    alpha: torch.Tensor | None = None


class ActorLoss(NamedTuple):
    """A Q-valued actor's loss, CAPS's term included when attached, and what it measured."""

    loss: torch.Tensor
    """The loss stepped on: ``E[alpha log pi - Q]``, plus CAPS's term."""
    value: torch.Tensor
    """``E[alpha log pi - Q]`` alone (``train/actor_loss``), detached."""
    stats: Any
    """The actor objective's statistics (``entropy`` for a maximum-entropy actor)."""
    q_slope: torch.Tensor | None = None
    """``E ||dQ/da||``, measured where CAPS's weights are relative to it."""
    caps: CapsTerms | None = None

    def metrics(self) -> Metrics:
        found = {} if self.q_slope is None else {Q_SLOPE: self.q_slope}
        found["train/actor_loss"] = self.value
        found.update(self.stats.metrics())
        if self.caps is not None:
            found.update(self.caps.metrics())
        return found


def q_actor_loss(made: QObjective, caps: Caps | None = None, obs: torch.Tensor | None = None,
                 next_obs: torch.Tensor | None = None) -> ActorLoss:
    """The loss of a Q-valued actor from its objective: ``E[alpha log pi - Q(s, a)]`` (or
    ``-E[Q(s, a)]``) and, with
    ``caps`` attached, CAPS's term at ``obs`` and ``next_obs``, its weights scaled by
    ``E ||dQ/da||`` where they are relative (measured from the same Q forward,
    :func:`~helmsman.training.caps.q_and_slope`). Every off-policy actor's loss is formed here."""
    slope = None
    if caps is not None and caps.relative:
        q, slope = q_and_slope(made.q_value, made.action)
    else:
        q = made.q_value(made.action)
    if made.log_prob is None:
        loss = -q.mean()
    else:  # a maximum-entropy objective: its alpha comes with its log_prob
        loss = (cast(torch.Tensor, made.alpha) * made.log_prob - q).mean()
    if caps is None:
        return ActorLoss(loss, loss.detach(), made.stats)
    assert obs is not None and next_obs is not None, "CAPS's terms need obs and next_obs"
    terms = caps.terms(obs, next_obs, 1.0 if slope is None else slope)
    return ActorLoss(loss + terms.loss, loss.detach(), made.stats, slope,
                     terms._replace(loss=terms.loss.detach()))


def _formed_actor_loss(caps: Caps | None, objective: Callable[..., QObjective], obs: torch.Tensor,
                       next_obs: torch.Tensor, *args: Any) -> ActorLoss:
    return q_actor_loss(objective(*args), caps, obs, next_obs)


def metrics(*results: Any, **values: torch.Tensor) -> Metrics:
    """The metrics of an update's results (``None`` for a step not taken), in order, then
    ``values`` under ``train/<name>``."""
    found: Metrics = {}
    for result in results:
        if result is not None:
            found.update(result.metrics())
    found.update({f"train/{name}": value for name, value in values.items()})
    return found


# -- the steps ------------------------------------------------------------------------------------
class Steps:
    """How an update definition takes its gradient steps: ``steps(name, loss, *args)`` steps the
    optimizer ``name`` on ``loss(*args).loss`` and returns the result (its ``loss`` detached);
    :meth:`actor` does so for a Q-valued actor's objective, forming its loss with the attached
    CAPS. The two kinds of steps give the same numbers, to float32 reordering."""

    def __init__(self, caps: Caps | None) -> None:
        self.caps = caps

    def __call__(self, name: str, loss: Callable[..., Result], *args: Any) -> Result:
        raise NotImplementedError

    def actor(self, objective: Callable[..., QObjective], batch: Batch, *args: Any) -> ActorLoss:
        """A step of the ``actor`` optimizer on :func:`q_actor_loss` of ``objective(*args)``,
        with CAPS at ``batch.obs`` and ``batch.next_obs`` when it is attached."""
        return self(
            "actor", _formed_actor_loss, self.caps, objective, batch.obs, batch.next_obs, *args
        )


class EagerSteps(Steps):
    """``backward`` and the optimizer's own ``step()``."""

    def __init__(self, optimizers: Optimizers, caps: Caps | None) -> None:
        super().__init__(caps)
        self.optimizers = optimizers

    def __call__(self, name: str, loss: Callable[..., Result], *args: Any) -> Result:
        return eager_step(self.optimizers[name], loss, *args)


class FunctionalSteps(Steps):
    """``torch.func`` gradients of each optimizer's module and Adam on its state: one
    :class:`~helmsman.core.optim.GradientStep` per optimizer, made once, outside any compiled
    code."""

    def __init__(
        self, optimizers: Optimizers, modules: Mapping[str, nn.Module], caps: Caps | None
    ) -> None:
        super().__init__(caps)
        self.steps = {name: GradientStep(modules[name], opt) for name, opt in optimizers.items()}

    def __call__(self, name: str, loss: Callable[..., Result], *args: Any) -> Result:
        return self.steps[name](loss, *args)


class Temperature(nn.Module):
    """``log alpha`` in a module of its own, the one its optimizer steps: a functional step over
    the whole agent would walk modules whose train/eval flags the update has just set (CrossQ),
    where dynamo breaks the graph. It shares the agent's parameter (the checkpoint keeps the
    agent's key); a loss reads it as ``temperature.log_alpha``, which the functional step swaps."""

    def __init__(self, log_alpha: nn.Parameter) -> None:
        super().__init__()
        self.log_alpha = log_alpha


@dataclass(frozen=True)
class UpdateDefinition:
    """An algorithm's update, stated once, and what is needed to run it either way.

    ``step(steps, batch, index) -> metrics`` is the definition; ``modules`` names the module each
    optimizer trains (the functional steps differentiate it); ``policy`` is the deterministic
    action on ``[-1, 1]`` the actor deploys (``[B, obs_dim] -> [B, A]``, with gradient), which
    CAPS regularizes, and ``obs_norm`` the actor's observation normalizer."""

    step: Callable[[Steps, Batch, int], Metrics]
    modules: Mapping[str, nn.Module]
    policy: Callable[[torch.Tensor], torch.Tensor] | None = None
    obs_norm: nn.Module | None = None

    def caps(self, cfg: object) -> Caps | None:
        return None if self.policy is None else Caps.attach(cfg, self.policy, self.obs_norm)

    def update(
        self, optimizers: Optimizers, cfg: object, functional: bool = False
    ) -> Callable[[Batch, int], Metrics]:
        """``update(batch, index) -> metrics`` with eager steps, or with functional ones (what
        ``--compile`` compiles)."""
        caps = self.caps(cfg)
        steps = (
            FunctionalSteps(optimizers, self.modules, caps)
            if functional
            else EagerSteps(optimizers, caps)
        )
        definition = self.step

        def update(batch: Batch, index: int) -> Metrics:
            return definition(steps, batch, index)

        return update
