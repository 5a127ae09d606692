"""Optimizers and gradient steps: Adam, the named optimizers a checkpoint holds, the eager step
(``backward`` and ``torch.optim``) and the functional one (``torch.func`` gradients and Adam on
the optimizer's own state, which dynamo traces whole), and the Polyak update of target networks.

A loss handed to a step returns a typed result (a ``NamedTuple`` whose first field is ``loss``);
both steps return that result with its ``loss`` detached, so what follows reads its fields.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Protocol, TypeVar, cast

import torch
from torch import nn


class _LossResult(Protocol):
    """What a loss's result is to the type checker: a ``NamedTuple`` with a ``loss`` field."""

    @property
    def loss(self) -> torch.Tensor: ...

    def _replace(self: Result, *, loss: torch.Tensor) -> Result: ...


Result = TypeVar("Result", bound=_LossResult)
"""A loss's typed result: a ``NamedTuple`` of tensors whose first field is the ``loss``."""


def make_adam(params: Any, lr: float, eps: float = 1e-8,
              betas: tuple[float, float] = (0.9, 0.999)) -> torch.optim.Adam:
    """Adam with the fused kernel where this torch and device offer it, else the foreach one."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, eps=eps, betas=betas, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr, eps=eps, betas=betas, foreach=True)


class Optimizers(dict):
    """Named optimizers checkpointed together; ``None`` values are left out (a fixed alpha, say)."""

    def __init__(self, **optimizers: torch.optim.Optimizer | None) -> None:
        super().__init__({k: v for k, v in optimizers.items() if v is not None})

    def state_dict(self) -> dict:
        return {k: v.state_dict() for k, v in self.items()}

    def load_state_dict(self, state: dict) -> None:
        if len(self) == 1 and "param_groups" in state:  # older checkpoints of one bare optimizer
            state = {next(iter(self)): state}
        for k, v in self.items():
            v.load_state_dict(state[k])


def optimizer_step(opt: torch.optim.Optimizer, loss: torch.Tensor, params: Any = None,
                   max_grad_norm: float | None = None) -> None:
    """``zero_grad``, ``backward``, an optional global gradient-norm clip of ``params``,
    ``step``."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if max_grad_norm is not None:
        nn.utils.clip_grad_norm_(params, max_grad_norm)
    opt.step()


def detached(result: Result) -> Result:
    """``result`` with its ``loss`` detached (the other fields are detached by the loss)."""
    return result._replace(loss=result.loss.detach())


def eager_step(opt: torch.optim.Optimizer, loss: Callable[..., Result], *args: Any) -> Result:
    """One step of ``opt`` on ``loss(*args).loss`` by ``backward``; returns the result, detached."""
    result = loss(*args)
    optimizer_step(opt, result.loss)
    return detached(result)


class Differentiable(nn.Module):
    """Losses written against ``module`` (they read the module as usual), whose gradients with
    respect to some of its parameters :meth:`grads` computes as a pure function of them
    (:func:`torch.func.functional_call` swaps them in for the call;
    :func:`torch.func.grad_and_value` differentiates). Unlike ``backward`` it leaves ``.grad``
    alone and dynamo traces it, so a compiled update built on it is one graph. Build it once,
    outside the compiled step (a module made while dynamo traces breaks its graph)."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module
        # taken once (load_state_dict fills buffers in place): named_buffers() in a compiled
        # step breaks its graph
        self.__dict__["buffers"] = {f"module.{k}": b for k, b in module.named_buffers()}

    def forward(self, loss: Callable[..., Result], *args: Any) -> Result:
        return loss(*args)

    def grads(self, params: Mapping[str, torch.Tensor], loss: Callable[..., Result],
              *args: Any) -> tuple[list[torch.Tensor], Result]:
        """Gradients of ``loss(*args).loss`` for ``params`` (names in ``module``), in that
        order, and the loss's result (detached)."""
        from torch.func import functional_call, grad_and_value
        from torch.utils._pytree import tree_flatten, tree_unflatten

        layout = []

        def pure(values: dict[str, torch.Tensor], buffers: dict[str, torch.Tensor]) -> tuple:
            swapped = {**{f"module.{k}": v for k, v in values.items()}, **buffers}
            result = functional_call(self, swapped, (loss, *args), strict=False)
            # the result's tensors go out as a flat list (a grad transform takes no None)
            leaves, spec = tree_flatten(detached(result))
            layout.append((spec, [x is None for x in leaves]))
            return result.loss, [x for x in leaves if x is not None]

        # The buffers go in as inputs: a loss may update running statistics in place (batch
        # renormalization), which a grad transform refuses on tensors it only captured.
        detached_params = {k: v.detach() for k, v in params.items()}
        grads, (_, tensors) = grad_and_value(pure, has_aux=True)(
            detached_params, cast(dict[str, torch.Tensor], self.buffers))  # __init__'s dict
        spec, missing = layout[0]
        found = iter(tensors)
        leaves = [None if gap else next(found) for gap in missing]
        return [grads[k] for k in params], tree_unflatten(leaves, spec)


class AdamStep:
    """Adam's step on ``opt``'s own state tensors (``step``, ``exp_avg``, ``exp_avg_sq``, created
    as torch creates them where the optimizer has not stepped yet), from gradients given in the
    order of its parameters: the arithmetic of ``torch.optim.Adam`` (no weight decay, no amsgrad)
    as ``_foreach`` ops that dynamo traces. The state stays the optimizer's, so checkpoints and an
    eager ``opt.step()`` continue from it. Its lists are taken at the first step (after a resume
    has loaded the optimizer)."""

    def __init__(self, opt: torch.optim.Optimizer) -> None:
        self.opt = opt
        self.lists: tuple | None = None

    def params(self) -> list[torch.Tensor]:
        return [p for group in self.opt.param_groups for p in group["params"]]

    def _state(self) -> tuple:
        params = self.params()
        for p in params:
            state = self.opt.state[p]
            if not state:
                state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        states = [self.opt.state[p] for p in params]
        return (params, [s["step"] for s in states], [s["exp_avg"] for s in states],
                [s["exp_avg_sq"] for s in states])

    def __call__(self, grads: list[torch.Tensor]) -> None:
        if self.lists is None:
            self.lists = self._state()
        params, steps, exp_avg, exp_avg_sq = self.lists
        group = self.opt.param_groups[0]
        (beta1, beta2), lr, eps = group["betas"], group["lr"], group["eps"]
        with torch.no_grad():
            torch._foreach_add_(steps, 1.0)
            step = steps[0]
            torch._foreach_lerp_(exp_avg, grads, 1.0 - beta1)
            torch._foreach_mul_(exp_avg_sq, beta2)
            torch._foreach_addcmul_(exp_avg_sq, grads, grads, value=1.0 - beta2)
            correction2 = torch.sqrt(1.0 - beta2**step)
            denom = torch._foreach_div(torch._foreach_sqrt(exp_avg_sq), correction2)
            torch._foreach_add_(denom, eps)
            direction = torch._foreach_div(exp_avg, denom)
            torch._foreach_mul_(direction, -lr / (1.0 - beta1**step))
            torch._foreach_add_(params, direction)


class GradientStep:
    """The functional step: one Adam step of ``module``'s trainable parameters (which must be
    all of ``opt``'s, in its order) on ``loss(*args).loss``, the gradients by
    :class:`Differentiable`, the step by :class:`AdamStep`. No ``.grad``, no host sync and the
    optimizer state updated in place: what dynamo traces into one graph (``--compile``), and
    what a CUDA graph capture replays. Calling it steps and returns the loss's result."""

    def __init__(self, module: nn.Module, opt: torch.optim.Optimizer) -> None:
        self.adam = AdamStep(opt)
        self.params = {k: v for k, v in module.named_parameters() if v.requires_grad}
        # gradients come in the dict's order; Adam takes them in its parameters' order
        if [id(p) for p in self.params.values()] != [id(p) for p in self.adam.params()]:
            raise ValueError("GradientStep: the module's trainable parameters must be the "
                             "optimizer's, in its order")
        self.loss = Differentiable(module)

    def __call__(self, loss: Callable[..., Result], *args: Any) -> Result:
        grads, result = self.loss.grads(self.params, loss, *args)
        self.adam(grads)
        return result


def polyak_(target: nn.Module, online: nn.Module, tau: float,
            shared: nn.Module | None = None) -> None:
    """``theta_targ <- theta_targ + tau * (theta - theta_targ)`` for every parameter, in place;
    with ``shared``, not for the target's parameters that are ``shared``'s too (a pixel TD3's
    target actor reads the target critic's encoder, which the critics' own step moves)."""
    targets: list[torch.Tensor] = list(target.parameters())
    onlines: list[torch.Tensor] = list(online.parameters())
    if shared is not None:
        skip = {id(p) for p in shared.parameters()}
        kept = [(t, o) for t, o in zip(targets, onlines, strict=True) if id(t) not in skip]
        targets, onlines = [t for t, _ in kept], [o for _, o in kept]
    with torch.no_grad():
        torch._foreach_lerp_(targets, onlines, tau)


def own_parameters(module: nn.Module, other: nn.Module) -> list[nn.Parameter]:
    """``module``'s parameters less those it shares with ``other`` (a pixel run's actor less the
    image encoder it reads from the critic, which the critic's optimizer alone steps), in their
    order."""
    shared = {id(p) for p in other.parameters()}
    return [p for p in module.parameters() if id(p) not in shared]
