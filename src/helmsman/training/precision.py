"""Precision of the updates (``--precision``): which matrix products run in bfloat16, decided once
per run, and the autocast context the update runs in.

The loop enters :func:`autocast` around each update and nowhere else; networks return float32
outputs, so losses, targets and log-probabilities stay float32 whatever the products were.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

PRECISIONS = ("float32", "bf16", "auto")
BF16_MIN_WIDTH = 512
"""``--precision auto`` uses bfloat16 from this hidden width on, on hardware with bfloat16
matrix units (benchmarks/RESULTS.md, "bfloat16"); narrower products gain too little to pay."""


def has_bf16_units(device: torch.device) -> bool:
    """Whether ``device`` multiplies bfloat16 matrices in hardware: AMX or AVX512-BF16 CPUs,
    CUDA GPUs of compute capability 8.0 (Ampere) or later."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        with open("/proc/cpuinfo") as f:
            flags = f.read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, device: torch.device, widths: Sequence[int],
                      images: bool = False) -> str:
    """``"bf16"`` or ``"float32"``: ``auto`` is bf16 on a device with bfloat16 units where the
    widest hidden layer is at least :data:`BF16_MIN_WIDTH`, or where the networks encode images
    (their convolutions are most of an update's products: pixel SAC's update ran 3.3x faster in
    bf16 on an AVX512-BF16 CPU, benchmarks/RESULTS.md "Pixel observations")."""
    if precision == "auto":
        wide = max(widths, default=0) >= BF16_MIN_WIDTH or images
        return "bf16" if wide and has_bf16_units(device) else "float32"
    return precision


def autocast(precision: str, device: torch.device) -> Any:
    """The context of an update at ``precision`` (resolved): bfloat16 autocast of the matrix
    products (weights, gradients and optimizer state stay float32, the master copy) or nothing.
    Every network of helmsman returns float32 outputs, so losses, targets, log-probabilities and
    entropies are computed in float32 whatever the products were."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")

