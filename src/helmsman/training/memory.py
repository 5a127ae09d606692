"""Freed memory kept for reuse by glibc's malloc, for runs whose updates move large tensors.

A pixel update allocates and frees tensors of tens of MB at every step (a batch of 256 stacks of
three 84x84 RGB frames is 65 MB as float32, each convolution's output about as much). glibc
serves an allocation that large with a fresh ``mmap`` and unmaps it when it is freed, so every
update pays the kernel to map and zero new pages: on the 2-core machine of benchmarks/RESULTS.md
("Pixel observations") 40% of pixel SAC's CPU time went there, and keeping the freed memory cut
the encoder's forward and backward 3x. :func:`keep_freed_memory` tells malloc to take every
allocation from its heap and not to give the heap back, so the second update reuses the
first's pages. The process then keeps its peak memory until it exits, which a training run
does anyway; ``HELMSMAN_MALLOC=system`` leaves malloc as it is.
"""

from __future__ import annotations

import ctypes
import os
import platform

M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
TRIM_THRESHOLD = 1 << 30
"""Free memory at the heap's top that malloc may still hand back to the system (1 GiB)."""


def keep_freed_memory() -> bool:
    """Have glibc keep freed memory for the next allocation (see the module docstring); whether
    it did (False off glibc, or with ``HELMSMAN_MALLOC=system``). Idempotent."""
    if os.environ.get("HELMSMAN_MALLOC", "") == "system" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))


__all__ = ["keep_freed_memory"]
