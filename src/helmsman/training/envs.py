"""Environments: creation with clear errors, action-space checks, snapshots, vector envs."""

from __future__ import annotations

import ast
import difflib
import importlib
import io
import json
import pickle
import sys
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
import numpy as np

from helmsman.errors import HelmsmanError


@dataclass(frozen=True)
class EnvRef:
    """What a run needs to rebuild its env, stored in its config: a Gymnasium id (``module:EnvId``
    imports ``module`` first, as ``gym.make`` does, so a package can register its envs) with
    ``kwargs`` (``"key=value"`` texts, values read as Python literals), or a factory's import path
    (``"package.module:function"``, called with no arguments), or a serialized ``EnvSpec`` (an env
    instance given in Python, wrappers included)."""

    id: str
    kwargs: tuple[str, ...] = ()
    factory: str = ""
    spec: str = ""
    action_filter: str = ""
    """A deployment filter (:mod:`helmsman.core.filters`) wrapped around the env, when set."""
    pixels: str = "off"
    """``"on"``: observations are the env's rendered frames (:mod:`helmsman.training.pixels`)."""
    pixels_size: int = 84
    """The side of a pixel observation's square frames."""
    frame_stack: int = 1
    """Observations stacked (1: none)."""
    action_repeat: int = 1
    """Env steps per action (1: none)."""
    obs_mask: tuple[int, ...] = ()
    """Observation entries dropped (:mod:`helmsman.training.masking`; empty: none)."""

    @classmethod
    def of(cls, cfg: Any) -> EnvRef:
        """The env of a config (or of a config's dict, as a checkpoint stores it); an env id or an
        :class:`EnvRef` stands for itself."""
        if isinstance(cfg, EnvRef):
            return cfg
        if isinstance(cfg, str):
            return cls(cfg)
        get = cfg.get if isinstance(cfg, Mapping) else (lambda k, d: getattr(cfg, k, d))
        return cls(get("env", ""), tuple(get("env_kwargs", ())), get("env_factory", ""),
                   get("env_spec", ""), get("action_filter", ""), get("pixels", "off"),
                   get("pixels_size", 84), get("frame_stack", 1), get("action_repeat", 1),
                   tuple(get("obs_mask", ())))

    def keyword_arguments(self) -> dict[str, Any]:
        return parse_env_kwargs(self.kwargs)

    def make(self, render_mode: str | None = None) -> gym.Env:
        pixels = self.pixels != "off"
        if pixels:  # frames rendered offscreen, whatever else asked for a render mode
            from helmsman.training.pixels import offscreen

            offscreen()
            render_mode = "rgb_array"
        env = self.make_raw(render_mode)
        from helmsman.core.nets import image_layout

        if not pixels and image_layout(env.observation_space) is not None:
            from helmsman.training.pixels import ImageAsDict

            env = ImageAsDict(env)  # a camera env: one image key of the multi-input path
        if isinstance(env.observation_space, gym.spaces.Dict) and not pixels:
            from helmsman.core.multi_input import has_image_keys

            # A Dict with image keys is flattened after its frames are stacked (below); one of
            # vectors alone here, as always (its frame stack concatenates the flat vectors).
            if not has_image_keys(env.observation_space):
                env = FlatDictObservation(env)
        if self.obs_mask:
            from helmsman.training.masking import MaskObservation

            env = MaskObservation(env, self.obs_mask)
        if pixels or self.frame_stack != 1 or self.action_repeat != 1:
            from helmsman.training.pixels import wrap

            env = wrap(env, self)
        if isinstance(env.observation_space, gym.spaces.Dict):  # image keys, --pixels keep-state
            env = FlatDictObservation(env)
        if self.action_filter:
            from helmsman.core.filters import ActionFilter

            env = ActionFilter(env, self.action_filter)
        return env

    def make_raw(self, render_mode: str | None = None) -> gym.Env:
        """The env as its id, factory or spec makes it, before helmsman's own wrappers (the flat
        vector of a ``Dict`` observation, the action filter) that :meth:`make` adds."""
        route_mujoco_warnings()
        if "gymnasium_robotics" in sys.modules:  # imported by the user, or by a factory's module
            patch_gymnasium_robotics()
        kwargs: dict[str, Any] = {} if render_mode is None else {"render_mode": render_mode}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # MuJoCo model deprecation chatter
            if self.factory:
                factory = _import(self.factory, "env factory")
                try:
                    env = factory(**kwargs, **self.keyword_arguments())
                except TypeError as exc:
                    raise HelmsmanError(
                        f"the env factory {self.factory!r} refused its arguments "
                        f"{sorted(kwargs) + list(self.kwargs)} "
                        f"({exc}); let it take them (render_mode for videos, --env-kwargs)."
                    ) from None
                if not isinstance(env, gym.Env):  # issue 42
                    raise HelmsmanError(
                        f"the env factory {self.factory!r} returned {type(env).__name__}, not a "
                        "Gymnasium env; make it return one (gymnasium.make(...) or an Env)."
                    )
                return env
            if self.spec:
                return gym.make(gym.envs.registration.EnvSpec.from_json(self.spec), **kwargs)
        return make_env(self.id, render_mode, **self.dmc_render(), **self.keyword_arguments())

    def dmc_render(self) -> dict[str, Any]:
        """A DeepMind Control Suite env's frames for ``--pixels``, rendered at the pixel size from
        camera 0 (2 for quadruped), as DrQ, PlaNet and Dreamer render them: square frames
        without a resize, 4-10x cheaper than the suite's 240x320 frames resized (unless
        ``--env-kwargs`` sets ``render_kwargs``)."""
        if self.pixels == "off" or not self.id.startswith("dm_control/") \
                or "render_kwargs" in self.keyword_arguments():
            return {}
        camera = 2 if self.id.startswith("dm_control/quadruped") else 0
        size = self.pixels_size
        return {"render_kwargs": {"height": size, "width": size, "camera_id": camera}}


# -- trust: no code named by a run folder runs unasked ---------------------------------------------
Trust = bool | str
"""Whether the env code a run folder names may be imported and run: ``True`` (``--trust-env-code``,
``trust_env_code=True``), ``False``, or the env id the user gives again (``--env``), which trusts
the run's ``module:EnvId`` when it is that very id."""


def env_code(ref: EnvRef) -> str | None:
    """What of ``ref`` would import and run code that no installed registration vouches for (its
    factory, the module of a ``module:EnvId``, an env spec's entry points), described for a
    message; ``None`` for a Gymnasium id registered by an installed package (with literal
    kwargs), which imports nothing the run names."""
    if ref.factory:
        return f"the env factory {ref.factory!r}"
    if ref.spec:
        return _spec_code(ref.spec)
    if ":" in ref.id:
        return f"the module {ref.id.partition(':')[0]!r} of the env {ref.id!r}"
    return None


def _spec_code(text: str) -> str | None:
    """The entry point of a serialized ``EnvSpec`` that is not the one its id is registered with,
    or one of its wrappers' that is not Gymnasium's own; ``None`` when all are."""
    try:
        data = json.loads(text)
        env_id, entry = data["id"], data["entry_point"]
        wrappers = [w["entry_point"] for w in data.get("additional_wrappers") or ()]
    except (ValueError, KeyError, TypeError):
        return "an env spec that cannot be read"
    if not isinstance(env_id, str) or env_id not in gym.registry:
        register_known_providers()
    registered = gym.registry.get(env_id) if isinstance(env_id, str) else None
    if registered is None or registered.entry_point != entry or not isinstance(entry, str):
        return f"the entry point {entry!r} of its env spec"
    for point in wrappers:
        if not isinstance(point, str) or not point.startswith("gymnasium.wrappers."):
            return f"the wrapper entry point {point!r} of its env spec"
    return None


def require_trusted(ref: EnvRef, source: str, trust: Trust) -> None:
    """Refuse, in one sentence naming it and the opt-in, to make an env whose code ``source`` (a
    run folder's ``config.json`` or checkpoint) names, unless ``trust`` says the user vouches for
    it (:data:`Trust`). Run folders are input that may come from anyone."""
    if isinstance(trust, str) and trust:
        if trust != ref.id:
            raise HelmsmanError(
                f"--env {trust!r} is not the env of {source} ({ref.id!r}); give that env id "
                "again to trust its module, or leave --env out."
            )
        if not (ref.factory or ref.spec):
            return
    elif trust is True:
        return
    code = env_code(ref)
    if code is None:
        return
    by_id = ":" in ref.id and not (ref.factory or ref.spec)
    again = f" or give --env {ref.id} again" if by_id else ""
    raise HelmsmanError(
        f"{source} names {code}, code that helmsman does not import or run unasked from a run "
        f"folder; if you trust it, pass --trust-env-code (Python: trust_env_code=True){again}."
    )


def parse_env_kwargs(entries: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """``("gravity=9.8", "mode='hard'", "cheat=True")`` as keyword arguments (Python literals,
    else the text itself), with one-sentence errors."""
    out: dict[str, Any] = {}
    for entry in entries:
        key, sep, text = entry.partition("=")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise HelmsmanError(
                f"cannot read env kwarg {entry!r}; write it as key=value, e.g. --env-kwargs "
                "gravity=9.8."
            )
        try:
            out[key] = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            out[key] = text.strip()
    return out


def _import(path: str, what: str) -> Callable[..., Any]:
    module, _, name = path.partition(":")
    try:
        obj: Any = importlib.import_module(module)
        for part in name.split(".") if name else ():
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise HelmsmanError(
            f"cannot import the {what} {path!r} ({exc}); put its module on PYTHONPATH or install "
            "it."
        ) from None
    except Exception as exc:  # the module's own code failed on import (issue 42)
        raise HelmsmanError(
            f"importing the {what} {path!r} raised {type(exc).__name__}: {exc}; fix that module."
        ) from None
    return obj


def factory_path(factory: Callable[..., Any]) -> str:
    """The ``module:qualname`` of a module-level function, so a run can call it again; a clear
    error for lambdas and local functions, which no later command could find."""
    module, name = getattr(factory, "__module__", None), getattr(factory, "__qualname__", "")
    if not module or not name or "<" in name or module == "__main__":
        raise HelmsmanError(
            f"the env factory {factory!r} cannot be found again by evaluate, export or resume (a "
            "lambda, a "
            "local function or a script's __main__); define it at the top level of an importable "
            "module."
        )
    return f"{module}:{name}"


def make_env(env_id: str, render_mode: str | None = None, **kwargs: Any) -> gym.Env:
    """``gym.make(env_id)`` with one-sentence errors for unknown ids and missing extras;
    ``env_id`` may be ``module:EnvId``, which imports ``module`` (that registers it) first."""
    route_mujoco_warnings()
    name = env_id
    if ":" in env_id:
        module, _, name = env_id.partition(":")
        if module.split(".")[0] == "gymnasium_robotics":
            register_known_providers()  # quietly, and patched for MuJoCo 4
        _import(module, "module of env")
    if name not in gym.registry:
        register_known_providers()
    elif "gymnasium_robotics" in sys.modules:
        patch_gymnasium_robotics()
    if name not in gym.registry and name.startswith("dm_control/"):
        import importlib.util

        if importlib.util.find_spec("shimmy") is None or importlib.util.find_spec(
                "dm_control") is None:
            raise HelmsmanError(
                f"environment {name!r} is from the DeepMind Control Suite, which needs Shimmy and "
                "dm_control: pip install 'helmsman[dmc]'."
            )
    if name not in gym.registry:
        close = difflib.get_close_matches(name, list(gym.registry), n=3, cutoff=0.6)
        hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise HelmsmanError(
            f"unknown environment id {name!r}: it is not registered with Gymnasium.{hint} For an "
            "env of your "
            "own, pass --env package.module:EnvId (the module registers it when imported)."
        )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # MuJoCo model deprecation chatter
            if render_mode is not None:  # not every env's constructor takes render_mode
                kwargs["render_mode"] = render_mode
            return gym.make(name, **kwargs)
    except gym.error.DependencyNotInstalled as exc:
        raise HelmsmanError(
            f"environment {env_id!r} needs a package that is not installed: {exc}"
        ) from None
    except TypeError as exc:  # an env kwarg its constructor does not take
        raise HelmsmanError(
            f"environment {env_id!r} refused its arguments ({exc}); check --env-kwargs."
        ) from None


# -- Dict observations (goal-conditioned envs) -----------------------------------------------------
GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")
"""The keys of a goal-conditioned env (Gymnasium-Robotics' ``GoalEnv``), laid out first, in this
order."""


class FlatDictObservation(gym.ObservationWrapper):
    """A ``Dict`` of flat ``Box`` observations as one vector: ``observation``, ``achieved_goal``,
    ``desired_goal`` first (those present), then the other keys sorted, each flattened.

    ``layout`` maps each key to its slice of the vector, so Hindsight Experience Replay can find
    and replace the goals; ``compute_reward`` is the env's own (a ``GoalEnv`` offers it). Every
    helmsman env with a ``Dict`` space gets this wrapper, so policies, evaluation and export all
    see the same flat vector (an exported policy takes it in this order).
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        spaces = cast(gym.spaces.Dict, env.observation_space).spaces
        keys = [k for k in GOAL_KEYS if k in spaces] + sorted(
            k for k in spaces if k not in GOAL_KEYS
        )
        lows, highs, self.layout, start = [], [], {}, 0
        for key in keys:
            problem = dict_entry_problem(key, spaces[key])
            if problem is not None:
                raise HelmsmanError(problem)
            sub = cast(gym.spaces.Box, spaces[key])  # a Box of numbers, as just checked
            size = int(np.prod(sub.shape))
            self.layout[key] = slice(start, start + size)
            lows.append(np.broadcast_to(sub.low, sub.shape).ravel())
            highs.append(np.broadcast_to(sub.high, sub.shape).ravel())
            start += size
        self.observation_space = gym.spaces.Box(np.concatenate(lows).astype(np.float32),
                                                np.concatenate(highs).astype(np.float32),
                                                dtype=np.float32)

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate(
            [np.asarray(observation[k], dtype=np.float32).ravel() for k in self.layout]
        )

    @property
    def is_goal_env(self) -> bool:
        return {"achieved_goal", "desired_goal"} <= set(self.layout) and callable(
            getattr(self.env.unwrapped, "compute_reward", None)
        )

    def compute_reward(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any
    ) -> np.ndarray:
        return cast(Any, self.env.unwrapped).compute_reward(achieved_goal, desired_goal, info)


def dict_layout(env: gym.Env) -> FlatDictObservation | None:
    """The :class:`FlatDictObservation` wrapper inside ``env``, if it has one."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, FlatDictObservation):
            return env
        env = env.env
    return None


def route_mujoco_warnings() -> None:
    """Send MuJoCo's own warnings (printed by its C library: MuJoCo 4 warns about the
    ``settotalmass`` attribute of Gymnasium's models each time one is compiled) through Python's
    ``warnings``, where making an env silences them, as it silences Gymnasium's. Left alone when
    the process has set its own MuJoCo warning handler."""
    if "mujoco" not in sys.modules:
        try:
            import mujoco  # noqa: F401
        except ImportError:
            return
    mujoco = sys.modules["mujoco"]
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(
            lambda message: warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)
        )


def register_known_providers() -> None:
    """Import the installed env packages that register ids on import (Gymnasium-Robotics'
    ``FetchReach-v4`` and friends, Shimmy's ``dm_control/...``), so ``--env FetchReach-v4``
    works without ``module:``."""
    import contextlib

    try:  # the DeepMind Control Suite through Shimmy: dm_control/cartpole-swingup-v0 and friends
        import shimmy

        gym.register_envs(shimmy)
    except ImportError:
        pass
    try:
        # Its import prints a notice about old Adroit envs to stderr, which would end up in
        # front of every message of ours (an unknown env id's included).
        with contextlib.redirect_stderr(io.StringIO()):
            import gymnasium_robotics
    except ImportError:
        return
    gym.register_envs(gymnasium_robotics)
    patch_gymnasium_robotics()


def patch_gymnasium_robotics() -> None:
    """Make Gymnasium-Robotics' joint helpers work with MuJoCo >= 4.

    ``mujoco_utils.set_joint_qpos`` and its siblings assert ``joint_type in (mjJNT_HINGE,
    mjJNT_SLIDE)``; since MuJoCo 4 an ``mjtJoint`` member no longer equals the ``numpy.int32``
    that ``model.jnt_type`` holds when it is the left operand, so every Fetch env fails its
    first reset. The helpers get a ``mujoco`` whose ``mjtJoint`` members are plain ints (all
    else is MuJoCo's own); nothing changes where the comparison already works.
    """
    try:
        import mujoco
        from gymnasium_robotics.utils import mujoco_utils
    except ImportError:
        return
    slide = mujoco.mjtJoint.mjJNT_SLIDE
    if np.int32(int(slide)) in (slide,) or getattr(mujoco_utils.mujoco, "_helmsman_patch", False):
        return
    import types

    proxy: Any = types.ModuleType("mujoco")  # attributes of its own: mypy knows none
    proxy.__getattr__ = lambda name: getattr(mujoco, name)  # PEP 562: everything else is MuJoCo's
    proxy.mjtJoint = types.SimpleNamespace(
        **{k: int(v) for k, v in mujoco.mjtJoint.__members__.items()}
    )
    proxy._helmsman_patch = True
    mujoco_utils.mujoco = proxy


def check_box_env(env: gym.Env, algo: str) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Check that ``env`` suits a continuous-action algorithm; returns ``(obs_dim, A, low, high)``.

    The action space must be a ``Box`` with finite bounds, ``high > low`` everywhere; the
    observation space must be a flat ``Box`` (:func:`action_space_problem`,
    :func:`observation_space_problem`, which ``helmsman check-env`` runs too).
    """
    env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
    problem = action_space_problem(env.action_space, env_id, algo.upper())
    if problem is None:
        problem = observation_space_problem(env.observation_space, env_id)
    if problem is not None:
        raise HelmsmanError(problem)
    space = cast(gym.spaces.Box, env.action_space)  # both Boxes, as just checked
    obs_space = cast(gym.spaces.Box, env.observation_space)
    low, high = space.low.astype(np.float64).ravel(), space.high.astype(np.float64).ravel()
    return int(obs_space.shape[0]), int(space.shape[0]), low, high


def action_space_problem(space: gym.Space, env_id: str, needs: str) -> str | None:
    """Why ``space`` is no action space for a continuous policy (``needs`` names who needs one,
    for the message), as one sentence with its fix; ``None`` when it is a flat ``Box`` with finite
    bounds and ``high > low`` everywhere."""
    if not isinstance(space, gym.spaces.Box):
        return (
            f"{needs} needs a continuous Box action space, but {env_id} has {space}; "
            "pick an environment with continuous actions (Pendulum-v1, HalfCheetah-v5, ...)."
        )
    low, high = space.low.astype(np.float64).ravel(), space.high.astype(np.float64).ravel()
    if len(space.shape) != 1:
        return (f"{env_id}'s action space has shape {space.shape}; helmsman needs a flat vector "
                "of actions.")
    if np.isnan(low).any() or np.isnan(high).any():
        return (f"{env_id}'s action bounds contain NaN ({space}); give the Box finite low and "
                "high values.")
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        return (
            f"{env_id}'s action bounds are infinite ({space}); a squashed policy needs finite "
            "bounds, "
            "so wrap the env in gymnasium.wrappers.ClipAction or RescaleAction with finite limits."
        )
    if not (high > low).all():
        return (f"{env_id}'s action space has high <= low in some dimension ({space}); give "
                "every dimension low < high.")
    return None


def observation_space_problem(space: gym.Space, env_id: str) -> str | None:
    """Why helmsman cannot train on observations of ``space`` (after a ``Dict`` was flattened by
    :class:`FlatDictObservation`), as one sentence with its fix; ``None`` for a flat ``Box``."""
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        return (
            f"{env_id}'s observation space is {space}; helmsman needs a flat Box "
            "(wrap the env in gymnasium.wrappers.FlattenObservation)."
        )
    return None


def dict_entry_problem(key: str, space: gym.Space) -> str | None:
    """Why the ``Dict`` observation entry ``key`` cannot be flattened, or ``None`` for a Box (an
    image or a numeric vector, :mod:`helmsman.training.multi_input`)."""
    if not isinstance(space, gym.spaces.Box):
        return (
            f"the observation key {key!r} is a {type(space).__name__}; helmsman reads Dict "
            "observations made of Box entries only (uint8 images and numeric vectors), so wrap "
            "the env to turn it into a Box."
        )
    return None


def check_finite(step: int, obs: np.ndarray, reward: float) -> str | None:
    """Describe a NaN or inf in an observation or reward, or return ``None`` when all is finite."""
    if not np.isfinite(reward):
        return f"the reward at env step {step} is {reward}"
    if not np.isfinite(obs).all():
        bad = np.flatnonzero(~np.isfinite(obs))[:5].tolist()
        return f"the observation at env step {step} has non-finite values at indices {bad}"
    return None


# -- snapshots, so that a resumed run continues the very episode it stopped in --------------------
def snapshot_env(env: gym.Env) -> bytes | None:
    """Serialize ``env`` mid-episode, or return ``None`` when it cannot be done.

    Pure-Python environments pickle as they are. MuJoCo environments pickle to a fresh copy
    (Gymnasium re-creates them from their constructor arguments), so their full integration
    state (``mj_getState(mjSTATE_INTEGRATION)``, warm start included) and their plain
    attributes (arrays, numbers, strings: a Fetch env's goal) are stored beside. The
    environment's own random generator is stored in both cases.
    """
    base = env.unwrapped
    extra: dict[str, Any] = {"np_random": _rng_state(base.np_random)}
    if hasattr(base, "model") and hasattr(base, "data"):
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(base.model, spec))
        mujoco.mj_getState(base.model, base.data, state, spec)
        extra["mujoco"] = state
        # The copy is rebuilt from constructor arguments, so the env's own plain attributes
        # (a Fetch env's goal) are carried beside its physics.
        extra["attrs"] = {
            k: np.copy(v) if isinstance(v, np.ndarray) else v
            for k, v in vars(base).items()
            if isinstance(v, (np.ndarray, bool, int, float, str))
        }
        extra.update(_camera_state(base))
    try:
        buf = io.BytesIO()
        pickle.dump((env, extra), buf)
        return buf.getvalue()
    except Exception:  # an env holding C handles (box2d, renderers) cannot be pickled
        return None


# Where helmsman's modules lived before they were grouped into packages (issue 41): an env
# snapshot pickled then names its wrappers by the old paths, and still restores.
FORMER_MODULES = {
    "helmsman.envs": "helmsman.training.envs",
    "helmsman.filters": "helmsman.core.filters",
    "helmsman.normalize": "helmsman.core.normalize",
    "helmsman.noise": "helmsman.training.noise",
}


class _Unpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that reads a class pickled under a former module path from its
    module of today (:data:`FORMER_MODULES`)."""

    def find_class(self, module: str, name: str) -> Any:
        return super().find_class(FORMER_MODULES.get(module, module), name)


def restore_env(blob: bytes) -> gym.Env:
    """Inverse of :func:`snapshot_env`. Only restore snapshots you wrote yourself (pickle)."""
    route_mujoco_warnings()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the copy compiles its MuJoCo model again
        env, extra = _Unpickler(io.BytesIO(blob)).load()
    base = env.unwrapped
    _set_rng_state(base.np_random, extra["np_random"])
    if "mujoco" in extra:
        import mujoco

        for key, value in extra.get("attrs", {}).items():
            setattr(base, key, value)
        mujoco.mj_setState(
            base.model, base.data, extra["mujoco"], mujoco.mjtState.mjSTATE_INTEGRATION
        )
        mujoco.mj_forward(base.model, base.data)
        _set_camera_state(base, extra)
    return env


def _rng_state(rng: Any) -> Any:
    """An env's random generator's state: a ``Generator``'s bit-generator state, or a legacy
    ``RandomState``'s (dm_control's envs through Shimmy hold one) as ``("RandomState", state)``."""
    if isinstance(rng, np.random.RandomState):
        return ("RandomState", rng.get_state())
    return rng.bit_generator.state


def _set_rng_state(rng: Any, state: Any) -> None:
    if isinstance(state, tuple) and state and state[0] == "RandomState":
        rng.set_state(state[1])
    else:
        rng.bit_generator.state = state


CAMERA_FIELDS = ("type", "fixedcamid", "trackbodyid", "lookat", "distance", "azimuth", "elevation")
"""What a MuJoCo viewer's camera is (``mjvCamera``): what a pixel env's frames are seen from."""


def _camera_state(base: Any) -> dict[str, Any]:
    """A MuJoCo env's renderer state that its pickled copy would not get right, for
    :func:`snapshot_env`: the camera config (Gymnasium's InvertedPendulum-v5 and
    InvertedDoublePendulum-v5 pickle their constructor arguments out of order, so the copy would
    take the reset noise scale for it) and each open viewer's camera (its ``lookat`` is set from
    the state at the viewer's first render, so a copy would look from elsewhere: other frames)."""
    renderer = getattr(base, "mujoco_renderer", None)
    config = getattr(renderer, "default_cam_config", None)
    if not isinstance(config, dict):
        return {}
    viewers = getattr(renderer, "_viewers", {})
    cameras = {
        mode: {k: np.copy(getattr(v.cam, k)) for k in CAMERA_FIELDS}
        for mode, v in viewers.items() if mode != "human" and hasattr(v, "cam")
    }
    return {"camera": dict(config), "cameras": cameras}


def _set_camera_state(base: Any, extra: dict[str, Any]) -> None:
    """Inverse of :func:`_camera_state` on a restored copy (its viewers opened as they were)."""
    if "camera" not in extra or not hasattr(base, "mujoco_renderer"):
        return
    renderer = base.mujoco_renderer
    renderer.default_cam_config = extra["camera"]
    for mode, camera in extra.get("cameras", {}).items():
        viewer = renderer._get_viewer(render_mode=mode)
        for key, value in camera.items():
            if np.ndim(value):
                getattr(viewer.cam, key)[:] = value
            else:
                setattr(viewer.cam, key, value.item())


# -- vector envs ----------------------------------------------------------------------------------
VectorMode = str  # "sync" or "async"


def make_vec_env(env_id: str | EnvRef, num_envs: int, vector: VectorMode = "sync",
                 envs: list[gym.Env] | None = None) -> gym.vector.VectorEnv:
    """``num_envs`` copies of ``env_id`` behind Gymnasium's vector API, in ``SAME_STEP`` autoreset.

    In ``SAME_STEP`` mode (Gymnasium >= 1.0) a sub-env that ends an episode is reset inside the
    same ``step()``: the returned observation is the first of the new episode and the true final
    observation is in ``infos["final_obs"][i]`` (where ``infos["_final_obs"][i]``). So every step
    is a real transition (no dummy step after an autoreset, as in the default ``NEXT_STEP``
    mode) and truncations can bootstrap from the true final observation.

    ``envs`` (sync only) wraps existing envs, say ones restored by :func:`restore_vec_env`.
    """
    if vector not in ("sync", "async"):
        raise HelmsmanError(f"unknown vector mode {vector!r}; use 'sync' or 'async'.")
    if num_envs < 1:
        raise HelmsmanError(f"num_envs must be at least 1, got {num_envs}.")
    ref = EnvRef.of(env_id)
    ref.make().close()  # one-sentence errors for unknown ids, in this process
    mode = gym.vector.AutoresetMode.SAME_STEP
    if envs is not None:
        return gym.vector.SyncVectorEnv([(lambda e=e: e) for e in envs], autoreset_mode=mode)
    fns = [ref.make for _ in range(num_envs)]
    if vector == "async":
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=mode)
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)


def snapshot_vec_env(vec: gym.vector.VectorEnv) -> list[bytes] | None:
    """:func:`snapshot_env` of every sub-env of a sync vector env; ``None`` for async ones
    (their envs live in other processes) or when any sub-env cannot be snapshotted."""
    if not isinstance(vec, gym.vector.SyncVectorEnv):
        return None
    blobs = [snapshot_env(e) for e in vec.envs]
    return None if any(b is None for b in blobs) else cast(list[bytes], blobs)


def restore_vec_env(env_id: str | EnvRef, blobs: list[bytes]) -> gym.vector.VectorEnv:
    """Inverse of :func:`snapshot_vec_env`: a sync vector env of the restored sub-envs."""
    return make_vec_env(env_id, len(blobs), "sync", envs=[restore_env(b) for b in blobs])
