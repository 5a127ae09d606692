"""Discretization: continuous policies (SAC, TD3) against DQN over a grid of K bins per dimension.

The seed argues that discretizing actions fails twice: the joint action count ``K^m`` explodes
with the action dimension ``m``, and a coarse grid (``K = 3``: hard left, centre, hard right)
drives the plant with bang-bang chatter. This study measures both.

1. The count: ``K^m`` for the MuJoCo suite's action dimensions at ``K = 3, 5, 11``, with the
   memory of the Q head alone (256 hidden units, float32) and whether ``helmsman train dqn-grid``
   accepts the grid (``--max-actions``, default 65,536) or refuses it.
2. Training: on Pendulum-v1 (1 action) and Reacher-v5 (2 actions, so ``K^2`` joint actions), SAC,
   TD3 and DQN-grid with ``K = 3`` and ``K = 11`` trained for the same env steps with the same
   networks, batch, learning rate and warm-up; the final deterministic evaluation return (mean
   over 10 seeded episodes), and the smoothness of the evaluated actions: mean ``|a_t - a_{t-1}|``
   on the ``[-1, 1]`` scale (bang-bang is 2), the sign-flip rate about the centre of the range,
   and the share of spectral power above a quarter of the Nyquist frequency. Action traces of
   one seeded evaluation episode are plotted side by side.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from helmsman.studies._report import (
    StudyRun,
    figure,
    image,
    log,
    markdown_table,
    mean_std,
    plot_runs,
    save_figure,
    train_run,
)

NAME = "discretization"
# Action dimensions of the MuJoCo suite (Gymnasium v5) and the seed's 7-joint arm (Pusher).
SUITE = {"InvertedPendulum": 1, "Reacher": 2, "Hopper": 3, "HalfCheetah": 6, "Walker2d": 6,
         "Pusher": 7, "Ant": 8, "Humanoid": 17}
GRID_BINS = (3, 5, 11)
MAX_ACTIONS = 65_536
VARIANTS: list[tuple[str, str, dict[str, Any]]] = [  # (label, algorithm, overrides)
    ("SAC", "sac", {}),
    ("TD3", "td3", {}),
    ("DQN-grid K=3", "dqn-grid", {"bins": 3}),
    ("DQN-grid K=11", "dqn-grid", {"bins": 11}),
]
ENVS = ("Pendulum-v1", "Reacher-v5")


def settings(quick: bool) -> dict[str, Any]:
    """The budget every variant gets: same steps, warm-up, networks, batch and learning rates."""
    common = dict(progress=False, tensorboard=False, eval_episodes=10)
    if quick:
        return dict(common, steps=400, learning_starts=100, hidden=(16, 16), batch_size=32,
                    eval_every=200, eval_episodes=1, log_every=100, buffer_size=400,
                    checkpoint_every=400)
    return dict(common, steps=15_000, learning_starts=1_000, hidden=(256, 256), batch_size=256,
                eval_every=1_500, log_every=500, buffer_size=100_000, checkpoint_every=15_000)


def _lr(algo: str, lr: float) -> dict[str, Any]:
    if algo == "sac":
        return {"actor_lr": lr, "critic_lr": lr, "alpha_lr": lr}
    if algo == "td3":
        return {"actor_lr": lr, "critic_lr": lr}
    return {"lr": lr}


def count_table() -> str:
    """``K^m`` for the suite, the Q head's memory and whether dqn-grid takes the grid; and the
    ``K·m`` outputs of ``dqn-grid --factorized`` (one head per dimension) at the same ``K``."""
    rows = []
    for env, m in SUITE.items():
        row: list[Any] = [env, m]
        for k in GRID_BINS:
            n = k**m
            head = 4 * 256 * n
            verdict = "trains" if n <= MAX_ACTIONS else "refused"
            row.append(f"{n:,} ({head / 2**20:,.1f} MiB, {verdict})")
        row.append(" / ".join(f"{k * m:,}" for k in GRID_BINS))
        rows.append(row)
    factorized = "K·m (--factorized), K = " + " / ".join(str(k) for k in GRID_BINS)
    headers = ["env", "action dims m", *(f"K = {k}: K^m (Q head, dqn-grid)" for k in GRID_BINS),
               factorized]
    return markdown_table(headers, rows)


def trace(policy: Any, env_id: str, seed: int) -> np.ndarray:
    """The deterministic actions ``[T, A]`` (env units) of one evaluation episode seeded
    ``seed``."""
    from helmsman.training.envs import make_env

    env = make_env(env_id)
    obs, _ = env.reset(seed=seed)
    actions, done = [], False
    while not done:
        action = policy.act(obs, deterministic=True)
        actions.append(np.asarray(action, dtype=np.float64).reshape(-1))
        obs, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
    env.close()
    return np.asarray(actions)


def run(out: Path, quick: bool = False, seed: int = 0) -> str:
    """Train every variant on both envs, write ``out/report.md`` with tables and plots, return the
    main table."""
    study = StudyRun(NAME, Path(out), quick, seed)
    out, base = study.out, settings(quick)
    lr = 1e-3  # the Pendulum presets' rate for all three algorithms; it serves Reacher too
    outcomes, traces = [], {}
    for env_id in ENVS:
        for label, algo, extra in VARIANTS:
            log(f"{NAME}: {label} on {env_id}")
            o = train_run(out, algo, label.replace(" ", "").replace("=", ""), env_id, seed,
                          base, **_lr(algo, lr), **extra)
            o.label = label
            outcomes.append(o)
            if o.policy is not None:
                traces[(env_id, label)] = trace(o.policy, env_id, 1_000_000 + seed)
    table = results_table(outcomes)
    # Learning curves and smoothness over training, one figure per env.
    panels = [("eval/return", "return"), ("eval/action_jerk", "|a_t - a_t-1|"),
              ("eval/high_freq_power", "power share")]
    figures = [image(plot_runs([o for o in outcomes if o.env == env_id], panels,
                               out / f"curves-{env_id}.png",
                               title=f"{env_id}: evaluation during training"), f"{env_id} curves")
               for env_id in ENVS]
    trace_png = plot_traces(traces, out / "action-traces.png")
    sections = [
        ("The joint action count K^m", count_table()),
        ("Training at an equal budget", f"{base['steps']:,} env steps per run, seed {seed}, "
         f"networks {'x'.join(map(str, base['hidden']))}, batch {base['batch_size']}, learning "
         f"rate {lr:g}, {base['learning_starts']:,} random steps. Smoothness from the final "
         f"evaluation (mean over its episodes).\n\n{table}\n\n" + "\n".join(figures)),
        ("Action traces", "One deterministic evaluation episode per policy (reset seed "
         f"{1_000_000 + seed}).\n\n{image(trace_png, 'action traces')}"),
        ("Summary per policy", _summary(outcomes)),
    ]
    study.write("Study: discretized against continuous actions", sections, measured=__doc__ or "")
    return table


def results_table(outcomes: list) -> str:
    """Each run's final evaluation: return, smoothness, its joint action count and wall time."""
    rows = []
    for o in outcomes:
        bins = dict(VARIANTS[[v[0] for v in VARIANTS].index(o.label)][2]).get("bins")
        m = 1 if o.env.startswith("Pendulum") else 2
        rows.append([
            o.env, o.label, "continuous" if bins is None else f"{bins**m:,}",
            o.last("eval/return"), o.last("eval/action_jerk"), o.last("eval/sign_flip_rate"),
            o.last("eval/high_freq_power"), round(o.seconds),
        ])
    return markdown_table(
        ["env", "policy", "actions", "final eval return", "mean |a_t - a_t-1|", "sign-flip rate",
         "power above Nyquist/4", "wall s"], rows)


def plot_traces(traces: dict[tuple[str, str], np.ndarray], path: Path) -> Path:
    """Action traces side by side: one row per env, one column per variant."""
    fig, axes = figure(len(ENVS), len(VARIANTS), panel=(3.2, 2.2))
    for r, env_id in enumerate(ENVS):
        for c, (label, _, _) in enumerate(VARIANTS):
            ax = axes[r, c]
            actions = traces.get((env_id, label))
            if actions is not None:
                for d in range(actions.shape[1]):
                    ax.plot(actions[:, d], lw=0.9, label=f"a[{d}]")
            ax.set_title(f"{label}, {env_id}", fontsize=8)
            ax.set_xlabel("step")
            ax.grid(True, alpha=0.3)
    axes[0, 0].set_ylabel("action (env units)")
    return save_figure(fig, path)


def _summary(outcomes: list) -> str:
    """Mean over envs of each smoothness measure per policy (one seed per env)."""
    rows = []
    for label, _, _ in VARIANTS:
        mine = [o for o in outcomes if o.label == label]
        rows.append([label, *(mean_std([o.last(k) for o in mine]) for k in
                              ("eval/action_jerk", "eval/sign_flip_rate", "eval/high_freq_power"))])
    return markdown_table(["policy", "mean |a_t - a_t-1| over envs", "sign-flip rate",
                           "power above Nyquist/4"], rows)
