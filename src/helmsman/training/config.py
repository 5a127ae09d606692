"""Configs: the run fields every algorithm shares, their validation, presets and config files.

A config is a frozen dataclass. Building one checks it, whichever way it is built (CLI flags, the
Python API, a run folder's ``config.json``): every field's value against its annotation, then the
class's :meth:`RunSettings.checks`. So a config that exists is a valid one.
"""

from __future__ import annotations

import json
import math
import sys
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, fields
from functools import cache
from pathlib import Path
from typing import Any, ClassVar, Literal, cast

from helmsman.errors import HelmsmanError


@dataclass(frozen=True)
class RunFields:
    """What a run trains on, for how long, where and on what: the "run" flags of ``--help``."""

    env: str = "Pendulum-v1"
    """Gymnasium environment id with a finite Box action space; package.module:EnvId imports the
    module that registers it."""
    env_kwargs: tuple[str, ...] = ()
    """Keyword arguments of the env as key=value (values read as Python literals): --env-kwargs
    gravity=9.8."""
    env_factory: str = ""
    """package.module:function returning the env, called instead of gym.make (env then only
    names it)."""
    env_spec: str = ""
    """A Gymnasium EnvSpec as JSON (set by helmsman.train for an env instance, wrappers
    included)."""
    action_filter: str = ""
    """lowpass:ALPHA or ratelimit:MAX_DELTA ([-1, 1] scale) between the policy and the env, in
    training, evaluation and enjoy."""
    pixels: Literal["off", "on", "keep-state"] = "off"
    """Observe the env's rendered rgb_array frames instead of its state (--pixels alone: on;
    MuJoCo renders offscreen through EGL); the networks read them through DrQ's encoder.
    keep-state: the frames and the env's state vector, as the keys pixels and state of a
    multi-input observation (frame stacks stack the frames alone)."""
    pixels_size: int = 84
    """Side of the square frames --pixels resizes the renders to."""
    image_encoder: Literal["drq", "nature"] = "drq"
    """Image encoder of --pixels and of a Dict's image keys: drq (DrQ and SAC-AE's four 3x3
    convolutions to 50 LayerNorm-tanh features) or nature (the DQN Nature CNN to 512 ReLU
    features, Stable-Baselines3's CnnPolicy default)."""
    frame_stack: int = 1
    """Observations stacked along the channels (frames) or concatenated (vectors), oldest first
    (1: none; DrQ: 3)."""
    action_repeat: int = 1
    """Env steps per action, rewards summed, stopping at an episode's end; --steps counts actions
    (DrQ's 100k env steps at repeat 8: --steps 12500)."""
    obs_layout: tuple[str, ...] = ()
    """Set by helmsman when a run starts on a Dict observation with image keys (--pixels
    keep-state too): each key as name:image:HxWxC:hwc:FRAMES or name:vector:D, in the flat
    vector's order, so that load, export and --resume rebuild its encoders without an env."""
    obs_mask: tuple[int, ...] = ()
    """Observation entries to drop, by index into the flat Box observation: --obs-mask 2 hides
    Pendulum-v1's angular velocity, a partially observed task for --recurrent (default: none)."""
    steps: int = 1_000_000
    """Total environment steps (summed over parallel envs)."""
    seed: int = 0
    """Seed for networks, sampling and the environment (parallel env i: seed + i)."""
    run_dir: str = ""
    """Run folder for config, metrics and checkpoints (default: runs/ENV-ALGO-sSEED)."""
    device: str = "auto"
    """'auto' (CUDA when available), 'cpu', 'cuda' or 'cuda:N'."""
    threads: int = 0
    """Torch CPU threads (0: chosen from the cores other processes leave free, again at every log
    row)."""
    num_envs: int = 1
    """Parallel environments (Gymnasium vector API), each a transition per step."""
    vector: Literal["sync", "async"] = "sync"
    """'sync' steps the envs in this process (exact resume); 'async' in one process each."""


@dataclass(frozen=True)
class RunSettings(RunFields):
    """The run fields every algorithm's config shares: :class:`RunFields` and how the run is
    evaluated, logged and checkpointed (the "logging" flags of ``--help``). Each config subclasses
    it and adds its own (and may re-declare a field to give it another default)."""

    label: ClassVar[str] = "run"
    """The algorithm's name in messages."""
    renamed: ClassVar[Mapping[str, str]] = {}
    """Old field names still read (from older runs' config.json, the API and the CLI) -> new
    ones."""
    retired: ClassVar[Mapping[str, str]] = {}
    """Fields older runs stored that this config no longer has -> why; dropped when such a run is
    read, refused when given."""
    aliases: ClassVar[Mapping[str, tuple[str, Mapping[Any, Any]]]] = {}
    """Old fields now spelled as a value of another: old name -> (new field, {old value: new
    value}), read wherever a renamed field is (PPO's anneal_lr=True is lr_schedule='linear')."""

    eval_every: int = 10_000
    """Env steps between deterministic evaluations (and at the end; on-policy: at a rollout's
    end)."""
    eval_episodes: int = 10
    """Episodes per evaluation."""
    video_every: int = 0
    """Record one deterministic evaluation episode to RUN/videos/step-N.mp4 (and the trackers) at
    the first evaluation at or after every multiple of this many env steps (0: no videos; needs
    the video extra)."""
    log_every: int = 1_000
    """Env steps between rows of averaged training metrics."""
    checkpoint_every: int = 50_000
    """Env steps between checkpoints (one is always written at the end and on Ctrl-C)."""
    keep_checkpoints: int = 0
    """Keep the policy of the newest N steps of a history as checkpoints/step-NNNNNNNNN.pt, for
    evaluate/export/enjoy --checkpoint step-K (0: no history; last.pt alone can resume)."""
    history_every: int = 0
    """Env steps between the history's checkpoints (0: every checkpoint_every steps)."""
    stop_return: float | None = None
    """Stop the run (resumably) at the first evaluation whose mean return reaches this."""
    stop_success: float | None = None
    """Stop the run (resumably) at the first evaluation whose success rate reaches this, in (0, 1]
    (envs that report info['is_success'])."""
    stop_no_improvement: int = 0
    """Stop the run (resumably) at an evaluation when the best evaluation return is this many env
    steps old (0: never)."""
    progress: bool = True
    """Show a live progress bar."""
    tensorboard: bool = True
    """Write TensorBoard event files beside metrics.csv."""
    track: str = ""
    """Also log every metrics row to wandb, mlflow or both (wandb,mlflow); offline into the run
    folder unless configured (WANDB_MODE, MLFLOW_TRACKING_URI)."""

    def checks(self) -> list[tuple[bool, str]]:
        """``(ok, message)`` value checks; a subclass extends its parent's list."""
        return [
            (self.steps >= 1, "steps must be at least 1"),
            (self.seed >= 0, "seed must be 0 or more (Gymnasium seeds are non-negative)"),
            (not self.action_filter or _valid_filter(self.action_filter),
             "action_filter must be lowpass:ALPHA with ALPHA in (0, 1] or ratelimit:MAX_DELTA "
             "with MAX_DELTA > 0"),
            (self.video_every >= 0, "video_every must be 0 (no videos) or more"),
            (self.threads >= 0, "threads must be 0 (torch's default) or more"),
            (self.num_envs >= 1, "num_envs must be at least 1"),
            *pixel_checks(self),
            (min(self.eval_every, self.log_every, self.checkpoint_every, self.eval_episodes) >= 1,
             "eval_every, eval_episodes, log_every and checkpoint_every must be at least 1"),
            *run_control_checks(self),
            (_valid_track(self.track),
             f"track must be wandb, mlflow or both as wandb,mlflow, not {self.track!r}"),
        ]

    def warnings(self) -> list[str]:
        """Settings that are valid but probably not what was meant (printed when a run starts)."""
        return []

    def extension_notes(self, old_steps: int, step: int) -> list[str]:
        """What changes when a run stopped at ``step`` of ``old_steps`` is resumed to
        ``self.steps``."""
        return []

    def __post_init__(self) -> None:
        hints = _hints(cast(type, type(self)))  # a class is hashable (mypy: eq=True dataclass)
        for f in fields(self):
            try:
                value = _coerce(getattr(self, f.name), hints[f.name])
            except _Mismatch:
                raise HelmsmanError(
                    f"invalid {self.label} config: {f.name} must be {_describe(hints[f.name])}, "
                    f"got {getattr(self, f.name)!r}."
                ) from None
            object.__setattr__(self, f.name, value)  # JSON lists back to tuples, 1 -> 1.0
        for ok, message in self.checks():
            if not ok:
                raise HelmsmanError(f"invalid {self.label} config: {message}.")


def pixel_checks(cfg: RunSettings) -> list[tuple[bool, str]]:
    """The checks of the observation wrappers (:mod:`helmsman.training.pixels`)."""
    pixels = cfg.pixels != "off"
    return [
        (cfg.frame_stack >= 1, f"frame_stack must be at least 1 (1: no stacking), not "
                               f"{cfg.frame_stack}; give --frame-stack 3 to stack three frames"),
        (cfg.action_repeat >= 1, f"action_repeat must be at least 1 (1: no repeat), not "
                                 f"{cfg.action_repeat}"),
        (not pixels or cfg.pixels_size >= 16, f"pixels_size must be at least 16 (the encoder's "
                                              f"convolutions), not {cfg.pixels_size}"),
        (not pixels or getattr(type(cfg), "pixel_networks", False),
         f"{cfg.label} has no image networks; --pixels (on or keep-state) trains with every "
         "algorithm but dqn-grid (sac, td3, ddpg, crossq, tqc, ppo, trpo, a2c, reinforce)"),
        *multi_input_checks(cfg),
        (not (pixels and cfg.obs_mask), "--obs-mask drops entries of a state vector, and --pixels "
                                        "observes frames; drop one of them"),
        (not (pixels and getattr(cfg, "norm_obs", False)),
         "--norm-obs normalizes state vectors, and pixel frames are scaled to [0, 1] inside the "
         "encoder; give --no-norm-obs (this env's preset may have turned it on)"),
        (not (pixels and getattr(cfg, "her", False)),
         "--pixels observes rendered frames (and with keep-state the state vector), which hold "
         "no goal keys for --her; drop one of them (a Dict env with image and goal keys takes "
         "--her without --pixels)"),
    ]


def multi_input_checks(cfg: RunSettings) -> list[tuple[bool, str]]:
    """The checks of a run on a Dict observation with image keys (``obs_layout``, recorded when
    the run opens its env: :mod:`helmsman.training.multi_input`)."""
    images = any(":image:" in entry for entry in cfg.obs_layout)
    if not images or cfg.pixels != "off":  # --pixels has its own checks above
        return []
    return [
        (getattr(type(cfg), "pixel_networks", False),
         f"{cfg.label} has no image networks; train this env's image observations (an image Box, "
         "or a Dict's image keys) with any other algorithm (sac, td3, crossq, ppo, ...), or drop "
         "its image keys"),
        (not getattr(cfg, "norm_obs", False),
         "--norm-obs normalizes state vectors, and the Dict observation's image keys are scaled "
         "to [0, 1] inside the encoder; give --no-norm-obs (this env's preset may have turned it "
         "on)"),
    ]


def run_control_checks(cfg: RunSettings) -> list[tuple[bool, str]]:
    """The checks of the checkpoint history and the stop rules."""
    return [
        (cfg.keep_checkpoints >= 0,
         f"keep_checkpoints must be 0 (no history) or more, not {cfg.keep_checkpoints}; give "
         "--keep-checkpoints N with N >= 0"),
        (cfg.history_every >= 0, "history_every must be 0 (every checkpoint_every) or more"),
        (cfg.stop_return is None or math.isfinite(cfg.stop_return),
         "stop_return must be a finite number"),
        (cfg.stop_success is None or 0.0 < cfg.stop_success <= 1.0,
         "stop_success must be a success rate in (0, 1]"),
        (cfg.stop_no_improvement >= 0,
         "stop_no_improvement must be 0 (off) or a number of env steps"),
    ]


@dataclass(frozen=True)
class ScheduleSettings(RunSettings):
    """:class:`RunSettings` and the learning-rate schedule every algorithm takes (the base of the
    off-policy and on-policy configs; its field is among each algorithm's own flags)."""

    lr_schedule: Literal["constant", "linear", "cosine"] = "constant"
    """Learning rates of all the algorithm's optimizers over the run: constant, linear (to 0) or
    cosine (to 0), by env steps done / total steps, so a resume continues it exactly."""

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (self.lr_schedule == "constant" or getattr(self, "compile", False) is not True,
             "a compiled update takes its learning rate as a constant, so lr_schedule "
             f"{self.lr_schedule!r} would recompile it at every step; drop --compile or use "
             "--lr-schedule constant"),
        ]

    def extension_notes(self, old_steps: int, step: int) -> list[str]:
        """The parent's notes and what the longer run does to each schedule: it stretches over
        the new total (:func:`helmsman.core.schedules.extension_notes`)."""
        from helmsman.core.schedules import extension_notes

        return super().extension_notes(old_steps, step) + extension_notes(self, old_steps, step)


def _valid_track(text: str) -> bool:
    from helmsman.training.trackers import TRACKERS, tracker_names

    return all(name in TRACKERS for name in tracker_names(text))


def _valid_filter(text: str) -> bool:
    from helmsman.core.filters import parse_filter

    try:
        parse_filter(text)
    except HelmsmanError:
        return False
    return True


# -- type checks -----------------------------------------------------------------------------------
class _Mismatch(Exception):
    pass


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any) -> Any:
    """``value`` as a ``tp`` (a field's annotation): lists become tuples, ints floats and integral
    floats ints; anything else that is not a ``tp`` raises :class:`_Mismatch`."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, arg)
            except _Mismatch:
                pass
        raise _Mismatch
    if origin is Literal:
        if any(value == choice and type(value) is type(choice) for choice in args):
            return value
        raise _Mismatch
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise _Mismatch
        return tuple(_coerce(v, args[0]) for v in value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _Mismatch
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise _Mismatch
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise _Mismatch
    if tp is str:
        if isinstance(value, str):
            return value
        raise _Mismatch
    return value


def _describe(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args if a is not type(None)) + " or None"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is tuple:
        inner = _describe(args[0]).removeprefix("an ").removeprefix("a ")
        return f"a list of {inner}s such as (64, 64)"
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    return names.get(tp, str(tp))


# -- presets ---------------------------------------------------------------------------------------
def env_family(env_id: str) -> str:
    """``"HalfCheetah"`` for ``"HalfCheetah-v5"`` (a namespace prefix dropped too)."""
    return env_id.rsplit("/", 1)[-1].split("-v")[0]


def default_preset(env_id: str, presets: Mapping[str, Any]) -> str | None:
    """The preset an env id gets by default: its own (``InvertedPendulum-v5`` ->
    ``invertedpendulum``, ``Pendulum-v1`` -> ``pendulum``) where the algorithm has one, else
    ``fetch`` for Gymnasium-Robotics' Fetch tasks and ``mujoco`` for the other MuJoCo envs of
    Gymnasium."""
    own = env_family(env_id).lower()
    if own in presets:
        return own
    import gymnasium as gym

    from helmsman.training.envs import register_known_providers

    if env_id.split(":")[-1] not in gym.registry:
        register_known_providers()
    try:
        entry = str(gym.spec(env_id).entry_point)
    except Exception:
        return None
    if entry.startswith("gymnasium_robotics"):  # robot arms and hands: no locomotion settings
        return "fetch" if ".fetch." in entry and "fetch" in presets else None
    return "mujoco" if "mujoco" in entry and "mujoco" in presets else None


RECURRENT_FIELDS = frozenset({"recurrent", "recurrent_hidden", "seq_len", "burn_in"})
"""The recurrent-policy fields of PPO and SAC (:mod:`helmsman.training.recurrent`,
:mod:`helmsman.training.recurrent_replay`), named when an algorithm without recurrent policies is
given one."""
RECURRENT_ALGORITHMS = "ppo or sac"
"""The algorithms with recurrent policies, as a message names them."""


def config_values(cls: type[RunSettings], values: Mapping[str, Any], source: str,
                  stored: bool = False) -> dict[str, Any]:
    """``values`` with renamed fields under their new names and unknown ones refused (``source``
    says where they came from, for the message); retired ones are dropped from ``stored`` values
    (an older run's) and refused from given ones."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key in cls.retired:
            if stored:
                continue
            flag = "--" + key.replace("_", "-")
            raise HelmsmanError(
                f"{key} does nothing in {cls.label}: {cls.retired[key]}; leave {flag} unset."
            )
        if key in cls.aliases:
            key, value = cls.aliases[key][0], cls.aliases[key][1].get(value, value)
        name = cls.renamed.get(key, key)
        if name in out:
            raise HelmsmanError(f"{source} sets {name!r} twice (once as {key!r}); give it once.")
        out[name] = value
    unknown = set(out) - {f.name for f in fields(cls)}
    recurrent = sorted(unknown & RECURRENT_FIELDS)
    if recurrent and "recurrent" not in {f.name for f in fields(cls)}:
        raise HelmsmanError(
            f"{', '.join(recurrent)}: {cls.label} has no recurrent policies; they train with "
            f"{RECURRENT_ALGORITHMS} (helmsman train sac --recurrent lstm; Python: "
            "helmsman.train('sac', ..., recurrent='lstm'))."
        )
    if unknown:
        raise HelmsmanError(
            f"unknown {cls.label} setting(s) {', '.join(sorted(unknown))} in {source}."
        )
    return out


def read_config_file(path: str) -> dict[str, Any]:
    """A config file's settings: a flat table of config fields (``preset`` and ``algo`` allowed)."""
    file = Path(path)
    if not file.is_file():
        raise HelmsmanError(f"config file {path!r} does not exist.")
    text = file.read_text()
    try:
        if file.suffix == ".toml":
            if sys.version_info >= (3, 11):
                import tomllib
            else:  # Python 3.10
                import tomli as tomllib

            values = tomllib.loads(text)
        elif file.suffix == ".json":
            values = json.loads(text)
        elif file.suffix in (".yaml", ".yml"):
            try:
                import yaml
            except ImportError:
                raise HelmsmanError(f"reading {path!r} needs PyYAML (pip install pyyaml); or "
                                    "write it as TOML.") from None
            values = yaml.safe_load(text)
        else:
            raise HelmsmanError(f"config file {path!r} must end in .toml, .json, .yaml or .yml.")
    except HelmsmanError:
        raise
    except Exception as exc:  # a syntax error of any of the three formats
        raise HelmsmanError(f"config file {path!r} cannot be read ({exc}).") from None
    if not isinstance(values, dict) or any(isinstance(v, dict) for v in values.values()):
        raise HelmsmanError(
            f"config file {path!r} must be a flat table of settings (key = value lines)."
        )
    return values
