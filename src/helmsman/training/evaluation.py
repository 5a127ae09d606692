"""Evaluation of a policy: seeded episodes, their returns, and the smoothness of its actions.

An evaluation seeds every episode, so it depends only on the policy and never on what the env
did before; the smoothness measures (jerk, sign flips, high-frequency power) read each episode's
actions on the ``[-1, 1]`` scale of the action bounds, so they mean the same on every env.
"""

from __future__ import annotations

from typing import Any, Protocol, cast

import gymnasium as gym
import numpy as np


class Policy(Protocol):
    """What every helmsman policy offers."""

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray: ...


def clamp_to_space(action: Any, space: gym.Space[Any]) -> np.ndarray:
    """``action`` (one ``[A]`` or a batch ``[N, A]``) in the env's own dtype, clamped to the env's
    own bounds, as every helmsman path hands actions to an env. Policies compute in float32, so
    their bounds are the float32 roundings of the env's: a float64 Box of ``[-0.3, 0.7]`` has
    float32 bounds one ulp outside it (``-0.30000001192``). Clamping in the env's dtype with its
    own bounds makes every action one the env's ``Box.contains`` accepts; for a float32 Box it
    changes nothing, since the policies already clamp to those very bounds. ``space`` is a Box
    (every env a run opens is checked to have one)."""
    space = cast(gym.spaces.Box, space)
    return np.clip(np.asarray(action).astype(space.dtype), space.low, space.high)


HIGH_FREQ_CUTOFF: float = 0.25
"""Default cutoff of ``high_freq_power``, as a fraction of the Nyquist frequency (0.5 cycles/step):
power above ``0.125`` cycles/step, i.e. in oscillations shorter than 8 steps, counts as chatter."""


def high_freq_power(unit: np.ndarray, cutoff: float = HIGH_FREQ_CUTOFF) -> float:
    """Share of an action sequence's power above ``cutoff * Nyquist``, in ``[0, 1]``.

    ``unit: [T, A]`` (or ``[T]``). Each dimension has its mean removed (the DC bin carries no
    chatter); its one-sided periodogram ``|rfft|^2`` counts every bin strictly between DC and
    Nyquist twice, so by Parseval the share of power is the share of the sequence's variance.
    Dimensions are pooled by power: the result is the high-frequency power summed over
    dimensions over the total summed over dimensions, so a dimension that barely moves weighs
    little (an unweighted mean would let a near-constant joint's numerical noise count fully).
    A constant sequence, or one shorter than 2 steps, has no power and gives 0.

    No window is applied: a slow component whose period does not divide ``T`` leaks a little
    power into other bins, less the more periods the episode holds, none over whole periods.
    """
    if not 0.0 <= cutoff <= 1.0:
        raise ValueError(f"cutoff is a fraction of the Nyquist frequency in [0, 1], got {cutoff}.")
    raw = np.asarray(unit, dtype=np.float64)
    if len(raw) < 2:
        return 0.0
    raw = raw.reshape(len(raw), -1)  # [T, A]
    x = raw - raw.mean(axis=0)
    power = np.abs(np.fft.rfft(x, axis=0)) ** 2  # [T // 2 + 1, A]
    freq = np.fft.rfftfreq(len(x))  # cycles per step, 0 .. 0.5
    weight = np.full(len(freq), 2.0)
    weight[0] = 0.0  # DC: zero after removing the mean, excluded all the same
    if len(x) % 2 == 0:
        weight[-1] = 1.0  # the Nyquist bin has no mirror image
    power = power * weight[:, None]
    total = float(power.sum())  # = T * sum((x - mean)^2), by Parseval
    # The mean of a constant sequence is off by an ulp, which leaves a residue of relative size
    # ~1e-32 rather than 0; a variance 1e-20 of the mean square or below counts as constant.
    if total <= 1e-20 * len(x) * float(np.square(raw).sum()):
        return 0.0
    return float(power[freq > cutoff * 0.5].sum() / total)


def action_smoothness(
    actions: np.ndarray, low: np.ndarray, high: np.ndarray, cutoff: float = HIGH_FREQ_CUTOFF
) -> dict[str, float]:
    """Chatter measures of one episode's actions ``[T, A]`` (or ``[T]``), in normalized units.

    Actions are first mapped from the env's bounds ``[low, high]`` onto ``[-1, 1]`` per
    dimension, so every measure means the same on every env (a bang-bang policy has jerk 2):

    - ``action_jerk``: mean ``|a_t - a_{t-1}|`` over steps and dimensions;
    - ``sign_flip_rate``: share of consecutive steps where a component changes sign about the
      centre of its range;
    - ``high_freq_power``: share of power above ``cutoff`` times Nyquist (see
      :func:`high_freq_power`; the affine map to ``[-1, 1]`` rescales each dimension, which
      changes how dimensions are pooled but not a single dimension's share).

    An episode shorter than 2 steps has no consecutive pair and gives 0 for all three.
    """
    actions = np.asarray(actions, dtype=np.float64)
    if len(actions) < 2:
        return {"action_jerk": 0.0, "sign_flip_rate": 0.0, "high_freq_power": 0.0}
    actions = actions.reshape(len(actions), -1)  # [T, A]
    unit = (actions - (high + low) / 2.0) / ((high - low) / 2.0)
    diff = np.abs(np.diff(unit, axis=0))
    flips = np.signbit(unit[1:]) != np.signbit(unit[:-1])
    return {
        "action_jerk": float(diff.mean()),
        "sign_flip_rate": float(flips.mean()),
        "high_freq_power": high_freq_power(unit, cutoff),
    }


def start_episode(policy: Any) -> None:
    """Tell a policy that carries a state from step to step (a recurrent one: ``reset()``) that
    an episode starts; a stateless policy has nothing to reset."""
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()


def evaluate_policy(policy: Policy, env: gym.Env, episodes: int, seed: int,
                    deterministic: bool = True) -> dict[str, Any]:
    """Run ``episodes`` full episodes; episode ``i`` starts from ``env.reset(seed=seed + i)``.

    Seeding every episode makes an evaluation depend only on the policy, never on what the
    env did before, so evaluations inside a resumed run equal those of an uninterrupted one.
    The smoothness measures (:func:`action_smoothness`, normalized units) are computed per
    episode and averaged over episodes, each episode weighing the same. Where the env reports
    ``info["is_success"]`` (goal-conditioned envs), ``success_rate`` is the share of episodes
    whose last step succeeded.
    """
    space = cast(gym.spaces.Box, env.action_space)  # a Box: clamp_to_space says why
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    returns, lengths = [], []
    smooth: dict[str, list[float]] = {
        "action_jerk": [], "sign_flip_rate": [], "high_freq_power": [],
    }
    successes = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        start_episode(policy)
        done, ep_return, actions = False, 0.0, []
        while not done:
            action = clamp_to_space(policy.act(obs, deterministic=deterministic), env.action_space)
            obs, reward, terminated, truncated, info = env.step(action)
            applied = getattr(env, "applied_action", None)  # what a deployment filter passed on
            actions.append(action if applied is None else applied)
            ep_return += float(reward)
            done = terminated or truncated
        returns.append(ep_return)
        lengths.append(len(actions))
        if "is_success" in info:  # goal-conditioned envs say whether the last step reached the goal
            successes.append(float(info["is_success"]))
        episode = action_smoothness(np.asarray(actions, dtype=np.float64), low, high)
        for key, value in episode.items():
            smooth[key].append(value)
    return {
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "episodes": episodes,
        "returns": returns,
        "mean_length": float(np.mean(lengths)),
        **{key: float(np.mean(values)) for key, values in smooth.items()},
        **({"success_rate": float(np.mean(successes))} if len(successes) == episodes else {}),
    }


__all__ = [
    "HIGH_FREQ_CUTOFF",
    "Policy",
    "action_smoothness",
    "clamp_to_space",
    "evaluate_policy",
    "high_freq_power",
    "start_episode",
]
