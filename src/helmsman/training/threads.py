"""Torch CPU threads: how many a run uses, chosen from the cores other processes leave free.

torch's OpenMP threads spin-wait, so on cores that another process keeps busy extra threads
slow a run down, while on idle cores they help (benchmarks/RESULTS.md, "Thread count"). The
count is read from ``/proc/stat``: the cores of this process's affinity minus what the rest of
the machine used over a window. :class:`ThreadChoice` makes that choice for a run and again at
every log row; :func:`free_cores` sizes a local Ray for ``helmsman tune``; :func:`torch_threads`
sets a count for a block.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch

Mark = tuple[float, float, float]
"""``(wall seconds, CPU-seconds the machine was busy, CPU-seconds of this process)``."""


class ThreadChoice:
    """The torch CPU thread count of a run: ``cfg.threads`` when set, else chosen, and chosen again
    at every log row, from the cores that other processes leave free.

    On shared cores extra OpenMP threads spin-wait against other processes (see the module
    docstring), so the choice is the affinity's cores minus what the rest of the machine
    used since the last choice (``/proc/stat`` less this process's own CPU time), at least one;
    networks too small to split (width x batch under :data:`SMALL_WORK`) always get one. With
    ``OMP_NUM_THREADS`` set, torch's own count is kept.
    """

    SMALL_WORK = 128 * 256

    def __init__(self, cfg: Any) -> None:
        widths = [w for name in ("hidden", "critic_hidden") for w in getattr(cfg, name, ())]
        work = max(widths, default=0) * getattr(cfg, "batch_size", 1)
        self.cores = _cores()
        omp = torch.get_num_threads() if "OMP_NUM_THREADS" in os.environ else 0
        self.fixed = cfg.threads or omp
        if not self.fixed and (work < self.SMALL_WORK or self.cores == 1):
            self.fixed = 1
        self.current = self.fixed or 1
        self._mark: Mark | None = None

    def start(self) -> int:
        """The count to start with (a short look at the machine when it is chosen)."""
        if not self.fixed:
            self._mark = _busy_mark()
            time.sleep(0.2)
            self.current = self._choose()
        return self.current

    def adjust(self) -> int:
        """Choose again from what the machine did since the last choice; returns the count in
        use."""
        if not self.fixed:
            count = self._choose()
            if count != self.current:
                torch.set_num_threads(count)
                self.current = count
        return self.current

    def _choose(self) -> int:
        mark = _busy_mark()
        if self._mark is None or mark[0] <= self._mark[0]:
            self._mark = mark
            return self.current
        count = _free_between(self.cores, self._mark, mark)
        self._mark = mark
        return count


def free_cores(window: float = 0.2) -> int:
    """The cores of this process's affinity that the rest of the machine left free over the next
    ``window`` seconds (at least 1), by the rule the thread choice uses."""
    start = _busy_mark()
    time.sleep(window)
    return _free_between(_cores(), start, _busy_mark())


def _free_between(cores: int, start: Mark, end: Mark) -> int:
    """The cores of ``cores`` that the rest of the machine left free between two marks."""
    wall, busy, own = (b - a for a, b in zip(start, end, strict=True))
    if wall <= 0:
        return cores
    others = max(0.0, busy - own) / wall  # cores the rest of the machine kept busy
    # a neighbour that keeps more than half a core busy takes that core
    return int(min(cores, max(1.0, math.floor(cores - others + 0.5))))


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _busy_mark() -> Mark:
    """``(wall seconds, CPU-seconds the machine was busy, CPU-seconds of this process)`` now."""
    busy = 0.0
    try:
        with open("/proc/stat") as f:
            fields = [float(x) for x in f.readline().split()[1:]]
        ticks = os.sysconf("SC_CLK_TCK")
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)  # idle + iowait
        busy = (sum(fields[:7]) - idle) / ticks  # user .. softirq; not steal (the hypervisor's)
    except (OSError, ValueError, IndexError):
        pass  # no /proc: every choice keeps the last one
    return time.monotonic(), busy, time.process_time()


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch CPU threads (0 leaves torch's setting), restoring it after.

    On shared cores torch's OpenMP threads spin-wait against other processes; one thread then
    runs small networks faster (benchmarks/RESULTS.md, "Thread count").
    """
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


__all__ = ["ThreadChoice", "free_cores", "torch_threads"]
