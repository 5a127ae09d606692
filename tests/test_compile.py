"""--compile: torch.compile of the whole off-policy update, the same numbers as eager within
float32 reordering, and one sentence where it cannot compile."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from helmsman.algos import ALGORITHMS
from helmsman.core.buffers import Batch
from helmsman.errors import HelmsmanError
from helmsman.training.compile import compile_update
from helmsman.training.offpolicy import compiled_update

CPU = torch.device("cpu")


def batches(n: int) -> list[Batch]:
    g = torch.Generator().manual_seed(3)
    return [
        Batch(torch.randn(32, 3, generator=g), torch.rand(32, 1, generator=g) * 2 - 1,
              torch.randn(32, generator=g), torch.randn(32, 3, generator=g), torch.zeros(32),
              torch.zeros(32))
        for _ in range(n)
    ]


def trained(name: str, how: str, **settings) -> tuple[torch.nn.Module, list[dict]]:
    """Four updates from the same start and eps draws: ``eager`` (the update), ``traceable`` (the
    update --compile compiles, run eagerly) or ``compiled`` (what --compile runs)."""
    spec = ALGORITHMS[name]
    cfg = spec.make_config("Pendulum-v1", None, hidden=(32, 32), batch_size=32,
                           **({"critic_hidden": (32, 32)} if name in ("crossq", "tqc") else {}),
                           **settings)
    torch.manual_seed(0)
    algo = spec.build(cfg, 3, 1, np.array([-2.0]), np.array([2.0]), CPU)
    update = {
        "eager": algo.update,
        "traceable": algo.traceable_update,
        "compiled": compiled_update(algo, cfg, CPU) if how == "compiled" else None,
    }[how]
    torch.manual_seed(1)  # the same eps draws in both
    infos = [update(batch, i) for i, batch in enumerate(batches(4))]
    return algo.agent, infos


@pytest.mark.slow  # about 30 s of inductor compiling on 2 cores
@pytest.mark.skipif(
    not shutil.which("g++") and not shutil.which("c++"), reason="inductor needs a C++ compiler"
)
def test_a_compiled_crossq_update_matches_eager():
    import torch._inductor.config as inductor_config

    eager, eager_infos = trained("crossq", "eager")
    # eager's random streams (inductor has its own)
    with inductor_config.patch(fallback_random=True):
        comp, comp_infos = trained("crossq", "compiled")
    same(eager, eager_infos, comp, comp_infos, tol=1e-3, skip=PRE_NORM_BIASES)
    assert all(torch.isfinite(v).all() for info in comp_infos for v in info.values())


# Biases right before a batch renormalization have a gradient of float noise (the norm removes
# them); Adam divides it by its own size, so they drift apart by up to lr per step between any
# two orders of summation. Everything downstream of them is unaffected.
PRE_NORM_BIASES = ("critic.biases.0", "critic.biases.1", "actor.net.0.bias", "actor.net.3.bias")


def same(a, a_infos, b, b_infos, tol: float, skip: tuple[str, ...] = ()) -> None:  # noqa: ANN001
    for x, y in zip(a_infos, b_infos, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            assert torch.allclose(x[k], y[k], rtol=tol, atol=tol), k
    for (name, p), q in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        if p.is_floating_point() and not name.startswith(skip):
            assert torch.allclose(p, q, rtol=tol, atol=tol), name


@pytest.mark.parametrize(
    "name, settings",
    [
        ("sac", {}),
        ("sac", {"caps": True, "policy_delay": 2}),
        ("sac", {"alpha": 0.2}),
        ("sac", {"gsde": True}),
        ("sac", {"dist": "beta"}),
        ("sac", {"target_every": 2, "policy_delay": 3}),
        ("tqc", {}),
        ("crossq", {"caps": True}),
        ("td3", {}),
        ("td3", {"caps": True}),
        ("ddpg", {}),
    ],
)
def test_the_traceable_update_is_the_eager_update(name, settings):
    """What --compile compiles (torch.func gradients, Adam on the optimizers' own state), run
    eagerly: the same losses and weights as the update with backward and torch's Adam."""
    eager, eager_infos = trained(name, "eager", **settings)
    traced, traced_infos = trained(name, "traceable", **settings)
    same(eager, eager_infos, traced, traced_infos, tol=1e-5 if name != "crossq" else 1e-4,
         skip=PRE_NORM_BIASES)


def test_compile_without_a_cpp_compiler_is_one_sentence(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(
        HelmsmanError, match="--compile needs a C\\+\\+ compiler on CPU.*drop --compile"
    ):
        compile_update(lambda batch, index: {}, CPU)


@pytest.mark.parametrize("inner", [AssertionError(), RuntimeError("bad stride\nmore")])
def test_a_failed_compile_is_one_sentence_even_without_a_message(monkeypatch, inner):
    """Inductor's own assertions can fail with no message (seen with max-autotune's templates);
    the sentence still names the error and the way out."""

    def failing(fn, **kwargs):
        def run(*args):
            failed = torch._dynamo.exc.BackendCompilerFailed  # its arguments vary across torch
            exc = failed.__new__(failed)
            exc.inner_exception = inner
            raise exc
        return run

    monkeypatch.setattr(torch, "compile", failing)
    call = compile_update(lambda batch, index: {}, CPU)
    first = str(inner).splitlines()[0] if str(inner) else "no message"
    with pytest.raises(HelmsmanError, match=f"{type(inner).__name__}: {first}.*--no-compile"):
        call(None, 0)


def test_the_target_moves_every_target_every_updates():
    """SAC's ``target_every``: the Polyak step at the update indices it divides only; the
    compiled update sees the index modulo the policy delay's and the interval's lcm."""
    from helmsman.training.offpolicy import update_period

    spec = ALGORITHMS["sac"]
    cfg = spec.make_config("Pendulum-v1", None, hidden=(8, 8), batch_size=32, target_every=2,
                           policy_delay=3)
    assert update_period(cfg) == 6
    assert update_period(spec.make_config("Pendulum-v1", None)) == 1
    torch.manual_seed(0)
    algo = spec.build(cfg, 3, 1, np.array([-2.0]), np.array([2.0]), CPU)
    moved = []
    for i, batch in enumerate(batches(5)):
        before = [p.clone() for p in algo.agent.critic_target.parameters()]
        algo.update(batch, i)
        after = list(algo.agent.critic_target.parameters())
        moved.append(any(not torch.equal(a, b) for a, b in zip(before, after, strict=True)))
    assert moved == [True, False, True, False, True]
    with pytest.raises(HelmsmanError, match="target_every must be at least 1"):
        spec.train(spec.make_config("Pendulum-v1", None, target_every=0, run_dir="unused"))


# three short runs that compile (inductor's cache makes the second and third quick)
@pytest.mark.slow
@pytest.mark.skipif(
    not shutil.which("g++") and not shutil.which("c++"), reason="inductor needs a C++ compiler"
)
def test_a_compiled_run_is_stored_and_resumes_exactly(tmp_path):
    from conftest import SMALL

    from helmsman.training.checkpoints import load_checkpoint
    from helmsman.training.metrics import read_metrics
    from helmsman.training.runs import RunDir

    spec = ALGORITHMS["crossq"]
    def cfg(d):
        settings = {**SMALL, "steps": 400, "critic_hidden": (32, 32), "compile": True}
        return spec.make_config("Pendulum-v1", None, run_dir=str(d), **settings)

    a, b = tmp_path / "a", tmp_path / "b"
    spec.train(cfg(a))
    spec.train(cfg(b), stop_at=300)
    resumed = spec.config_from_run(b)
    assert resumed.compile  # stored in config.json, so the resume compiles too
    spec.train(resumed, resume=True)
    ma, mb = (
        {k: v for k, v in read_metrics(p).items() if not k.startswith("time/")} for p in (a, b)
    )
    assert ma == mb
    la, lb = load_checkpoint(RunDir(a).last), load_checkpoint(RunDir(b).last)
    for key, value in la["agent"].items():
        assert torch.equal(value, lb["agent"][key]), key


def test_each_compiled_update_gets_a_code_object_of_its_own():
    """Dynamo keeps at most recompile_limit graphs per code object; every run builds its update
    from the same source, so without a fresh code object the fifth run in one process would run
    eager (measured: SAC's fifth compile_update in a process compiled nothing)."""
    from helmsman.training.compile import fresh_code

    def make(k):
        return lambda x: x + k

    a, b = make(1), make(2)
    fa, fb = fresh_code(a), fresh_code(b)
    assert (
        a.__code__ is b.__code__
        and fa.__code__ is not fb.__code__
        and fa.__code__ is not a.__code__
    )
    assert fa(1) == 2 and fb(1) == 3  # the same function, closures kept
    assert fresh_code(max) is max  # a builtin (no code object) is returned as it is
