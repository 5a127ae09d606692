"""Where an update's time goes, per kernel (issue 44, item 2): torch.profiler over the update
as ``--compile`` (or eager) runs it, grouped by operator, beside the matrix products' throughput
on this CPU in float32 and bfloat16 at the update's widths.

Random transitions of HalfCheetah's shapes (17-d observations, 6-d actions), batch 256, the
algorithm's HalfCheetah settings at ``--width`` (the critics' width; SAC's and TD3's actor too).

    python -m benchmarks.update_profile --algo sac --width 256
    python -m benchmarks.update_profile --algo crossq --width 512 --precision bf16
    python -m benchmarks.update_profile --algo sac --skip-guards       # a knob that did not pay
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
import tyro

from benchmarks.common import machine, run_main
from benchmarks.update_rate import fresh_update
from helmsman.tools.report import markdown_table
from helmsman.training.offpolicy import compiled_update
from helmsman.training.precision import autocast


@dataclass(frozen=True)
class Args:
    algo: str = "sac"
    width: int = 256
    mode: str = "compile"
    """compile (what --compile and auto's compile run) or eager."""
    precision: str = "float32"
    threads: int = 2
    updates: int = 200
    """Updates timed; the profile covers 50 more."""
    rows: int = 12
    skip_guards: bool = False
    """After warm-up, ``torch.compiler.set_stance(skip_guard_eval_unsafe=True)`` (dynamo's guard
    check skipped)."""
    cpp_wrapper: bool = False
    """Inductor's C++ wrapper around the compiled kernels."""


def per_call_us(fn: Callable[[], object], n: int = 500) -> float:
    for _ in range(20):
        fn()
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - start) / n * 1e6


def product_rates(width: int) -> list[list[object]]:
    """GFLOP/s of a ``width``-square product and of two batched (the critic ensemble's bmm), in
    float32 and bfloat16, on this machine's threads."""
    rows: list[list[object]] = []
    for dtype in (torch.float32, torch.bfloat16):
        a, b = torch.randn(256, width, dtype=dtype), torch.randn(width, width, dtype=dtype)
        a2, b2 = torch.randn(2, 512, width, dtype=dtype), torch.randn(2, width, width, dtype=dtype)
        mm = per_call_us(lambda a=a, b=b: torch.mm(a, b))
        bmm = per_call_us(lambda a2=a2, b2=b2: torch.bmm(a2, b2))
        rows.append([str(dtype).replace("torch.", ""), f"256x{width}x{width}",
                     f"{2 * 256 * width * width / mm / 1e3:.0f}",
                     f"2x512x{width}x{width}", f"{2 * 2 * 512 * width * width / bmm / 1e3:.0f}"])
    return rows


def adam_alone(built) -> tuple[float, int, float]:  # noqa: ANN001
    """``(ms, parameters, GB/s)``: the compiled update's Adam steps alone (:class:`AdamStep` of
    every optimizer on copies of its parameters and state, compiled as one function), and the
    memory rate of a large out-of-place add on this machine's threads. Adam reads a parameter,
    its gradient and two moments and writes three of them: 28 bytes a float32 parameter, a
    floor no product count sees."""
    from helmsman.core.optim import AdamStep

    steps, grads = [], []
    for opt in built.optimizers.values():
        params = [p.detach().clone() for g in opt.param_groups for p in g["params"]]
        copy = torch.optim.Adam(params, lr=opt.param_groups[0]["lr"])
        steps.append(AdamStep(copy))
        grads.append([torch.randn_like(p) * 1e-3 for p in params])

    def all_steps() -> None:
        for step, g in zip(steps, grads, strict=True):
            step(g)

    compiled = torch.compile(all_steps, dynamic=False)
    ms = per_call_us(compiled, 200) / 1e3
    n = sum(p.numel() for s in steps for p in s.params())
    a, b = torch.randn(16_000_000), torch.randn(16_000_000)
    out = torch.empty_like(a)
    add_us = per_call_us(lambda: torch.add(a, b, out=out), 50)
    return ms, n, 3 * 4 * a.numel() / add_us / 1e3


def update_gflop(built, cfg, buffer) -> float:  # noqa: ANN001
    """GFLOP of one eager update, averaged over a policy-delay cycle (torch's flop counter)."""
    from torch.utils.flop_counter import FlopCounterMode

    delay = getattr(cfg, "policy_delay", 1)
    total = 0
    for i in range(delay):
        with FlopCounterMode(display=False) as counter:
            built.update(buffer.sample(256), i)
        total += counter.get_total_flops()
    return total / delay / 1e9


def main() -> None:
    args = tyro.cli(Args)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    built, buffer, cfg = fresh_update(args.algo, args.width)
    device = torch.device("cpu")
    if args.cpp_wrapper:
        import torch._inductor.config as inductor_config

        inductor_config.cpp_wrapper = True
    update = compiled_update(built, cfg, device) if args.mode == "compile" else built.update
    batches = [buffer.sample(256) for _ in range(args.updates + 80)]
    with autocast(args.precision, device):
        for i in range(20):
            update(batches[i], i)
        if args.skip_guards:
            torch.compiler.set_stance("default", skip_guard_eval_unsafe=True)
        start = time.perf_counter()
        for i in range(20, 20 + args.updates):
            update(batches[i], i)
        ms = (time.perf_counter() - start) / args.updates * 1e3
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            for i in range(20 + args.updates, 70 + args.updates):
                update(batches[i], i)
    events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in events)
    rows = [[e.key[:60], f"{e.self_cpu_time_total / 50 / 1e3:.3f}",
             f"{100 * e.self_cpu_time_total / total:.1f}", f"{e.count / 50:g}"]
            for e in events[:args.rows]]
    print(f"{args.algo}, width {args.width}, {args.mode}, {args.precision}: {ms:.2f} ms per "
          f"update over {args.updates}; {machine()}\n")
    print(markdown_table(["operator", "ms per update (self)", "% of profiled", "calls per update"],
                         rows))
    rates = product_rates(args.width)
    print("\nmatrix products on this machine, GFLOP/s\n")
    print(markdown_table(["dtype", "product", "GFLOP/s", "batched (2 critics)", "GFLOP/s"], rates))
    torch.manual_seed(0)
    counted, count_buffer, count_cfg = fresh_update(args.algo, args.width)
    gflop = update_gflop(counted, count_cfg, count_buffer)
    rate = float(rates[0 if args.precision == "float32" else 1][4])
    print(f"\n{gflop:.3f} GFLOP per update; at the batched product's {rate:.0f} GFLOP/s the "
          f"floor is {gflop / rate * 1e3:.2f} ms, and the update took {ms:.2f} ms "
          f"({ms / (gflop / rate * 1e3):.2f}x the floor)")
    adam_ms, n, gbps = adam_alone(counted)
    print(f"Adam steps alone, compiled: {adam_ms:.2f} ms per update for {n:,} parameters "
          f"({28 * n / 1e6:.1f} MB moved; {28 * n / adam_ms / 1e6:.1f} GB/s against a large "
          f"add's {gbps:.1f} GB/s): products plus Adam at those rates, "
          f"{gflop / rate * 1e3 + 28 * n / gbps / 1e6:.2f} ms")


if __name__ == "__main__":
    run_main(main)
