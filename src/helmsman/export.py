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

from helmsman.errors import HelmsmanError

Format = Literal["onnx", "torchscript"]
SUFFIX: dict[str, str] = {"onnx": ".onnx", "torchscript": ".pt"}
INPUT_NAME, OUTPUT_NAME = "obs", "action"
ONNX_OPSET = 20
TOLERANCE = 1e-5  # max |exported - Python| the check accepts (float32 kernels differ by ~1e-7)
EXTREME = 1e6  # magnitude of the "very large" observations on unbounded dimensions
INSTALL_EXPORT = "pip install 'helmsman[export]'"


class DeployedPolicy(nn.Module):
    """``forward(obs: [B, obs_dim]) -> [B, A]``: ``policy.deterministic_action`` clamped to the
    env's float32 bounds. Any policy offering ``deterministic_action`` fits (squashed and clipped
    Gaussians, and an argmax over an action grid: both exporters handle argmax and gather)."""

    def __init__(self, policy: nn.Module, low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        self.policy = policy
        self.register_buffer("low", torch.as_tensor(np.asarray(low, dtype=np.float32)))
        self.register_buffer("high", torch.as_tensor(np.asarray(high, dtype=np.float32)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        action = self.policy.deterministic_action(obs)
        return torch.minimum(torch.maximum(action, self.low), self.high)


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


def export_onnx(module: nn.Module, example: torch.Tensor, path: Path) -> None:
    """``module`` as one self-contained ONNX file with a dynamic batch axis named ``batch``."""
    with _quiet():
        torch.onnx.export(
            module,
            (example,),
            str(path),
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            opset_version=ONNX_OPSET,
            dynamo=True,
            external_data=False,
            verbose=False,
            dynamic_shapes={"obs": {0: torch.export.Dim("batch")}},
        )


def export_torchscript(module: nn.Module, example: torch.Tensor, path: Path) -> None:
    """Trace ``module`` on ``example`` and save it (the trace reads the batch size at run time)."""
    with _quiet():
        traced = torch.jit.trace(module, example)
        torch.jit.save(traced, str(path))


def load_exported(path: Path, fmt: Format) -> Callable[[np.ndarray], np.ndarray]:
    """The exported file loaded back as a function ``obs [B, obs_dim] -> action [B, A]`` (NumPy)."""
    if fmt == "onnx":
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.log_severity_level = 3
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        return lambda obs: session.run([OUTPUT_NAME], {INPUT_NAME: obs})[0]
    with _quiet():
        loaded = torch.jit.load(str(path), map_location="cpu")

    @torch.no_grad()
    def run(obs: np.ndarray) -> np.ndarray:
        return loaded(torch.from_numpy(obs)).numpy()

    return run


def default_path(run_dir: Path, fmt: Format) -> Path:
    """``RUN_DIR/export/policy.onnx`` or ``RUN_DIR/export/policy.pt``."""
    return run_dir / "export" / f"policy{SUFFIX[fmt]}"


def sidecar_path(path: Path) -> Path:
    """``policy.onnx -> policy.onnx.json``: one contract per exported file."""
    return path.with_name(path.name + ".json")


def export_policy(
    run_dir: str | Path,
    fmt: Format = "onnx",
    out: str | Path | None = None,
    checkpoint: Literal["best", "last"] = "best",
    batch: int = 256,
    seed: int = 0,
) -> ExportResult:
    """Export the deterministic policy of a run folder (or checkpoint file), then check the file.

    Writes ``out`` (default :func:`default_path`) and its JSON sidecar, loads the file back and
    compares it with the Python policy on ``batch`` observations from :func:`sample_observations`.
    """
    from helmsman.api import load

    if fmt not in SUFFIX:
        raise HelmsmanError(f"unknown export format {fmt!r}; use 'onnx' or 'torchscript'.")
    if batch < 2:
        raise HelmsmanError(f"the check batch must hold at least 2 observations, got {batch}.")
    if fmt == "onnx":
        _require_onnx()
    run = load(run_dir, checkpoint)
    policy = run.policy
    if not hasattr(policy, "deterministic_action"):
        raise HelmsmanError(
            f"the {run.algo.upper()} policy offers no deterministic_action(obs), "
            "so it cannot be exported."
        )
    # The checkpoint carries the spaces the policy was trained on: no env is built.
    obs_space = gym.spaces.Box(run.spaces["obs_low"].astype(np.float32), run.spaces["obs_high"].astype(np.float32))
    action_space = gym.spaces.Box(run.spaces["action_low"].astype(np.float32), run.spaces["action_high"].astype(np.float32))
    low32, high32 = action_space.low.astype(np.float32), action_space.high.astype(np.float32)
    policy = policy.to("cpu").eval()
    module = DeployedPolicy(policy, low32, high32).eval()

    path = Path(out) if out is not None else default_path(run.run_dir, fmt)
    if path.is_dir():
        raise HelmsmanError(
            f"--out {str(path)!r} is a folder; give a file name such as "
            f"{path / ('policy' + SUFFIX[fmt])}."
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    obs = sample_observations(obs_space, policy, batch, seed)
    # Not a batch of 1: torch.export specializes sizes 0 and 1, which would fix the batch axis.
    example = torch.from_numpy(obs[:4])
    try:
        (export_onnx if fmt == "onnx" else export_torchscript)(module, example, path)
    except Exception as exc:  # an exporter's failure names an operator or a traced value
        first_line = (str(exc).splitlines() or [""])[0]
        raise HelmsmanError(
            f"{fmt} export of the {run.algo.upper()} policy failed "
            f"({type(exc).__name__}: {first_line}); try the other --format."
        ) from None

    # CHECK: the file as the robot side will load it, against the Python policy.
    exported = load_exported(path, fmt)(obs)
    with torch.no_grad():
        reference = policy.deterministic_action(torch.from_numpy(obs)).numpy()
    max_abs_diff = float(np.abs(exported.astype(np.float64) - reference).max())
    in_bounds = bool(((exported >= low32) & (exported <= high32)).all())

    result = ExportResult(
        path=path, sidecar=sidecar_path(path), format=fmt, algo=run.algo, env_id=run.env_id,
        step=run.step, batch=batch, max_abs_diff=max_abs_diff, in_bounds=in_bounds,
    )
    obs_dim, action_dim = int(obs_space.shape[0]), int(action_space.shape[0])
    contract: dict[str, Any] = {
        "format": fmt,
        "file": path.name,
        "algo": run.algo,
        "env_id": run.env_id,
        "step": run.step,
        "checkpoint": checkpoint,
        "obs_dim": obs_dim,
        "action_dim": action_dim,
        "low": low32.astype(np.float64).tolist(),
        "high": high32.astype(np.float64).tolist(),
        "input": {
            "name": INPUT_NAME,
            "shape": ["batch", obs_dim],
            "dtype": "float32",
            "meaning": "raw observations, as the environment returns them",
        },
        "output": {
            "name": OUTPUT_NAME,
            "shape": ["batch", action_dim],
            "dtype": "float32",
            "meaning": "deterministic actions in the environment's units, inside [low, high]",
        },
        "obs_normalization": bool(getattr(getattr(policy, "obs_norm", None), "enabled", False)),
        "torch_version": torch.__version__,
        **({"opset": ONNX_OPSET} if fmt == "onnx" else {}),
        "check": {"batch": batch, "max_abs_diff": max_abs_diff, "in_bounds": in_bounds},
    }
    result.sidecar.write_text(json.dumps(contract, indent=2) + "\n")
    return result


def describe(result: ExportResult) -> str:
    """Two lines for the CLI: where the files went, and the check."""
    runtime = "onnxruntime" if result.format == "onnx" else "torch.jit.load"
    bounds = (
        "all actions inside [low, high]" if result.in_bounds else "SOME ACTIONS OUTSIDE [low, high]"
    )
    return (
        f"Exported the {result.algo.upper()} policy for {result.env_id} (step {result.step:,}) "
        f"to {result.path} (contract: {result.sidecar.name}).\n"
        f"Checked with {runtime} on {result.batch} observations: max |exported - Python| = "
        f"{result.max_abs_diff:.3g}; {bounds}."
    )


__all__ = ["DeployedPolicy", "ExportResult", "describe", "export_policy", "sample_observations"]
