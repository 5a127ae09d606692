"""Export a trained policy to ONNX or TorchScript for deployment, and check the exported file.

The exported graph is the policy's ``deterministic_action``: raw observations ``obs: [B, obs_dim]``
(float32, any ``B``) to actions in the environment's units ``action: [B, A]`` (float32), with the
observation normalization and the mapping onto the action bounds inside it, so the robot side
needs nothing but the file and an ONNX runtime (or LibTorch). The graph ends on a clamp to the
env's float32 bounds: ``c + s * tanh(.)`` rounded in float32 can otherwise land one ulp outside.

Beside the file, ``NAME.json`` states the contract (input and output names, shapes, bounds, env
id, algorithm, checkpoint step) and the result of the check run right after exporting: the
exported file, loaded back (onnxruntime, ``torch.jit.load``), against the Python policy on a batch
of observations drawn from the observation space where it is bounded, else around the observation
normalizer's statistics, with some very large ones so that squashing saturates.

ONNX goes through ``torch.onnx.export(..., dynamo=True)`` (``torch.export`` underneath), the
default and supported exporter since torch 2.9; the TorchScript-based one is deprecated there.
TorchScript files come from ``torch.jit.trace``, itself deprecated in recent torch releases but
what LibTorch (C++) loads; its deprecation warnings are silenced here.

With a deployment filter (:mod:`helmsman.core.filters`; by default the run's own
``--action-filter``) the graph is :class:`FilteredPolicy`: it also takes ``prev_action: [B, A]``
(its own ``action`` output of the step before, env units) and ``episode_start: [B, 1]`` (1.0 on an
episode's first step, where the filter passes the action unfiltered as
:class:`~helmsman.core.filters.ActionFilter` does, and ignores ``prev_action``), and returns the
filtered ``action`` and the policy's unfiltered ``raw_action``. Its check compares both with the
Python policy driven through ``ActionFilter``.
"""

from __future__ import annotations

import json
import logging
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from helmsman.core.filters import ActionFilter, filter_step, parse_filter
from helmsman.errors import HelmsmanError

Format = Literal["onnx", "torchscript"]
SUFFIX: dict[str, str] = {"onnx": ".onnx", "torchscript": ".pt"}
INPUT_NAME, OUTPUT_NAME = "obs", "action"
# the extra names of a filtered graph
PREV_NAME, START_NAME, RAW_NAME = "prev_action", "episode_start", "raw_action"
# the extra names of a recurrent graph (its episode_start is START_NAME too)
STATE_NAME, NEXT_STATE_NAME = "h", "h_next"
SEQUENCE_STEPS = 200  # the recurrent check's sequence, an episode start at its middle
FRAME_CHECK_ROWS = 1_000
"""The recurrent check's observations when they are camera frames (more than
:data:`LARGE_OBSERVATION` numbers each): ``FRAME_CHECK_ROWS // SEQUENCE_STEPS`` sequences, where
the default 256 sequences of 84x84 frames would take tens of GB."""
LARGE_OBSERVATION = 4_096
ONNX_OPSET = 20
TOLERANCE = 1e-5  # max |exported - Python| the check accepts (float32 kernels differ by ~1e-7)
EXTREME = 1e6  # magnitude of the "very large" observations on unbounded dimensions
INSTALL_EXPORT = "pip install 'helmsman[export]'"


class DeployedPolicy(nn.Module):
    """``forward(obs: [B, obs_dim]) -> [B, A]``: ``policy.deterministic_action`` clamped to the
    env's float32 bounds. Any policy offering ``deterministic_action`` fits (squashed and clipped
    Gaussians, and an argmax over an action grid: both exporters handle argmax and gather)."""

    policy: Any  # a module with deterministic_action (declared for the type checker)
    low: torch.Tensor  # buffers
    high: torch.Tensor

    def __init__(self, policy: nn.Module, low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        self.policy = policy
        self.register_buffer("low", torch.as_tensor(np.asarray(low, dtype=np.float32)))
        self.register_buffer("high", torch.as_tensor(np.asarray(high, dtype=np.float32)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        action = self.policy.deterministic_action(obs)
        return torch.minimum(torch.maximum(action, self.low), self.high)


class MultiInputPolicy(nn.Module):
    """``forward(*inputs) -> [B, A]``, one input per key of a multi-input layout in its order
    (:class:`~helmsman.core.multi_input.InputLayout`: images ``[B, *shape]`` as raw ``uint8``,
    vectors ``[B, D]`` float32): the keys flattened and concatenated into the flat vector the
    policy was trained on (``uint8`` values are exact in float32), then :class:`DeployedPolicy`."""

    def __init__(self, deployed: DeployedPolicy, layout: Any) -> None:
        super().__init__()
        self.deployed, self.layout = deployed, layout

    @property
    def low(self) -> torch.Tensor:
        return self.deployed.low

    @property
    def high(self) -> torch.Tensor:
        return self.deployed.high

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        flat = [x.reshape(x.shape[0], -1).to(torch.float32) for x in inputs]
        return self.deployed(torch.cat(flat, dim=1))


def policy_layout(policy: nn.Module) -> Any:
    """The :class:`~helmsman.core.multi_input.InputLayout` of a multi-input policy (the layout of
    the encoder inside it), ``None`` for a policy of flat observations."""
    from helmsman.core.multi_input import MultiInputEncoder

    for module in policy.modules():
        if isinstance(module, MultiInputEncoder):
            return module.layout
    return None


def sample_key_inputs(layout: Any, space: gym.spaces.Box, policy: nn.Module, n: int,
                      seed: int = 0) -> tuple[np.ndarray, ...]:
    """One input per key of ``layout`` to check a multi-input export on: images uniform ``uint8``
    frames ``[n, *shape]``, vectors drawn by :func:`sample_observations` on their part of the
    flat ``space`` (float32 ``[n, D]``)."""
    rng = np.random.default_rng(seed)
    obs = sample_observations(space, policy, n, seed)
    out = []
    for key, part in layout.slices():
        if key.kind == "image":
            out.append(rng.integers(0, 256, (n, *key.shape), dtype=np.uint8))
        else:
            out.append(np.ascontiguousarray(obs[:, part]))
    return tuple(out)


class FilteredPolicy(nn.Module):
    """``forward(obs: [B, obs_dim], prev_action: [B, A], episode_start: [B, 1])
    -> (action, raw_action)``, both ``[B, A]`` in env units (a multi-input policy takes one input
    per key in place of ``obs``): ``raw_action`` is ``deployed``'s (a :class:`DeployedPolicy` or
    a :class:`MultiInputPolicy`), ``action`` that action through the filter ``kind:value``
    (:func:`~helmsman.core.filters.filter_step` on the ``[-1, 1]`` scale of the bounds) after
    ``prev_action``, clamped to the bounds; where ``episode_start > 0.5`` it is ``raw_action``
    itself, as an :class:`~helmsman.core.filters.ActionFilter` passes an episode's first action."""

    loc: torch.Tensor  # buffers (register_buffer), declared for the type checker
    scale: torch.Tensor

    def __init__(self, deployed: Any, kind: str, value: float) -> None:
        # deployed: a DeployedPolicy, MultiInputPolicy or RecurrentDeployedPolicy (its low, high)
        super().__init__()
        self.deployed = deployed
        self.kind, self.value = kind, float(value)
        low, high = deployed.low.double(), deployed.high.double()
        # as ActionFilter computes them (float64 from the float32 bounds), then in float32
        self.register_buffer("loc", ((high + low) / 2.0).float())
        self.register_buffer("scale", ((high - low) / 2.0).float())

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        *obs, prev_action, episode_start = inputs
        raw = self.deployed(*obs)
        return self.filtered(raw, prev_action, episode_start), raw

    def filtered(self, raw: torch.Tensor, prev_action: torch.Tensor,
                 episode_start: torch.Tensor) -> torch.Tensor:
        """``raw`` through the filter after ``prev_action``; ``raw`` itself at an episode's
        start."""
        unit = (raw - self.loc) / self.scale
        previous = (prev_action - self.loc) / self.scale
        filtered = self.loc + self.scale * filter_step(self.kind, self.value, unit, previous)
        filtered = torch.minimum(torch.maximum(filtered, self.deployed.low), self.deployed.high)
        return torch.where(episode_start > 0.5, raw, filtered)


class RecurrentDeployedPolicy(nn.Module):
    """``forward(obs: [B, obs_dim], h: [B, S], episode_start: [B, 1]) -> (action, h_next)``: a
    :class:`~helmsman.core.recurrent.RecurrentPolicy`'s deterministic step, the action clamped to
    the env's float32 bounds. ``h`` is the memory's state after the step before (zeros, or
    anything, on an episode's first step, where ``episode_start = 1`` zeroes it first); an LSTM's
    is ``(h, c)`` concatenated, ``S = 2 * hidden``, a GRU's ``h``, ``S = hidden``. Feed
    ``h_next`` back as ``h`` on the next step."""

    low: torch.Tensor  # buffers
    high: torch.Tensor

    def __init__(self, policy: Any, low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        self.policy = policy
        self.register_buffer("low", torch.as_tensor(np.asarray(low, dtype=np.float32)))
        self.register_buffer("high", torch.as_tensor(np.asarray(high, dtype=np.float32)))

    def forward(self, obs: torch.Tensor, h: torch.Tensor,
                episode_start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        action, h_next = self.policy.step(obs, h, episode_start.reshape(-1))
        return torch.minimum(torch.maximum(action, self.low), self.high), h_next


class RecurrentFilteredPolicy(nn.Module):
    """``forward(obs, h, prev_action, episode_start) -> (action, h_next, raw_action)``: a
    :class:`RecurrentDeployedPolicy`'s step, its action through the filter ``kind:value`` after
    ``prev_action`` as :class:`FilteredPolicy` filters it (``raw_action`` itself where
    ``episode_start > 0.5``). Feed ``h_next`` back as ``h`` and ``action`` as ``prev_action``."""

    def __init__(self, recurrent: RecurrentDeployedPolicy, kind: str, value: float) -> None:
        super().__init__()
        self.recurrent = recurrent
        self.filtering = FilteredPolicy(recurrent, kind, value)

    def forward(self, obs: torch.Tensor, h: torch.Tensor, prev_action: torch.Tensor,
                episode_start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        raw, h_next = self.recurrent(obs, h, episode_start)
        return self.filtering.filtered(raw, prev_action, episode_start), h_next, raw


@dataclass(frozen=True)
class ExportResult:
    """Where the files went and what the check after exporting found."""

    path: Path
    sidecar: Path
    format: str
    algo: str
    env_id: str
    step: int
    batch: int
    max_abs_diff: float
    in_bounds: bool
    action_filter: str = ""
    """The filter inside the graph (``lowpass:ALPHA``, ``ratelimit:MAX_DELTA``), or ``""``."""
    recurrent: bool = False
    """A recurrent policy's graph (inputs ``obs, h, episode_start``; outputs ``action, h_next``),
    checked over a :data:`SEQUENCE_STEPS`-step sequence."""

    @property
    def ok(self) -> bool:
        return self.max_abs_diff < TOLERANCE and self.in_bounds


def sample_observations(
    space: gym.spaces.Box, policy: nn.Module, n: int, seed: int = 0, extreme_share: float = 0.25
) -> np.ndarray:
    """``n`` observations ``[n, obs_dim]`` (float32) to check an export on.

    Bounded dimensions are drawn uniformly from the space; unbounded ones from a normal with the
    observation normalizer's mean and standard deviation (standard normal without one). The last
    ``extreme_share`` of the rows are extreme: bounded dimensions at one of their bounds,
    unbounded ones at ``+-1e6``, so that tanh and the normalizer's clip saturate.
    """
    rng = np.random.default_rng(seed)
    low, high = space.low.astype(np.float64).ravel(), space.high.astype(np.float64).ravel()
    bounded = np.isfinite(low) & np.isfinite(high)
    mean, std = np.zeros_like(low), np.ones_like(low)
    norm = getattr(policy, "obs_norm", None)
    if norm is not None and getattr(norm, "enabled", False):
        mean = norm.mean.detach().cpu().double().numpy()
        std = np.sqrt(norm.var.detach().cpu().double().numpy() + 1e-8)
    obs = np.where(
        bounded,
        rng.uniform(np.where(bounded, low, 0.0), np.where(bounded, high, 1.0), (n, low.size)),
        rng.normal(mean, std, (n, low.size)),
    )
    n_extreme = int(round(n * extreme_share))
    if n_extreme:
        sign = rng.choice([-1.0, 1.0], (n_extreme, low.size))
        obs[n - n_extreme :] = np.where(bounded, np.where(sign > 0, high, low), sign * EXTREME)
    return obs.astype(np.float32)


def sample_filter_inputs(
    space: gym.spaces.Box, raw_action: np.ndarray, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """``(prev_action [n, A], episode_start [n, 1])`` (float32) to check a filtered export on, for
    the policy's actions ``raw_action [n, A]``.

    A quarter each of the rows has ``prev_action`` uniform in the bounds, at the bounds (each
    dimension at one of them), within 1% of the half-range of ``raw_action`` (so a rate limit is
    inactive there), and ``episode_start = 1`` (``prev_action`` uniform, to be ignored).
    """
    rng = np.random.default_rng(seed + 1)
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    n = raw_action.shape[0]
    # [n, 1]: 0 uniform, 1 bounds, 2 near, 3 start
    kind = rng.permutation(np.arange(n) % 4)[:, None]
    uniform = rng.uniform(low, high, raw_action.shape)
    bounds = np.where(rng.random(raw_action.shape) < 0.5, low, high)
    jitter = 0.01 * (high - low) / 2.0 * rng.uniform(-1, 1, raw_action.shape)
    near = np.clip(raw_action + jitter, low, high)
    prev = np.select([kind == 1, kind == 2], [bounds, near], uniform)
    return prev.astype(np.float32), (kind == 3).astype(np.float32)


class _ActionSink(gym.Env):
    """An env that only has an action space, for driving :class:`ActionFilter` by hand."""

    def __init__(self, space: gym.spaces.Box) -> None:
        self.action_space = space
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        return np.zeros(1, np.float32), {}


def filtered_reference(spec: str, space: gym.spaces.Box, raw_action: np.ndarray,
                       prev_action: np.ndarray, episode_start: np.ndarray) -> np.ndarray:
    """What :class:`ActionFilter` ``spec`` hands the env, row by row: ``raw_action`` after
    ``prev_action`` (a fresh episode that first applied ``prev_action``, which passes unfiltered),
    or ``raw_action`` as an episode's first action where ``episode_start``. ``[n, A]`` float32."""
    wrapper = ActionFilter(_ActionSink(space), spec)
    out = np.empty(raw_action.shape, np.float32)
    for i in range(raw_action.shape[0]):
        wrapper.reset()
        if not episode_start[i, 0] > 0.5:
            wrapper.action(prev_action[i])
        out[i] = wrapper.action(raw_action[i])
    return out


@contextmanager
def _quiet() -> Iterator[None]:
    """Silence the exporters' chatter (deprecations, torchvision notices) while they run."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def _require_onnx() -> None:
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as exc:
        raise HelmsmanError(
            f"exporting to ONNX needs onnx, onnxscript and onnxruntime ({exc.name} is missing); "
            f"install them with {INSTALL_EXPORT}."
        ) from None


def _names(module: nn.Module) -> tuple[list[str], list[str]]:
    """The graph's input and output names: a :class:`FilteredPolicy`'s its policy's and two more
    of each, a multi-input policy's one input per key, else one each."""
    if isinstance(module, FilteredPolicy):
        return [*_names(module.deployed)[0], PREV_NAME, START_NAME], [OUTPUT_NAME, RAW_NAME]
    if isinstance(module, RecurrentFilteredPolicy):
        return ([INPUT_NAME, STATE_NAME, PREV_NAME, START_NAME],
                [OUTPUT_NAME, NEXT_STATE_NAME, RAW_NAME])
    if isinstance(module, MultiInputPolicy):
        return [key.name for key in module.layout.keys], [OUTPUT_NAME]
    if isinstance(module, RecurrentDeployedPolicy):
        return [INPUT_NAME, STATE_NAME, START_NAME], [OUTPUT_NAME, NEXT_STATE_NAME]
    return [INPUT_NAME], [OUTPUT_NAME]


Example = torch.Tensor | tuple[torch.Tensor, ...]
"""An exporter's example inputs: one tensor or a tuple, all ``[B, ...]``."""


def _as_tuple(example: Example) -> tuple[torch.Tensor, ...]:
    return example if isinstance(example, tuple) else (example,)


def export_onnx(module: nn.Module, example: Example, path: Path) -> None:
    """``module`` as one self-contained ONNX file with a dynamic batch axis named ``batch``
    (``example``: its inputs, one tensor or a tuple, all ``[B, ...]``)."""
    inputs, outputs = _names(module)
    batch = torch.export.Dim("batch")
    dynamic: dict[str, Any] = {name: {0: batch} for name in inputs}
    if isinstance(module, (MultiInputPolicy, FilteredPolicy)):  # forward(*inputs): one entry
        dynamic = {"inputs": tuple({0: batch} for _ in inputs)}
    with _quiet():
        torch.onnx.export(
            module,
            _as_tuple(example),
            str(path),
            input_names=inputs,
            output_names=outputs,
            opset_version=ONNX_OPSET,
            dynamo=True,
            external_data=False,
            verbose=False,
            dynamic_shapes=dynamic,
        )


def export_torchscript(module: nn.Module, example: Example, path: Path) -> None:
    """Trace ``module`` on ``example`` and save it (the trace reads the batch size at run time)."""
    with _quiet():
        traced = torch.jit.trace(module, _as_tuple(example))
        torch.jit.save(traced, str(path))


def load_exported(path: Path, fmt: Format, all_outputs: bool = False) -> Callable[..., Any]:
    """The exported file loaded back as a NumPy function of the graph's inputs, in order (``obs``;
    ``obs, prev_action, episode_start`` for a filtered graph) returning its first output,
    ``action [B, A]`` (``all_outputs``: the tuple of all its outputs)."""
    if fmt == "onnx":
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.log_severity_level = 3
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        names = [i.name for i in session.get_inputs()]

        def run_onnx(*inputs: np.ndarray) -> Any:
            outputs = tuple(session.run(None, dict(zip(names, inputs, strict=True))))
            return outputs if all_outputs else outputs[0]

        return run_onnx
    with _quiet():
        loaded = torch.jit.load(str(path), map_location="cpu")

    @torch.no_grad()
    def run(*inputs: np.ndarray) -> Any:
        result = loaded(*(torch.from_numpy(x) for x in inputs))
        outputs = tuple(t.numpy() for t in _as_tuple(result))
        return outputs if all_outputs else outputs[0]

    return run


def default_path(run_dir: Path, fmt: Format) -> Path:
    """``RUN_DIR/export/policy.onnx`` or ``RUN_DIR/export/policy.pt``."""
    return run_dir / "export" / f"policy{SUFFIX[fmt]}"


def sidecar_path(path: Path) -> Path:
    """``policy.onnx -> policy.onnx.json``: one contract per exported file."""
    return path.with_name(path.name + ".json")


FILTER_EQUATIONS: dict[str, str] = {
    "lowpass": "y_t = ALPHA * u_t + (1 - ALPHA) * y_{t-1}",
    "ratelimit": "y_t = y_{t-1} + clip(u_t - y_{t-1}, -MAX_DELTA, MAX_DELTA)",
}


def _resolve_filter(requested: str | None, stored: str) -> str:
    """The filter to put in the graph: ``requested`` (``"none"``: no filter), else the run's own."""
    if requested is None:
        return stored
    if requested == "none":
        return ""
    parse_filter(requested)  # one-sentence error for a bad spec
    return requested


def _tensor(name: str, shape: list[Any], meaning: str) -> dict[str, Any]:
    return {"name": name, "shape": shape, "dtype": "float32", "meaning": meaning}


def _filter_contract(spec: str) -> dict[str, Any]:
    kind, value = parse_filter(spec)
    parameter = "ALPHA" if kind == "lowpass" else "MAX_DELTA"
    return {
        "spec": spec,
        "kind": kind,
        "value": value,
        "scale": "u = (a - (high + low) / 2) / ((high - low) / 2): the [-1, 1] scale of the "
        "bounds; the output is (high + low) / 2 + (high - low) / 2 * y_t, clamped to [low, high]",
        "equation": FILTER_EQUATIONS[kind] + f" with {parameter} = {value}",
        "every_step": f"feed {PREV_NAME} = this graph's own {OUTPUT_NAME} output of the step "
        f"before and {START_NAME} = 0",
        "episode_start": f"on an episode's first step feed {START_NAME} = 1: {OUTPUT_NAME} is then "
        f"{RAW_NAME}, unfiltered (the filter starts each episode from its first action, as "
        f"helmsman's ActionFilter does), and {PREV_NAME} is ignored (feed any finite value, e.g. "
        "(high + low) / 2)",
        "matches": "helmsman's ActionFilter (--action-filter on train, evaluate, enjoy) up to "
        "float32 rounding: the graph computes in float32, the wrapper in float64",
    }


def export_policy(run_dir: str | Path, fmt: Format = "onnx", out: str | Path | None = None,
                  checkpoint: str = "best", batch: int = 256, seed: int = 0,
                  action_filter: str | None = None, trust_env_code: bool = False) -> ExportResult:
    """Export the deterministic policy of a run folder (or checkpoint file), then check the file.

    Writes ``out`` (default :func:`default_path`) and its JSON sidecar, loads the file back and
    compares it with the Python policy on ``batch`` observations from :func:`sample_observations`.
    ``action_filter`` (``lowpass:ALPHA``, ``ratelimit:MAX_DELTA``; ``"none"``: the bare policy;
    ``None``: the run's own ``--action-filter``, if any) puts a deployment filter in the graph
    (:class:`FilteredPolicy`), checked against :class:`~helmsman.core.filters.ActionFilter` on
    ``(obs, prev_action, episode_start)`` rows from :func:`sample_filter_inputs`.
    ``trust_env_code`` lets it import the observation encoder the run's config names.
    """
    from helmsman.api import load

    if fmt not in SUFFIX:
        raise HelmsmanError(f"unknown export format {fmt!r}; use 'onnx' or 'torchscript'.")
    if batch < 2:
        raise HelmsmanError(f"the check batch must hold at least 2 observations, got {batch}.")
    _resolve_filter(action_filter, "")  # a bad spec fails before anything is loaded
    if fmt == "onnx":
        _require_onnx()
    run = load(run_dir, checkpoint, trust_env_code=trust_env_code)
    spec = _resolve_filter(action_filter, run.env.action_filter if run.env is not None else "")
    graph = _Graph.of(run, spec)
    path = _target(out, run.run_dir, fmt)
    if graph.recurrent:
        max_abs_diff, in_bounds, batch = _export_recurrent(graph, path, fmt, run.algo, batch,
                                                           seed)
    else:
        inputs, references = _check_rows(graph, batch, seed)
        _write(graph.module, inputs, path, fmt, run.algo)

        # CHECK: the file as the robot side will load it, against the Python policy (and filter).
        exported = load_exported(path, fmt, all_outputs=True)(*inputs)
        max_abs_diff = max(
            float(np.abs(e.astype(np.float64) - r).max())
            for e, r in zip(exported, references, strict=True)
        )
        in_bounds = all(bool(((e >= graph.low) & (e <= graph.high)).all()) for e in exported)
    result = ExportResult(path=path, sidecar=sidecar_path(path), format=fmt, algo=run.algo,
                          env_id=run.env_id, step=run.step, batch=batch, max_abs_diff=max_abs_diff,
                          in_bounds=in_bounds, action_filter=spec, recurrent=graph.recurrent)
    contract = _contract(result, graph, checkpoint)
    result.sidecar.write_text(json.dumps(contract, indent=2) + "\n")
    return result


@dataclass(frozen=True)
class _Graph:
    """What goes into the exported file: the module, the policy in it, the spaces it was trained
    on (float32) and the filter ``spec`` (``""``: none)."""

    module: nn.Module
    policy: Any  # a module with deterministic_action
    obs_space: gym.spaces.Box
    action_space: gym.spaces.Box
    spec: str
    recurrent: bool = False
    """A :class:`RecurrentDeployedPolicy` (its state in and out)."""
    layout: Any = None
    """A multi-input policy's :class:`~helmsman.core.multi_input.InputLayout` (one input per
    key), else ``None``."""

    @property
    def low(self) -> np.ndarray:
        return self.action_space.low.astype(np.float32)

    @property
    def high(self) -> np.ndarray:
        return self.action_space.high.astype(np.float32)

    @classmethod
    def of(cls, run: Any, spec: str) -> _Graph:
        """The graph of a loaded run; the checkpoint carries its spaces, so no env is built."""
        policy = run.policy
        if not hasattr(policy, "deterministic_action") and not hasattr(policy, "step"):
            raise HelmsmanError(
                f"the {run.algo.upper()} policy offers no deterministic_action(obs), "
                "so it cannot be exported."
            )
        if run.spaces is None:
            raise HelmsmanError(
                f"the checkpoint of {str(run.run_dir)!r} does not store the observation bounds "
                "(an older helmsman wrote it) and export builds no env to read them; resume the "
                "run for more steps (helmsman train --resume RUN --steps MORE) and export "
                "--checkpoint last."
            )
        box = {
            k: run.spaces[k].astype(np.float32)
            for k in ("obs_low", "obs_high", "action_low", "action_high")
        }
        obs_space = gym.spaces.Box(box["obs_low"], box["obs_high"])
        action_space = gym.spaces.Box(box["action_low"], box["action_high"])
        policy = policy.to("cpu").eval()
        low, high = action_space.low.astype(np.float32), action_space.high.astype(np.float32)
        if getattr(policy, "recurrent", False):
            recurrent = RecurrentDeployedPolicy(policy, low, high).eval()
            stepped: nn.Module = (RecurrentFilteredPolicy(recurrent, *parse_filter(spec)).eval()
                                  if spec else recurrent)
            return cls(stepped, policy, obs_space, action_space, spec, recurrent=True)
        deployed = DeployedPolicy(policy, low, high).eval()
        layout = policy_layout(policy)
        # a multi-input policy takes one input per key (raw uint8 frames)
        inner = deployed if layout is None else MultiInputPolicy(deployed, layout).eval()
        module = FilteredPolicy(inner, *parse_filter(spec)).eval() if spec else inner
        return cls(module, policy, obs_space, action_space, spec, layout=layout)


def _target(out: str | Path | None, run_dir: Path, fmt: Format) -> Path:
    """The file to write (its folder made); a clear error for a folder."""
    path = Path(out) if out is not None else default_path(run_dir, fmt)
    if path.is_dir():
        raise HelmsmanError(
            f"--out {str(path)!r} is a folder; give a file name such as "
            f"{path / ('policy' + SUFFIX[fmt])}."
        )
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HelmsmanError(
            f"cannot make the folder {str(path.parent)!r} for the export ({exc.strerror}); "
            "give --out a file in a folder you can write."
        ) from None
    return path


def _check_rows(graph: _Graph, batch: int, seed: int) -> tuple[tuple[np.ndarray, ...], list]:
    """The check's inputs (``obs``; with a filter also ``prev_action, episode_start``) and what
    each output of the graph should be on them: the Python policy (and ``ActionFilter``); a
    multi-input graph's observation is one input per key (:func:`sample_key_inputs`)."""
    if graph.layout is not None:
        obs = sample_key_inputs(graph.layout, graph.obs_space, graph.policy, batch, seed)
        flat = np.concatenate([x.reshape(batch, -1).astype(np.float32) for x in obs], axis=1)
    else:
        flat = sample_observations(graph.obs_space, graph.policy, batch, seed)
        obs = (flat,)
    with torch.no_grad():  # what evaluate acts on
        reference = graph.policy.deterministic_action(torch.from_numpy(flat)).numpy()
    if not graph.spec:
        return obs, [reference]
    clipped = np.clip(reference, graph.low, graph.high)
    prev_action, episode_start = sample_filter_inputs(graph.action_space, clipped, seed)
    filtered = filtered_reference(
        graph.spec, graph.action_space, reference, prev_action, episode_start
    )
    return (*obs, prev_action, episode_start), [filtered, reference]


def recurrent_rows(graph: _Graph, batch: int, seed: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The recurrent check's inputs: ``obs [T, batch, obs_dim]`` (:func:`sample_observations`),
    ``episode_start [T, batch, 1]`` (1 at the first step and, in every row, at the middle step),
    and the first state ``h [batch, S]`` (zeros), ``T`` = :data:`SEQUENCE_STEPS`."""
    obs = sample_observations(graph.obs_space, graph.policy, SEQUENCE_STEPS * batch, seed)
    obs = obs.reshape(SEQUENCE_STEPS, batch, -1)
    start = np.zeros((SEQUENCE_STEPS, batch, 1), np.float32)
    start[0] = start[SEQUENCE_STEPS // 2] = 1.0
    h = np.zeros((batch, graph.policy.memory.state_size), np.float32)
    return obs, start, h


def run_sequence(step: Callable[..., Any], obs: np.ndarray, start: np.ndarray,
                 h: np.ndarray, prev: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """``(actions [T, B, A], states [T, B, S])`` of ``step(obs, h, episode_start) -> (action,
    h_next)`` over the sequence, each ``h_next`` fed back as the next ``h``. With ``prev`` (the
    first ``prev_action``), of a filtered graph's ``step(obs, h, prev_action, episode_start) ->
    (action, h_next, raw_action)``, each ``action`` fed back too: ``(actions, states, raws)``."""
    outputs: list[list[np.ndarray]] = []
    for t in range(obs.shape[0]):
        out = step(obs[t], h, start[t]) if prev is None else step(obs[t], h, prev, start[t])
        out = [np.asarray(x) for x in out]
        h = out[1]
        if prev is not None:
            prev = out[0]
        outputs.append(out)
    return tuple(np.stack(column) for column in zip(*outputs, strict=True))


def filtered_sequence(spec: str, space: gym.spaces.Box, raw: np.ndarray,
                      start: np.ndarray) -> np.ndarray:
    """What :class:`ActionFilter` ``spec`` hands the env over each sequence of ``raw [T, B, A]``
    actions, reset where ``start [T, B, 1]`` marks an episode's first step: ``[T, B, A]``."""
    out = np.empty(raw.shape, np.float32)
    for b in range(raw.shape[1]):
        wrapper = ActionFilter(_ActionSink(space), spec)
        for t in range(raw.shape[0]):
            if t == 0 or start[t, b, 0] > 0.5:
                wrapper.reset()
            out[t, b] = wrapper.action(raw[t, b])
    return out


def _export_recurrent(graph: _Graph, path: Path, fmt: Format, algo: str, batch: int,
                      seed: int) -> tuple[float, bool, int]:
    """Export a recurrent graph and check it over a :data:`SEQUENCE_STEPS`-step sequence against
    the Python policy's ``step`` (with a filter, against :class:`ActionFilter` on its actions):
    ``(max |exported - Python| over actions, states (and raw actions), whether every action is
    inside the bounds, the sequences checked)``: ``batch`` of them, or for camera frames
    :data:`FRAME_CHECK_ROWS` frames' worth."""
    if int(np.prod(graph.obs_space.shape)) > LARGE_OBSERVATION:
        batch = max(2, min(batch, FRAME_CHECK_ROWS // SEQUENCE_STEPS))
    obs, start, h = recurrent_rows(graph, batch, seed)
    module = graph.module
    deployed = module.recurrent if isinstance(module, RecurrentFilteredPolicy) else module
    prev = np.zeros((batch, graph.low.size), np.float32) if graph.spec else None
    example = (obs[0], h, start[0]) if prev is None else (obs[0], h, prev, start[0])
    _write(module, example, path, fmt, algo)

    @torch.no_grad()
    def python_step(o: np.ndarray, state: np.ndarray, s: np.ndarray) -> tuple[Any, Any]:
        action, nxt = deployed(torch.from_numpy(o), torch.from_numpy(state), torch.from_numpy(s))
        return action.numpy(), nxt.numpy()

    exported = run_sequence(load_exported(path, fmt, all_outputs=True), obs, start, h, prev)
    reference = run_sequence(python_step, obs, start, h)
    if prev is not None:  # (filtered, states, raw): ActionFilter on the Python policy's actions
        raw = reference[0]
        reference = (filtered_sequence(graph.spec, graph.action_space, raw, start),
                     reference[1], raw)
    diff = max(float(np.abs(e.astype(np.float64) - r).max())
               for e, r in zip(exported, reference, strict=True))
    actions = exported[0]
    return diff, bool(((actions >= graph.low) & (actions <= graph.high)).all()), batch


def _write(
    module: nn.Module, inputs: tuple[np.ndarray, ...], path: Path, fmt: Format, algo: str
) -> None:
    """Export ``module`` to ``path``; an exporter's failure as one sentence."""
    # Not a batch of 1: torch.export specializes sizes 0 and 1, which would fix the batch axis.
    example = tuple(torch.from_numpy(x[:4]) for x in inputs)
    try:
        (export_onnx if fmt == "onnx" else export_torchscript)(module, example, path)
    except Exception as exc:  # an exporter's failure names an operator or a traced value
        written = _os_error(exc)
        if written is not None:  # the path, not the format: the other format fails there too
            raise HelmsmanError(
                f"cannot write the export to {str(path)!r} ({written.strerror or written}); "
                "give --out a file in a folder you can write."
            ) from None
        first_line = (str(exc).splitlines() or [""])[0]
        raise HelmsmanError(
            f"{fmt} export of the {algo.upper()} policy failed "
            f"({type(exc).__name__}: {first_line}); try the other --format."
        ) from None


def _os_error(exc: BaseException | None) -> OSError | None:
    """The ``OSError`` behind an exporter's failure (itself, or what it was raised from)."""
    seen = 0
    while exc is not None and seen < 10:
        if isinstance(exc, OSError):
            return exc
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return None


def _key_specs(layout: Any) -> list[dict]:
    """A multi-input graph's inputs: one per key, images as raw ``uint8`` frames."""
    out = []
    for key in layout.keys:
        if key.kind == "image":
            out.append({"name": key.name, "shape": ["batch", *key.shape], "dtype": "uint8",
                        "meaning": f"the observation's {key.name!r} frames ({key.axes.upper()}, "
                        f"{key.frames} stacked, oldest first), raw uint8 values"})
        else:
            out.append(_tensor(key.name, ["batch", key.size],
                               f"the observation's {key.name!r} vector, flattened, raw"))
    return out


def _io_specs(spec: str, obs_dim: int, action_dim: int,
              layout: Any = None) -> tuple[list[dict], list[dict]]:
    """The contract's inputs and outputs: names, shapes and meanings."""
    inputs = [
        _tensor(INPUT_NAME, ["batch", obs_dim], "raw observations, as the environment returns them")
    ] if layout is None else _key_specs(layout)
    outputs = [
        _tensor(
            OUTPUT_NAME,
            ["batch", action_dim],
            "deterministic actions in the environment's units, inside [low, high]"
            + (f", after the action filter {spec}" if spec else ""),
        )
    ]
    if spec:
        inputs += [
            _tensor(PREV_NAME, ["batch", action_dim],
                    f"the {OUTPUT_NAME} output of the step before, in the environment's units"),
            _tensor(
                START_NAME, ["batch", 1], "1.0 on an episode's first step (no filtering), else 0.0"
            ),
        ]
        outputs.append(
            _tensor(RAW_NAME, ["batch", action_dim],
                    "the policy's deterministic actions before the filter, inside [low, high]")
        )
    return inputs, outputs


def _recurrent_io(graph: _Graph, obs_dim: int, action_dim: int) -> tuple[list[dict], list[dict]]:
    """A recurrent graph's inputs and outputs: names, shapes and meanings."""
    memory = graph.policy.memory
    size = memory.state_size
    layout = (f"the LSTM's (h, c) concatenated: h = [:, :{memory.hidden}], c = "
              f"[:, {memory.hidden}:]" if memory.kind == "lstm" else "the GRU's h")
    inputs = [
        _tensor(INPUT_NAME, ["batch", obs_dim],
                "raw observations, as the environment returns them"),
        _tensor(STATE_NAME, ["batch", size], f"the memory's state: the {NEXT_STATE_NAME} output of "
                f"the step before ({layout}); zeros on an episode's first step"),
        _tensor(START_NAME, ["batch", 1], "1.0 on an episode's first step (the state is zeroed "
                "before the step), else 0.0"),
    ]
    outputs = [
        _tensor(OUTPUT_NAME, ["batch", action_dim],
                "deterministic actions in the environment's units, inside [low, high]"),
        _tensor(NEXT_STATE_NAME, ["batch", size], f"the memory's state after this step: feed it as "
                f"{STATE_NAME} on the next step"),
    ]
    if graph.spec:  # prev_action before episode_start; the raw action last
        inputs.insert(2, _tensor(PREV_NAME, ["batch", action_dim], f"the {OUTPUT_NAME} output "
                                 "of the step before, in the environment's units"))
        outputs[0]["meaning"] += f", after the action filter {graph.spec}"
        outputs.append(_tensor(RAW_NAME, ["batch", action_dim], "the policy's deterministic "
                               "actions before the filter, inside [low, high]"))
    return inputs, outputs


def _contract(result: ExportResult, graph: _Graph, checkpoint: str) -> dict[str, Any]:
    """The sidecar ``NAME.json``: what the file takes and returns, and what its check found."""
    obs_dim, action_dim = int(graph.obs_space.shape[0]), int(graph.action_space.shape[0])
    spec = graph.spec
    input_specs, output_specs = _io_specs(spec, obs_dim, action_dim, graph.layout)
    norm = getattr(graph.policy, "obs_norm", None)
    against = "ActionFilter on the Python policy's actions" if spec else "the Python policy"
    if graph.recurrent:
        input_specs, output_specs = _recurrent_io(graph, obs_dim, action_dim)
        against = (f"the Python policy's step over {SEQUENCE_STEPS} steps of {result.batch} "
                   f"sequences, an episode start at step {SEQUENCE_STEPS // 2}, actions and states"
                   + (" (ActionFilter on its actions)" if spec else ""))
    return {
        "format": result.format,
        "file": result.path.name,
        "algo": result.algo,
        "env_id": result.env_id,
        "step": result.step,
        "checkpoint": checkpoint,
        "obs_dim": obs_dim,
        "action_dim": action_dim,
        "low": graph.low.astype(np.float64).tolist(),
        "high": graph.high.astype(np.float64).tolist(),
        "input": input_specs[0],
        "output": output_specs[0],
        "inputs": input_specs,
        "outputs": output_specs,
        "action_filter": _filter_contract(spec) if spec else None,
        "obs_normalization": bool(getattr(norm, "enabled", False)),
        "torch_version": torch.__version__,
        **({"opset": ONNX_OPSET} if result.format == "onnx" else {}),
        "check": {
            "batch": result.batch,
            "max_abs_diff": result.max_abs_diff,
            "in_bounds": result.in_bounds,
            "against": against,
        },
    }


def describe(result: ExportResult) -> str:
    """Two lines for the CLI (three with a filter): where the files went, the graph, the check."""
    runtime = "onnxruntime" if result.format == "onnx" else "torch.jit.load"
    bounds = (
        "all actions inside [low, high]" if result.in_bounds else "SOME ACTIONS OUTSIDE [low, high]"
    )
    lines = [
        f"Exported the {result.algo.upper()} policy for {result.env_id} (step {result.step:,})"
        + (f" with the action filter {result.action_filter}" if result.action_filter else "")
        + f" to {result.path} (contract: {result.sidecar.name})."
    ]
    rows = "observations"
    if result.recurrent and result.action_filter:
        lines.append(
            f"Inputs {INPUT_NAME}, {STATE_NAME} (its own {NEXT_STATE_NAME} of the step before; "
            f"zeros to start), {PREV_NAME} (its own {OUTPUT_NAME} of the step before) and "
            f"{START_NAME} (1 on an episode's first step, which passes unfiltered); outputs "
            f"{OUTPUT_NAME} (filtered), {NEXT_STATE_NAME} and {RAW_NAME}."
        )
        rows = (f"sequences of {SEQUENCE_STEPS} steps (an episode start in the middle) against "
                "ActionFilter")
    elif result.recurrent:
        lines.append(
            f"Inputs {INPUT_NAME}, {STATE_NAME} (its own {NEXT_STATE_NAME} of the step before; "
            f"zeros to start) and {START_NAME} (1 on an episode's first step); outputs "
            f"{OUTPUT_NAME} and {NEXT_STATE_NAME}."
        )
        rows = f"sequences of {SEQUENCE_STEPS} steps (an episode start in the middle)"
    elif result.action_filter:
        lines.append(
            f"Inputs {INPUT_NAME}, {PREV_NAME} (its own {OUTPUT_NAME} of the step before) and "
            f"{START_NAME} (1 on an episode's first step, which passes unfiltered); outputs "
            f"{OUTPUT_NAME} (filtered) and {RAW_NAME}."
        )
        rows = f"({INPUT_NAME}, {PREV_NAME}, {START_NAME}) rows against ActionFilter"
    lines.append(
        f"Checked with {runtime} on {result.batch} {rows}: max |exported - Python| = "
        f"{result.max_abs_diff:.3g}; {bounds}."
    )
    return "\n".join(lines)


__all__ = [
    "DeployedPolicy",
    "ExportResult",
    "FilteredPolicy",
    "MultiInputPolicy",
    "RecurrentDeployedPolicy",
    "RecurrentFilteredPolicy",
    "describe",
    "export_policy",
    "filtered_reference",
    "sample_filter_inputs",
    "sample_observations",
]
