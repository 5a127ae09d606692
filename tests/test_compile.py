"""--compile: torch.compile of the whole off-policy update, the same numbers as eager within
float32 reordering, and one sentence where it cannot compile."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from helmsman.algos import ALGORITHMS
from helmsman.buffers import Batch
from helmsman.errors import HelmsmanError
from helmsman.nets import compile_update

CPU = torch.device("cpu")


def batches(n: int) -> list[Batch]:
    g = torch.Generator().manual_seed(3)
    return [Batch(torch.randn(32, 3, generator=g), torch.rand(32, 1, generator=g) * 2 - 1,
                  torch.randn(32, generator=g), torch.randn(32, 3, generator=g), torch.zeros(32), torch.zeros(32))
            for _ in range(n)]


def trained(name: str, compiled: bool) -> tuple[torch.nn.Module, list[dict]]:
    spec = ALGORITHMS[name]
    cfg = spec.make_config("Pendulum-v1", None, hidden=(32, 32), batch_size=32, **(
        {"critic_hidden": (32, 32)} if name == "crossq" else {}))
    torch.manual_seed(0)
    algo = spec.build(cfg, 3, 1, np.array([-2.0]), np.array([2.0]), CPU)
    update = compile_update(algo.update, CPU) if compiled else algo.update
    torch.manual_seed(1)  # the same eps draws in both
    infos = [update(batch, i) for i, batch in enumerate(batches(4))]
    return algo.agent, infos


@pytest.mark.slow  # about 30 s of inductor compiling on 2 cores
@pytest.mark.skipif(not shutil.which("g++") and not shutil.which("c++"), reason="inductor needs a C++ compiler")
def test_a_compiled_crossq_update_matches_eager():
    import torch._inductor.config as inductor_config

    eager, eager_infos = trained("crossq", False)
    with inductor_config.patch(fallback_random=True):  # eager's random streams (inductor has its own)
        comp, comp_infos = trained("crossq", True)
    for a, b in zip(eager_infos, comp_infos, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            assert torch.allclose(a[k], b[k], rtol=1e-3, atol=1e-4), k
    for (name, p), q in zip(eager.state_dict().items(), comp.state_dict().values(), strict=True):
        if p.is_floating_point():
            assert torch.allclose(p, q, rtol=1e-3, atol=1e-4), name
    assert all(torch.isfinite(v).all() for info in comp_infos for v in info.values())


def test_compile_without_a_cpp_compiler_is_one_sentence(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(HelmsmanError, match="--compile needs a C\\+\\+ compiler on CPU.*drop --compile"):
        compile_update(lambda batch, index: {}, CPU)


@pytest.mark.slow  # three short runs that compile (inductor's cache makes the second and third quick)
@pytest.mark.skipif(not shutil.which("g++") and not shutil.which("c++"), reason="inductor needs a C++ compiler")
def test_a_compiled_run_is_stored_and_resumes_exactly(tmp_path):
    from conftest import SMALL

    from helmsman.checkpoints import load_checkpoint
    from helmsman.metrics import read_metrics
    from helmsman.runs import RunDir

    spec = ALGORITHMS["crossq"]
    cfg = lambda d: spec.make_config("Pendulum-v1", None, run_dir=str(d), **{  # noqa: E731
        **SMALL, "steps": 400, "critic_hidden": (32, 32), "compile": True})
    a, b = tmp_path / "a", tmp_path / "b"
    spec.train(cfg(a))
    spec.train(cfg(b), stop_at=300)
    resumed = spec.config_from_run(b)
    assert resumed.compile  # stored in config.json, so the resume compiles too
    spec.train(resumed, resume=True)
    ma, mb = ({k: v for k, v in read_metrics(p).items() if not k.startswith("time/")} for p in (a, b))
    assert ma == mb
    la, lb = load_checkpoint(RunDir(a).last), load_checkpoint(RunDir(b).last)
    for key, value in la["agent"].items():
        assert torch.equal(value, lb["agent"][key]), key
