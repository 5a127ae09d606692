"""``helmsman check-env``: the checks an env must pass before a long run, one sentence per finding.

The checks are what helmsman relies on, each found by running the env (a few hundred random
actions from its own seeded action space), not by reading its code:

- the action space is a flat ``Box`` of floats with finite bounds, ``low < high``, and the
  observation space a ``Box`` of numbers or a ``Dict`` of them (the very checks ``helmsman
  train`` makes, :func:`~helmsman.training.envs.action_space_problem`);
- ``reset(seed=...)`` returns ``(obs, info)`` and ``step`` ``(obs, reward, terminated,
  truncated, info)`` with an info dict, numbers and booleans where Gymnasium says;
- every observation lies in the observation space with its shape and dtype, and no observation
  or reward is NaN or infinite;
- two resets with the same seed give the same observation and, for the same actions, the same
  trajectory (what exact resumes and seeded evaluations rest on);
- a goal env (``achieved_goal``/``desired_goal``) has a ``compute_reward`` that, called on a batch
  as Hindsight Experience Replay calls it (empty infos), gives the rewards ``step`` gave;
- with ``render``, ``render_mode="rgb_array"`` gives ``[H, W, 3]`` uint8 frames (what
  ``--video-every`` and ``enjoy --video`` record).

Gymnasium's own passive checker is taken out of the env, so each problem is said once, here. A
``module:EnvId`` or an env factory is imported and run: the user named it on the command line, as
for ``helmsman train`` (only code named by a run folder needs ``--trust-env-code``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from helmsman.errors import HelmsmanError
from helmsman.training.envs import (
    EnvRef,
    FlatDictObservation,
    action_space_problem,
    check_finite,
    dict_entry_problem,
    observation_space_problem,
)

DETERMINISM_STEPS = 100
"""The most steps of the two trajectories compared by the determinism check."""


@dataclass(frozen=True)
class Finding:
    """One check's outcome: what passed, briefly, or one sentence saying what to fix."""

    check: str
    ok: bool
    text: str


@dataclass(frozen=True)
class EnvCheck:
    """Every finding of :func:`check_env` on one env."""

    env_id: str
    steps: int
    seed: int
    findings: list[Finding] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(f.ok for f in self.findings)

    @property
    def failed(self) -> list[Finding]:
        return [f for f in self.findings if not f.ok]


def check_env(env: str | EnvRef, steps: int = 300, seed: int = 0,
              render: bool = False) -> EnvCheck:
    """Run every check on ``env`` (an id, ``module:EnvId`` or :class:`EnvRef`): ``steps`` random
    steps from ``reset(seed=seed)``, and the render check when ``render``."""
    if steps < 1:
        raise HelmsmanError(f"--steps must be at least 1, got {steps}.")
    ref = EnvRef.of(env)
    label = ref.id or ref.factory
    report = EnvCheck(label, steps, seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Gymnasium's and the env's warnings: findings say it
        made = _make(ref, label, None)
        try:
            report.findings.extend(_spaces(made, label))
            report.findings.extend(_dynamics(made, label, steps, seed))
        finally:
            made.close()
        if render:
            report.findings.append(_render(ref, label, seed))
    return report


def _make(ref: EnvRef, label: str, render_mode: str | None) -> gym.Env:
    """The env as its id or factory makes it, without Gymnasium's passive checker."""
    try:
        env = ref.make_raw(render_mode)
    except HelmsmanError:
        raise
    except Exception as exc:
        raise HelmsmanError(
            f"making {label} raised {_error(exc)}; fix its constructor."
        ) from None
    if isinstance(env, gym.wrappers.PassiveEnvChecker):
        return env.env
    outer = env
    while isinstance(outer, gym.Wrapper):
        if isinstance(outer.env, gym.wrappers.PassiveEnvChecker):
            outer.env = outer.env.env
        outer = outer.env
    return env


# -- spaces ----------------------------------------------------------------------------------------
def _spaces(env: gym.Env, label: str) -> list[Finding]:
    """The action space and the observation space, as ``helmsman train`` checks them."""
    space = env.action_space
    problem = action_space_problem(space, label, "helmsman")
    if problem is None and not np.issubdtype(space.dtype, np.floating):
        problem = (f"{label}'s action space has dtype {space.dtype}; continuous actions are "
                   "floats, so declare the Box with dtype=np.float32.")
    action = Finding("action space", problem is None,
                     problem or f"a Box of shape {space.shape} and dtype {space.dtype}, finite "
                                "bounds with low < high")
    obs = env.observation_space
    problem = None
    if isinstance(obs, gym.spaces.Dict):
        problems = (dict_entry_problem(k, s) for k, s in obs.spaces.items())
        problem = next((p for p in problems if p is not None), None)
        if problem is None:
            problem = observation_space_problem(FlatDictObservation(env).observation_space, label)
        passed = f"a Dict of Boxes ({', '.join(obs.spaces)})"
    else:
        problem = observation_space_problem(obs, label)
        passed = f"a Box of shape {getattr(obs, 'shape', None)} and dtype {obs.dtype}"
    return [action, Finding("observation space", problem is None, problem or passed)]


# -- reset and step --------------------------------------------------------------------------------
@dataclass
class _Steps:
    """What the random steps found: the first problem of each kind, and the goal transitions."""

    problems: dict[str, str] = field(default_factory=dict)
    goals: list[tuple[np.ndarray, np.ndarray, float]] = field(default_factory=list)
    taken: int = 0

    def note(self, check: str, problem: str | None) -> None:
        if problem is not None and check not in self.problems:
            self.problems[check] = problem


def _dynamics(env: gym.Env, label: str, steps: int, seed: int) -> list[Finding]:
    """reset, step, the observations and rewards of ``steps`` random steps, determinism, and the
    goal env's reward; a reset or step that fails leaves the checks after it out."""
    found = _Steps()
    obs = _reset(env, label, seed, found)
    if obs is not None:
        _random_steps(env, label, steps, seed, found)
    passed = {
        "reset": "reset(seed=...) returns (obs, info dict)",
        "step": "returns (obs, reward, terminated, truncated, info dict)",
        "observations": f"in the space, of its dtype, finite over {found.taken} steps",
        "rewards": f"finite numbers over {found.taken} steps",
    }
    findings = []
    for check, text in passed.items():
        if check in found.problems or not (found.problems.keys() & {"reset", "step"}):
            findings.append(Finding(check, check not in found.problems,
                                    found.problems.get(check, text)))
    if found.problems.keys() & {"reset", "step"}:
        return findings
    findings.append(_determinism(env, label, seed, min(steps, DETERMINISM_STEPS)))
    goal = _goal(env, label, found.goals)
    return findings + ([goal] if goal is not None else [])


def _reset(env: gym.Env, label: str, seed: int, found: _Steps) -> Any:
    """The first observation of ``reset(seed=seed)``, or ``None`` with the problem noted."""
    try:
        out = env.reset(seed=seed)
    except TypeError as exc:
        found.note("reset", f"reset(seed={seed}) raised TypeError ({exc}); define "
                            "reset(self, *, seed=None, options=None) and call "
                            "super().reset(seed=seed) in it.")
        return None
    except Exception as exc:
        found.note("reset", f"reset(seed={seed}) raised {_error(exc)}; fix reset().")
        return None
    if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[1], dict)):
        found.note("reset", f"reset() returned {_shape_of(out)}; return (observation, info) "
                            "with info a dict, as Gymnasium 1.x envs do.")
        return None
    found.note("observations", _observation_problem(env.observation_space, out[0], "reset()"))
    return out[0]


def _random_steps(env: gym.Env, label: str, steps: int, seed: int, found: _Steps) -> None:
    """``steps`` random actions (the action space seeded with ``seed``), a reset after each
    episode's end; the first problem of each kind is noted in ``found``."""
    env.action_space.seed(seed)
    for t in range(1, steps + 1):
        try:
            out = env.step(env.action_space.sample())
        except Exception as exc:
            found.note("step", f"step() raised {_error(exc)} at env step {t}; "
                               "fix step().")
            return
        problem = _step_problem(out)
        if problem is not None:
            found.note("step", problem)
            return
        found.taken = t
        obs, reward, terminated, truncated, _ = out
        flat = _flat(obs)
        bad = check_finite(t, flat, float(reward)) if flat is not None else None
        if bad is not None and bad.startswith("the reward"):
            found.note("rewards", f"{bad}; make step() return finite rewards (guard the "
                                  "computation that overflows or divides by zero).")
        elif bad is not None:
            found.note("observations", f"{bad}; make step() return finite observations.")
        else:
            where = f"step() at env step {t}"
            found.note("observations", _observation_problem(env.observation_space, obs, where))
        if isinstance(obs, dict) and {"achieved_goal", "desired_goal"} <= obs.keys():
            found.goals.append((np.asarray(obs["achieved_goal"]), np.asarray(obs["desired_goal"]),
                                float(reward)))
        if terminated or truncated:
            env.reset()


def _step_problem(out: Any) -> str | None:
    """Why what ``step()`` returned is not Gymnasium's 5-tuple, or ``None``."""
    if not (isinstance(out, tuple) and len(out) == 5):
        return (f"step() returned {_shape_of(out)}; return (observation, reward, terminated, "
                "truncated, info), as Gymnasium 1.x envs do.")
    _, reward, terminated, truncated, info = out
    if isinstance(reward, (bool, np.bool_)) or not isinstance(
            reward, (int, float, np.integer, np.floating)):
        return (f"step() returned a reward of type {type(reward).__name__}; return a plain "
                "number (float(reward)).")
    for name, flag in (("terminated", terminated), ("truncated", truncated)):
        if not isinstance(flag, (bool, np.bool_)):
            return (f"step() returned {name} of type {type(flag).__name__}; return a bool "
                    f"(bool({name})).")
    if not isinstance(info, dict):
        return f"step() returned an info of type {type(info).__name__}; return a dict ({{}})."
    return None


def _error(exc: BaseException) -> str:
    """``TypeError: message``, or the bare name of an exception without a message."""
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _shape_of(out: Any) -> str:
    if isinstance(out, tuple):
        return f"a tuple of {len(out)}"
    return f"a value of type {type(out).__name__}"


# -- observations ----------------------------------------------------------------------------------
def _observation_problem(space: gym.Space, obs: Any, where: str) -> str | None:
    """Why ``obs`` (what ``where`` returned) is not an observation of ``space``, or ``None``."""
    if isinstance(space, gym.spaces.Dict):
        if not isinstance(obs, dict):
            return (f"{where} returned a {type(obs).__name__} observation for a Dict space; "
                    f"return a dict with the keys {sorted(space.spaces)}.")
        if set(obs) != set(space.spaces):
            return (f"{where} returned an observation with the keys {sorted(obs)} for a space "
                    f"with the keys {sorted(space.spaces)}; make them agree.")
        for key, sub in space.spaces.items():
            problem = _observation_problem(sub, obs[key], f"{where}'s observation[{key!r}]")
            if problem is not None:
                return problem
        return None
    what = where if where.endswith("]") else f"{where}'s observation"
    if not isinstance(space, gym.spaces.Box):
        return None if space.contains(obs) else f"{what} is not in {space}; make them agree."
    if not isinstance(obs, np.ndarray):
        return (f"{what} is a {type(obs).__name__}, not a NumPy array; return "
                f"np.asarray(obs, dtype=np.{space.dtype}).")
    if obs.shape != space.shape:
        return (f"{what} has shape {obs.shape} but the observation space has shape "
                f"{space.shape}; make them agree.")
    if obs.dtype != space.dtype:
        return (f"{what} has dtype {obs.dtype} but the observation space has {space.dtype}; "
                f"return obs.astype(np.{space.dtype}) or declare the Box with "
                f"dtype=np.{obs.dtype}.")
    values = np.asarray(obs, dtype=np.float64).ravel()
    low = np.broadcast_to(space.low, space.shape).astype(np.float64).ravel()
    high = np.broadcast_to(space.high, space.shape).astype(np.float64).ravel()
    outside = np.flatnonzero(np.isfinite(values) & ((values < low) | (values > high)))
    if outside.size:
        i = int(outside[0])
        return (f"{what} is outside the observation space (index {i} is {values[i]:g}, bounds "
                f"[{low[i]:g}, {high[i]:g}]); widen the Box's bounds or clip the observation.")
    return None


def _flat(obs: Any) -> np.ndarray | None:
    """An observation as one float64 vector (a Dict's entries in key order), or ``None``."""
    try:
        if isinstance(obs, dict):
            parts = [np.asarray(obs[k], dtype=np.float64).ravel() for k in sorted(obs)]
            return np.concatenate(parts) if parts else np.zeros(0)
        return np.asarray(obs, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return None


# -- determinism -----------------------------------------------------------------------------------
def _trajectory(env: gym.Env, seed: int, actions: list[Any]) -> list[tuple[Any, ...]]:
    """``reset(seed=seed)``'s observation, then ``(obs, reward, terminated, truncated)`` for each
    action until the episode ends."""
    obs, _ = env.reset(seed=seed)
    out: list[tuple[Any, ...]] = [(_flat(obs),)]
    for action in actions:
        obs, reward, terminated, truncated, _ = env.step(action)
        out.append((_flat(obs), float(reward), bool(terminated), bool(truncated)))
        if terminated or truncated:
            break
    return out


def _same(a: tuple[Any, ...], b: tuple[Any, ...]) -> bool:
    return all(np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b, strict=True))


def _determinism(env: gym.Env, label: str, seed: int, steps: int) -> Finding:
    """Two resets with ``seed`` and the same ``steps`` actions give the same trajectory."""
    space = env.action_space
    space.seed(seed + 1)
    actions = [space.sample() for _ in range(steps)]
    try:
        first, second = _trajectory(env, seed, actions), _trajectory(env, seed, actions)
    except Exception as exc:
        return Finding("determinism", False, f"replaying seeded actions raised "
                                             f"{_error(exc)}; fix step().")
    if not _same(first[0], second[0]):
        return Finding("determinism", False, (
            f"reset(seed={seed}) twice gave different observations; draw the initial state from "
            "self.np_random after super().reset(seed=seed), not from np.random or random."))
    for t, (a, b) in enumerate(zip(first[1:], second[1:], strict=False), start=1):
        if not _same(a, b):
            return Finding("determinism", False, (
                f"the same seed and actions gave different trajectories from env step {t}; draw "
                "every random number of step() from self.np_random."))
    if len(first) != len(second):
        return Finding("determinism", False, (
            "the same seed and actions gave episodes of different lengths; draw every random "
            "number of step() from self.np_random."))
    return Finding("determinism", True, f"reset(seed={seed}) twice: the same observation, then "
                                        f"the same {len(first) - 1} steps for the same actions")


# -- goal envs -------------------------------------------------------------------------------------
def _goal(env: gym.Env, label: str, goals: list[tuple[np.ndarray, np.ndarray, float]]
          ) -> Finding | None:
    """A goal env's ``compute_reward`` against ``step``'s rewards, batched as HER calls it;
    ``None`` for an env that is no goal env."""
    space = env.observation_space
    keys = set(space.spaces) if isinstance(space, gym.spaces.Dict) else set()
    present = sorted(keys & {"achieved_goal", "desired_goal"})
    compute = getattr(env.unwrapped, "compute_reward", None)
    if not present and compute is None:
        return None
    if len(present) != 2:
        missing = sorted({"achieved_goal", "desired_goal"} - keys)
        return Finding("goal env", False, (
            f"{label}'s observation has {', '.join(present) or 'no goal keys'} but not "
            f"{', '.join(missing)}; a goal env (for --her) needs achieved_goal and "
            "desired_goal both."))
    if not callable(compute):
        return Finding("goal env", False, (
            f"{label} has achieved_goal and desired_goal but no compute_reward(achieved_goal, "
            "desired_goal, info); add one, vectorized over a leading batch axis, for --her."))
    return _goal_rewards(compute, goals)


def _goal_rewards(compute: Any, goals: list[tuple[np.ndarray, np.ndarray, float]]) -> Finding:
    """``compute_reward`` on the batch of every step's goals, with empty infos as HER passes
    them, against the rewards ``step`` returned."""
    n = len(goals)
    achieved, desired = np.stack([g[0] for g in goals]), np.stack([g[1] for g in goals])
    rewards = np.array([g[2] for g in goals])
    vectorize = ("make it vectorized over the leading axis (np.linalg.norm(..., axis=-1)), as "
                 "HER relabels a batch at once")
    try:
        out = np.asarray(compute(achieved, desired, np.array([{} for _ in range(n)])))
    except Exception as exc:
        return Finding("goal env", False, f"compute_reward on a batch of {n} goals raised "
                                          f"{_error(exc)}; {vectorize}.")
    if out.shape != (n,):
        return Finding("goal env", False, f"compute_reward on a batch of {n} goals returned "
                                          f"shape {out.shape}, not ({n},); {vectorize}.")
    bad = np.flatnonzero(~np.isclose(out, rewards, rtol=1e-5, atol=1e-6))
    if bad.size:
        i = int(bad[0])
        return Finding("goal env", False, (
            f"compute_reward gives {out[i]:g} where step() returned {rewards[i]:g} (random step "
            f"{i + 1}); compute step()'s reward with compute_reward from the new observation's "
            "goals, so that relabelled rewards are the env's own."))
    return Finding("goal env", True, f"compute_reward on a batch of {n} goals agrees with "
                                     "step()'s rewards")


# -- render ----------------------------------------------------------------------------------------
def _render(ref: EnvRef, label: str, seed: int) -> Finding:
    """``render_mode="rgb_array"`` gives ``[H, W, 3]`` uint8 frames after a reset."""
    from helmsman.training.video import call_render, frame_problem, offscreen_rendering

    offscreen_rendering()
    try:
        env = _make(ref, label, "rgb_array")
    except HelmsmanError as exc:
        return Finding("render", False, f"making {label} with render_mode='rgb_array' failed "
                                        f"({str(exc).rstrip('.')}); let it take render_mode.")
    try:
        env.reset(seed=seed)
        frame = call_render(env, label)
    except HelmsmanError as exc:
        return Finding("render", False, str(exc))
    except Exception as exc:
        return Finding("render", False, f"render() raised {_error(exc)}; make "
                                        "render_mode='rgb_array' return an RGB array.")
    finally:
        env.close()
    problem = frame_problem(frame, label, strict=True)
    if problem is not None:
        return Finding("render", False, problem + ".")
    height, width, _ = frame.shape
    return Finding("render", True, f"rgb_array frames of {height}x{width}x3 uint8")


def describe(report: EnvCheck) -> str:
    """One line per check (ok or FAIL, what passed or what to fix), and the verdict."""
    lines = [f"check-env {report.env_id} ({report.steps} random steps, seed {report.seed}):"]
    width = max(len(f.check) for f in report.findings) + 1
    lines += [f"  {'ok' if f.ok else 'FAIL':<5} {f.check + ':':<{width}} {f.text}"
              for f in report.findings]
    if report.ok:
        lines.append(f"All {len(report.findings)} checks passed: {report.env_id} is ready for "
                     "helmsman train.")
    return "\n".join(lines)


__all__ = ["EnvCheck", "Finding", "check_env", "describe"]
