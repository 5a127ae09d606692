"""Environments: creation with clear errors, action-space checks, snapshots, evaluation."""

from __future__ import annotations

import difflib
import io
import pickle
import warnings
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from helmsman.errors import HelmsmanError


class Policy(Protocol):
    """What every helmsman policy offers."""

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray: ...


def make_env(env_id: str, render_mode: str | None = None, **kwargs: Any) -> gym.Env:
    """``gym.make(env_id)`` with one-sentence errors for unknown ids and missing extras."""
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.6)
        hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise HelmsmanError(f"unknown environment id {env_id!r}: it is not registered with Gymnasium.{hint}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # MuJoCo model deprecation chatter
            if render_mode is not None:  # not every env's constructor takes render_mode
                kwargs["render_mode"] = render_mode
            return gym.make(env_id, **kwargs)
    except gym.error.DependencyNotInstalled as exc:
        raise HelmsmanError(f"environment {env_id!r} needs a package that is not installed: {exc}") from None


def check_box_env(env: gym.Env, algo: str) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Check that ``env`` suits a continuous-action algorithm; returns ``(obs_dim, A, low, high)``.

    The action space must be a ``Box`` with finite bounds, ``high > low`` everywhere; the
    observation space must be a flat ``Box``.
    """
    env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise HelmsmanError(
            f"{algo.upper()} needs a continuous Box action space, but {env_id} has {space}; "
            "pick an environment with continuous actions (Pendulum-v1, HalfCheetah-v5, ...)."
        )
    low, high = space.low.astype(np.float64).ravel(), space.high.astype(np.float64).ravel()
    if len(space.shape) != 1:
        raise HelmsmanError(f"{env_id}'s action space has shape {space.shape}; helmsman needs a flat vector of actions.")
    if np.isnan(low).any() or np.isnan(high).any():
        raise HelmsmanError(f"{env_id}'s action bounds contain NaN ({space}); give the Box finite low and high values.")
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise HelmsmanError(
            f"{env_id}'s action bounds are infinite ({space}); a squashed policy needs finite bounds, "
            "so wrap the env in gymnasium.wrappers.ClipAction or RescaleAction with finite limits."
        )
    if not (high > low).all():
        raise HelmsmanError(f"{env_id}'s action space has high <= low in some dimension ({space}).")
    obs_space = env.observation_space
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise HelmsmanError(
            f"{env_id}'s observation space is {obs_space}; helmsman needs a flat Box "
            "(wrap the env in gymnasium.wrappers.FlattenObservation)."
        )
    return int(obs_space.shape[0]), int(space.shape[0]), low, high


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
    state (``mj_getState(mjSTATE_INTEGRATION)``, warm start included) is stored beside. The
    environment's own random generator is stored in both cases.
    """
    base = env.unwrapped
    extra: dict[str, Any] = {"np_random": base.np_random.bit_generator.state}
    if hasattr(base, "model") and hasattr(base, "data"):
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(base.model, spec))
        mujoco.mj_getState(base.model, base.data, state, spec)
        extra["mujoco"] = state
    try:
        buf = io.BytesIO()
        pickle.dump((env, extra), buf)
        return buf.getvalue()
    except Exception:  # an env holding C handles (box2d, renderers) cannot be pickled
        return None


def restore_env(blob: bytes) -> gym.Env:
    """Inverse of :func:`snapshot_env`. Only restore snapshots you wrote yourself (pickle)."""
    env, extra = pickle.loads(blob)
    base = env.unwrapped
    base.np_random.bit_generator.state = extra["np_random"]
    if "mujoco" in extra:
        import mujoco

        mujoco.mj_setState(base.model, base.data, extra["mujoco"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(base.model, base.data)
    return env


# -- evaluation ---------------------------------------------------------------------------------
def action_smoothness(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> dict[str, float]:
    """Chatter measures of one episode's actions ``[T, A]``, in normalized units ``[-1, 1]``.

    ``action_jerk``: mean ``|a_t - a_{t-1}|``; ``sign_flip_rate``: share of consecutive steps
    where a component changes sign about the centre of its range.
    """
    if len(actions) < 2:
        return {"action_jerk": 0.0, "sign_flip_rate": 0.0}
    unit = (actions - (high + low) / 2.0) / ((high - low) / 2.0)
    diff = np.abs(np.diff(unit, axis=0))
    flips = np.signbit(unit[1:]) != np.signbit(unit[:-1])
    return {"action_jerk": float(diff.mean()), "sign_flip_rate": float(flips.mean())}


def evaluate_policy(policy: Policy, env: gym.Env, episodes: int, seed: int, deterministic: bool = True) -> dict[str, Any]:
    """Run ``episodes`` full episodes; episode ``i`` starts from ``env.reset(seed=seed + i)``.

    Seeding every episode makes an evaluation depend only on the policy, never on what the
    env did before, so evaluations inside a resumed run equal those of an uninterrupted one.
    """
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    returns, lengths, jerks, flips = [], [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done, ep_return, actions = False, 0.0, []
        while not done:
            action = policy.act(obs, deterministic=deterministic)
            actions.append(action)
            obs, reward, terminated, truncated, _ = env.step(action)
            ep_return += float(reward)
            done = terminated or truncated
        smooth = action_smoothness(np.asarray(actions, dtype=np.float64), low, high)
        returns.append(ep_return)
        lengths.append(len(actions))
        jerks.append(smooth["action_jerk"])
        flips.append(smooth["sign_flip_rate"])
    return {
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "episodes": episodes,
        "returns": returns,
        "mean_length": float(np.mean(lengths)),
        "action_jerk": float(np.mean(jerks)),
        "sign_flip_rate": float(np.mean(flips)),
    }


# -- vector envs ----------------------------------------------------------------------------------
VectorMode = str  # "sync" or "async"


def make_vec_env(env_id: str, num_envs: int, vector: VectorMode = "sync",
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
    make_env(env_id).close()  # one-sentence errors for unknown ids, in this process
    mode = gym.vector.AutoresetMode.SAME_STEP
    if envs is not None:
        return gym.vector.SyncVectorEnv([(lambda e=e: e) for e in envs], autoreset_mode=mode)
    fns = [lambda: make_env(env_id) for _ in range(num_envs)]
    if vector == "async":
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=mode)
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)


def snapshot_vec_env(vec: gym.vector.VectorEnv) -> list[bytes] | None:
    """:func:`snapshot_env` of every sub-env of a sync vector env; ``None`` for async ones
    (their envs live in other processes) or when any sub-env cannot be snapshotted."""
    if not isinstance(vec, gym.vector.SyncVectorEnv):
        return None
    blobs = [snapshot_env(e) for e in vec.envs]
    return None if any(b is None for b in blobs) else blobs


def restore_vec_env(env_id: str, blobs: list[bytes]) -> gym.vector.VectorEnv:
    """Inverse of :func:`snapshot_vec_env`: a sync vector env of the restored sub-envs."""
    return make_vec_env(env_id, len(blobs), "sync", envs=[restore_env(b) for b in blobs])
