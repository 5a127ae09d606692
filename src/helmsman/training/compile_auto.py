"""``--compile auto`` (the off-policy default): whether compiling the update repays its compile
cost in the updates a session has left, the per-machine record of compile costs and speed-ups
that decision reads, and inductor's persistent caches in the user cache folder.

The decision is made once, at the start of a session, before any update runs, so a run never
switches between eager and compiled rounding in the middle of a session:

* ``HELMSMAN_COMPILE_AUTO=eager`` in the environment makes auto eager (test suites and CI, whose
  long runs are cut early and must not spend minutes compiling);
* a run forced either way (``--compile`` / ``--no-compile``) does as told;
* a resumed run keeps the decision it recorded in its checkpoint (a run that compiled keeps
  compiling; one that ran eager stays eager unless ``--steps`` extended it, which decides again);
* otherwise: fewer than :data:`MIN_UPDATES` updates left is eager without measuring anything
  (tests, short runs); else the eager update is timed on a *separate* copy of the algorithm built
  under a forked RNG from a synthetic batch (the run's own networks, optimizers and random
  streams are untouched, so the run is the same whichever way it was decided), and compiling is
  chosen when ``(eager - compiled) * updates_left > compile_cost * MARGIN``.

The compile cost and the compiled speed-up come from ``compile-costs.json`` in the user cache
folder (written after every compile, keyed by torch version, CPU, device, algorithm and shapes),
else from conservative defaults (:data:`DEFAULT_COMPILE_S`, :data:`DEFAULT_SPEEDUP`). The
record's speed-up is measured in pairs: each of its compiled updates is followed by one eager
update of the probe's copy, so both see the same load (a speed-up taken from an eager time
measured idle and a compiled one measured beside a neighbour's compile once read 0.3x and kept
every later run eager). Inductor's FX graph and AOT autograd caches live beside it, so the
second run of the same shapes compiles from the cache in seconds and its record says so.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

MIN_UPDATES = 5_000
"""Below this many updates left, auto runs eager without timing anything."""
DEFAULT_COMPILE_S = 60.0
"""The compile cost assumed where this machine has no record (a cold inductor cache)."""
DEFAULT_SPEEDUP = 1.3
"""Eager time / compiled time assumed where this machine has no record."""
MARGIN = 2.0
"""The saving must exceed the compile cost this many times over (the timings are noisy)."""
PROBE_WARMUP, PROBE_UPDATES = 3, 9
"""Eager updates run before timing, and timed one by one (their median), on the probe copy: the
first updates of a process pay one-time set-up several times over."""
RECORD_UPDATES = 20
"""Compiled updates timed after the compiling ones, for the record's time per update; each is
paired with one eager update of the probe's copy where there is one."""


@dataclass(frozen=True)
class Costs:
    """What the decision weighs: seconds per eager and per compiled update, seconds to compile,
    and where the last two came from (``record`` or ``default``)."""

    eager_s: float
    compiled_s: float
    compile_s: float
    source: str = "default"


@dataclass(frozen=True)
class Decision:
    """``compile`` or not, and the sentence that says why (printed and written to the run)."""

    compile: bool
    reason: str
    updates_left: int = 0
    costs: Costs | None = None

    def entry(self, steps: int) -> dict[str, Any]:
        """What the checkpoint and ``config.json`` keep: the decision and the run length
        it was made for (a resume to more steps decides again)."""
        out = {"compile": self.compile, "reason": self.reason, "steps": steps,
               "updates_left": self.updates_left}
        return out | ({"costs": asdict(self.costs)} if self.costs else {})


def decide(updates_left: int, costs: Costs, margin: float = MARGIN) -> Decision:
    """Compile when the time it saves over ``updates_left`` updates beats ``margin`` times its
    cost."""
    saving = (costs.eager_s - costs.compiled_s) * updates_left
    figures = (f"{updates_left:,} updates at {costs.eager_s * 1e3:.2f} ms eager vs "
               f"{costs.compiled_s * 1e3:.2f} ms compiled save {saving:.0f} s; compiling costs "
               f"{costs.compile_s:.0f} s ({costs.source})")
    if saving > costs.compile_s * margin:
        return Decision(True, f"compiling: {figures}", updates_left, costs)
    return Decision(False, f"eager: {figures}, under {margin:g}x", updates_left, costs)


def choose(cfg: Any, updates_left: int, recorded: dict | None,
           probe: Callable[[], Costs]) -> Decision:
    """The session's decision for ``cfg.compile`` (True, False or ``"auto"``); ``recorded`` is
    the checkpoint's earlier decision, ``probe`` measures the costs when they are needed."""
    if cfg.compile is True or cfg.compile is False:
        return Decision(cfg.compile, "--compile" if cfg.compile else "--no-compile", updates_left)
    if recorded is not None and (recorded["compile"] or recorded.get("steps") == cfg.steps):
        reason = str(recorded["reason"])
        while reason.startswith("as recorded (") and reason.endswith(")"):  # a resumed resume
            reason = reason[len("as recorded ("):-1]
        return Decision(bool(recorded["compile"]), f"as recorded ({reason})", updates_left)
    if os.environ.get("HELMSMAN_COMPILE_AUTO") == "eager":
        return Decision(False, "eager: HELMSMAN_COMPILE_AUTO=eager", updates_left)
    if getattr(cfg, "lr_schedule", "constant") != "constant":
        return Decision(False, "eager: a learning-rate schedule would recompile the update",
                        updates_left)
    if updates_left < MIN_UPDATES:
        return Decision(False, f"eager: {updates_left:,} updates left, under {MIN_UPDATES:,}",
                        updates_left)
    try:
        costs = probe()
    except Exception as exc:  # a probe that cannot run leaves the run as it was: eager
        return Decision(False, f"eager: the update could not be timed ({type(exc).__name__})",
                        updates_left)
    return decide(updates_left, costs)


def median_time(update: Callable[[int], Any], device: torch.device) -> float:
    """The median seconds of :data:`PROBE_UPDATES` calls ``update(i)`` after
    :data:`PROBE_WARMUP` untimed ones."""
    for i in range(PROBE_WARMUP):
        update(i)
    return _median([timed(update, PROBE_WARMUP + i, device) for i in range(PROBE_UPDATES)])


def timed(update: Callable[[int], Any], index: int, device: torch.device) -> float:
    """Seconds of one call ``update(index)``, the device synchronized before and after."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    update(index)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start


# -- the per-machine record ------------------------------------------------------------------------
def compile_flags(argv: list[str]) -> list[str]:
    """``argv`` with ``--compile`` alone as ``--compile True`` and ``--no-compile`` as
    ``--compile False`` (the field also takes ``auto``; true/false in any case)."""
    words = {"true": "True", "false": "False", "auto": "auto"}
    out: list[str] = []
    for i, arg in enumerate(argv):
        following = argv[i + 1] if i + 1 < len(argv) else None
        if arg == "--no-compile":
            out += ["--compile", "False"]
        elif arg == "--compile" and (following is None or following.lower() not in words):
            out += ["--compile", "True"]
        elif out and out[-1] == "--compile" and arg.lower() in words and argv[i - 1] == "--compile":
            out.append(words[arg.lower()])
        elif arg.startswith("--compile=") and arg[10:].lower() in words:
            out += ["--compile", words[arg[10:].lower()]]
        else:
            out.append(arg)
    return out


def cache_folder() -> Path:
    """helmsman's user cache folder: ``$HELMSMAN_CACHE_DIR``, else ``$XDG_CACHE_HOME/helmsman``,
    else ``~/.cache/helmsman``."""
    own = os.environ.get("HELMSMAN_CACHE_DIR")
    if own:
        return Path(own)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "helmsman"


def enable_persistent_caches() -> None:
    """Inductor's FX graph cache and AOT autograd cache on, in ``cache_folder()/inductor``; each
    only where the user has not set its environment variable (theirs wins). Guarded: older
    torch versions lack some of these settings."""
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(cache_folder() / "inductor"))
    settings = (("torch._inductor.config", "fx_graph_cache", "TORCHINDUCTOR_FX_GRAPH_CACHE"),
                ("torch._functorch.config", "enable_autograd_cache",
                 "TORCHINDUCTOR_AUTOGRAD_CACHE"))
    import importlib

    for module, name, env in settings:
        if env in os.environ:
            continue
        try:
            config = importlib.import_module(module)
        except ImportError:
            continue
        if hasattr(config, name):
            setattr(config, name, True)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def record_key(name: str, cfg: Any, obs_dim: int, action_dim: int, device: torch.device) -> str:
    """What a compile cost depends on: torch, the CPU (or GPU), the algorithm and the shapes of
    its update (not the thread count, which ``--threads 0`` changes with the machine's load;
    the record's speed-up is a ratio, which the threads move far less)."""
    where = (torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_model())
    shapes = [getattr(cfg, k, None) for k in
              ("hidden", "actor_hidden", "critic_hidden", "batch_size", "precision",
               "policy_delay", "n_critics", "n_step")]
    return "|".join(map(str, [torch.__version__, where, device.type, name, obs_dim, action_dim,
                              *shapes]))


def read_record(key: str) -> dict | None:
    """This machine's record for ``key``, or None (no file, an unreadable one, no entry)."""
    try:
        entry = json.loads((cache_folder() / "compile-costs.json").read_text()).get(key)
    except (OSError, ValueError, AttributeError):
        return None
    return entry if isinstance(entry, dict) else None


def write_record(key: str, entry: dict) -> None:
    """Store ``entry`` under ``key`` (a failure to write only loses the record)."""
    path = cache_folder() / "compile-costs.json"
    try:
        table = json.loads(path.read_text()) if path.exists() else {}
        if not isinstance(table, dict):
            table = {}
        table[key] = entry
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(table, indent=1, sort_keys=True))
        tmp.replace(path)
    except (OSError, ValueError):
        pass


def costs_from(eager_s: float, record: dict | None) -> Costs:
    """The decision's costs: the eager time measured now, the rest recorded or assumed."""
    if record is None:
        return Costs(eager_s, eager_s / DEFAULT_SPEEDUP, DEFAULT_COMPILE_S, "default")
    speedup = max(float(record["eager_s"]) / max(float(record["compiled_s"]), 1e-9), 1.0)
    return Costs(eager_s, eager_s / speedup, float(record["compile_s"]), "recorded")


class Recorder:
    """A compiled update that times its first ``period + RECORD_UPDATES`` calls, then writes
    the record and steps aside: the compiled time per update is the median of the last
    :data:`RECORD_UPDATES` // 2 of them, the compile cost what all of them took beyond that
    (dynamo may compile again at the second or third call, when the optimizers' state exists).

    ``eager_once(index)`` (seconds of one eager update of a copy that is not the run's, under a
    forked RNG) is called after each of the last :data:`RECORD_UPDATES` compiled calls, so that the
    record's eager and compiled medians are taken side by side; without it the eager time is
    ``eager_s`` (the probe's, measured before compiling) or, with neither, the default speed-up."""

    def __init__(self, update: Callable[..., Any], period: int, key: str, eager_s: float | None,
                 device: torch.device, eager_once: Callable[[int], float] | None = None) -> None:
        self.update, self.period, self.key, self.eager_s = update, period, key, eager_s
        self.device, self.eager_once = device, eager_once
        self.times: list[float] = []
        self.eager_times: list[float] = []

    def __call__(self, batch: Any, index: int) -> Any:
        if len(self.times) >= self.period + RECORD_UPDATES:
            return self.update(batch, index)
        start = time.perf_counter()
        out = self.update(batch, index)
        if self.device.type == "cuda":  # only while recording
            torch.cuda.synchronize(self.device)
        self.times.append(time.perf_counter() - start)
        if self.eager_once is not None and len(self.times) > self.period:
            self.eager_times.append(self.eager_once(index))
        if len(self.times) == self.period + RECORD_UPDATES:
            self._write()
            self.eager_once = None  # the copy can go
        return out

    def _write(self) -> None:
        half = RECORD_UPDATES // 2
        compiled_s = _median(self.times[-half:])
        if self.eager_times:
            eager_s = _median(self.eager_times[-half:])
        else:
            eager_s = self.eager_s if self.eager_s is not None else compiled_s * DEFAULT_SPEEDUP
        compile_s = max(sum(self.times) - compiled_s * len(self.times), 0.0)
        write_record(self.key, {"compile_s": compile_s, "compiled_s": compiled_s,
                                "eager_s": eager_s, "paired": bool(self.eager_times),
                                "when": time.strftime("%Y-%m-%d %H:%M:%S")})


def _median(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[len(ordered) // 2]


def note(decision: Decision, run: Any, steps: int) -> None:
    """Add the decision to the run's ``config.json`` (``"compile"``, as a stop rule's
    ``"stopped"``: each session writes its own), and print it where it weighed costs or chose to
    compile (a short run's eager needs no line of its own)."""
    from helmsman.training.checkpoints import atomic_write

    if decision.costs is not None or decision.compile:
        print(f"note: compile auto: {decision.reason}.", file=sys.stderr)
    try:
        payload = json.loads(run.config.read_text())
        payload["compile"] = decision.entry(steps)
        atomic_write(run.config, json.dumps(payload, indent=2))
    except (OSError, ValueError):
        pass
