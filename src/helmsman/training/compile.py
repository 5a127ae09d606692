"""Compiling an update (``--compile``): ``torch.compile`` of the whole step as the loop calls it,
the code-object and recompile-limit care dynamo needs when one process builds many runs, and the
train/eval switch in a form dynamo traces.

An algorithm does not write a second update for this: its one update definition
(:mod:`helmsman.training.update`) run with functional steps is what is compiled; the same definition
with eager steps is the default update.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import nn


def set_training(module: nn.Module, training: bool) -> None:
    """``module.train(training)`` over a list of its modules taken once: the same modes, in a form
    dynamo traces inside a compiled update (``train()`` walks ``named_modules``, where dynamo
    breaks the graph once a module's buffers have changed in it)."""
    modules = module.__dict__.get("_all_modules")
    if modules is None:
        modules = module.__dict__["_all_modules"] = list(module.modules())
    for m in modules:
        m.training = training


def fresh_code(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` with a code object of its own. Dynamo keeps its compiled graphs per code object, at
    most 8 (``recompile_limit``), and every run builds its update from the same source around new
    modules: without a fresh code object the fifth run in one process (chunked benchmarks,
    notebooks, in-process sweeps) would silently run eager."""
    import types

    if not isinstance(fn, types.FunctionType):
        return fn
    copy = types.FunctionType(
        fn.__code__.replace(), fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__
    )
    copy.__kwdefaults__, copy.__qualname__ = fn.__kwdefaults__, fn.__qualname__
    return copy


def compile_update(
    update: Callable[..., Any], device: torch.device, period: int = 1
) -> Callable[..., Any]:
    """``torch.compile`` of a whole update as the loop calls it (``--compile``): an algorithm's
    update definition run with functional steps (one graph, made of
    :class:`~helmsman.core.optim.GradientStep`), compiled by inductor at the first calls.
    On CPU inductor builds C++ kernels, so it needs a C++ compiler; a failure to compile is one
    sentence, not inductor's traceback. benchmarks/RESULTS.md ("torch.compile") has the figures."""
    import shutil

    from helmsman.errors import HelmsmanError

    if device.type == "cpu" and not any(shutil.which(c) for c in ("g++", "c++", "clang++")):
        raise HelmsmanError(
            "--compile needs a C++ compiler on CPU (torch's inductor builds its "
            "kernels with one): install g++, or drop --compile."
        )
    import logging
    import warnings

    from helmsman.training.compile_auto import enable_persistent_caches

    enable_persistent_caches()  # a second run of the same shapes compiles from the cache
    # the optimizers' step() opens a profiler range that dynamo drops; it says so once, to no end
    logging.getLogger("torch._dynamo.variables.ctx_manager").addFilter(_quiet_profiler_notice)
    # tracing an eager update's optimizer steps (pixel runs) touches torch.jit's deprecated
    # script_method, which warns once per frame compiled: torch's notice to itself, not the user's
    warnings.filterwarnings("ignore", message=r"`torch\.jit\.script_method` is deprecated",
                            category=DeprecationWarning)
    # Where a graph breaks (an eager update's backward), dynamo resumes in frames of shared code
    # (torch's own), which every run compiles again: give them room for more runs in one
    # process than the default 8 before they fall back to eager.
    config = torch._dynamo.config
    config.recompile_limit = max(config.recompile_limit, 64)
    config.accumulated_recompile_limit = max(config.accumulated_recompile_limit, 1024)
    # Static shapes: a batch never changes size, and a symbolic one broke torch.func's randn in
    # the graph (seen when CrossQ resumed in the process of an earlier run). ``index`` goes in
    # modulo ``period`` (the policy delay; the updates read it no other way), so its values make
    # at most ``period`` graphs instead of one per update.
    compiled = torch.compile(fresh_code(update), dynamic=False)

    def call(batch: Any, index: int) -> Any:
        try:  # compiling happens at the first call of each index value, not only the first call
            return compiled(batch, index % period)
        except torch._dynamo.exc.BackendCompilerFailed as exc:
            inner = exc.inner_exception
            said = str(inner).strip()  # inductor's own assertions may carry no message
            first = said.splitlines()[0][:200] if said else "no message"
            raise HelmsmanError(
                f"torch.compile could not compile this update ({type(inner).__name__}: "
                f"{first}); run with --no-compile."
            ) from exc

    return call


def _quiet_profiler_notice(record: Any) -> bool:
    """A logging filter (one function, so adding it at every compile adds it once)."""
    return not str(record.msg).startswith("Profiler record function")
