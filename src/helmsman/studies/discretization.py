"""Discretization: continuous policies (SAC, TD3) against DQN over a grid of K bins per dimension.

The seed argues that discretizing actions fails twice: the joint action count ``K^m`` explodes
with the action dimension ``m``, and a coarse grid (``K = 3``: hard left, centre, hard right)
drives the plant with bang-bang chatter. This study measures both.

1. The count: ``K^m`` for the MuJoCo suite's action dimensions at ``K = 3, 5, 11``, with the
   memory of the Q head alone (256 hidden units, float32) and whether ``helmsman train dqn-grid``
   accepts the grid (``--max-actions``, default 65,536) or refuses it.
2. Training: on Pendulum-v1 (1 action), Reacher-v5 (2 actions, so ``K^2`` joint actions),
   Hopper-v5 (3) and HalfCheetah-v5 (6: 729 joint actions at ``K = 3``), 3 seeds each: SAC, TD3,
   DQN-grid with ``K = 3`` and ``K = 11`` (where ``K^m`` is within the limit), and the
   factorized grid (``--factorized``: one head of ``K`` utilities per action dimension, ``K m``
   outputs, the joint value their mean, as in decoupled Q-networks) at ``K = 3`` and ``11``,
   trained for the same env steps with the same networks, batch and warm-up (small envs: one
   learning rate for all; locomotion: each algorithm's MuJoCo preset at 100k steps); the final
   deterministic evaluation return, and the smoothness of the evaluated actions: mean
   ``|a_t - a_{t-1}|`` on the ``[-1, 1]`` scale (bang-bang is 2), the sign-flip rate about the
   centre of the range, and the share of spectral power above a quarter of the Nyquist
   frequency. Action traces of one seeded evaluation episode are plotted side by side.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from helmsman.studies import _report, _suite
from helmsman.studies._report import figure, image, markdown_table, save_figure

NAME = "discretization"
# Action dimensions of the MuJoCo suite (Gymnasium v5) and the seed's 7-joint arm (Pusher).
SUITE = {"InvertedPendulum": 1, "Reacher": 2, "Hopper": 3, "HalfCheetah": 6, "Walker2d": 6,
         "Pusher": 7, "Ant": 8, "Humanoid": 17}
GRID_BINS = (3, 5, 11)
MAX_ACTIONS = 65_536
# (label, algorithm, overrides): the continuous policies, the joint grids, the factorized grids.
VARIANTS: list[tuple[str, str, dict[str, Any]]] = [
    ("SAC", "sac", {}),
    ("TD3", "td3", {}),
    ("DQN-grid K=3", "dqn-grid", {"bins": 3}),
    ("DQN-grid K=11", "dqn-grid", {"bins": 11}),
    ("DQN-factorized K=3", "dqn-grid", {"bins": 3, "factorized": True}),
    ("DQN-factorized K=11", "dqn-grid", {"bins": 11, "factorized": True}),
]
SMALL = ("Pendulum-v1", "Reacher-v5")
ENVS = (*SMALL, *_suite.LOCOMOTION)
CLAIM = ("Discretizing fails twice: the joint action count K^m explodes with the action "
         "dimension m (\"K^m actions\"), and a coarse grid drives the plant with bang-bang "
         "chatter.")


def settings(quick: bool) -> dict[str, Any]:
    """The budget every variant gets: same steps, warm-up, networks, batch and learning rates."""
    common = dict(progress=False, tensorboard=False, eval_episodes=10)
    if quick:
        return dict(common, steps=400, learning_starts=100, hidden=(16, 16), batch_size=32,
                    eval_every=200, eval_episodes=1, log_every=100, buffer_size=400,
                    checkpoint_every=400)
    return dict(common, steps=15_000, learning_starts=1_000, hidden=(256, 256), batch_size=256,
                eval_every=1_500, log_every=500, buffer_size=100_000, checkpoint_every=15_000)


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


LR_FIELDS = {"sac": ("actor_lr", "critic_lr", "alpha_lr"), "td3": ("actor_lr", "critic_lr"),
             "dqn-grid": ("lr",)}


def small_settings(quick: bool) -> dict[str, Any]:
    """The small envs' budget, one torch thread a run."""
    return dict(settings(quick), threads=1)


def env_settings(env_id: str, algo: str, quick: bool) -> dict[str, Any]:
    """A training's settings: the small envs' shared budget (learning rates of ``algo`` only), or
    the locomotion envs' 100k steps over each algorithm's MuJoCo preset."""
    if env_id in _suite.LOCOMOTION:
        return _suite.locomotion_settings(quick)
    # the Pendulum presets' rate for all three algorithms; it serves Reacher too
    return dict(small_settings(quick), **{k: 1e-3 for k in LR_FIELDS[algo]})


def joint_actions(env_id: str, bins: int | None, factorized: bool) -> int | None:
    """The Q head's outputs of a grid variant on ``env_id`` (None for a continuous policy)."""
    if bins is None:
        return None
    m = action_dim(env_id)
    return bins * m if factorized else bins**m


def action_dim(env_id: str) -> int:
    return SUITE.get(env_id.split("-v")[0], 1)


def tasks(envs: tuple[str, ...], seeds: list[int], quick: bool) -> list[_suite.Task]:
    """Every (seed, env, variant) training, seed-major; a joint grid over the dqn-grid limit is
    left out (the count table and the results table show its refusal)."""

    def make(env_id: str, s: int) -> list[_suite.Task]:
        out = []
        for label, algo, extra in VARIANTS:
            n = joint_actions(env_id, extra.get("bins"), extra.get("factorized", False))
            if n is not None and n > MAX_ACTIONS:
                continue
            base = env_settings(env_id, algo, quick)
            locomotion = env_id in _suite.LOCOMOTION
            if label == "SAC" and locomotion:
                out.append(_suite.base_sac(env_id, s, base, True, quick))
            else:
                out.append(_suite.Task(env_id, s, label, algo, base, extra,
                                       probe=_suite.trace_probe))
        return out

    return _suite.study_tasks(envs, seeds, make)


def run(out: Path, quick: bool = False, seed: int = 0, envs: tuple[str, ...] = (), jobs: int = 1,
        report_only: bool = False, hours: float | None = None, seeds: int | None = None) -> str:
    """Train every (seed, env, variant) not yet stored, write ``out/report.md`` with tables and
    plots from ``out/results.json``, return the main table."""
    study = _report.StudyRun(NAME, Path(out), quick, seed)
    envs = tuple(envs) or (SMALL if quick else ENVS)
    seed_list = list(range(seed, seed + (seeds or (1 if quick else _suite.SEEDS))))
    todo = tasks(envs, seed_list, quick)
    store = _suite.run_tasks(study.out, todo, jobs, _suite.deadline_of(hours), report_only)
    table = results_table(store, todo, envs)
    panels = [("eval/return", "return"), ("eval/action_jerk", "|a_t - a_t-1|"),
              ("eval/high_freq_power", "power share")]
    figures = [image(_suite.plot_curves(store, groups(todo, env_id), panels,
                                        study.out / f"curves-{env_id}.png",
                                        title=f"{env_id}: evaluation during training"),
                     f"{env_id} curves") for env_id in envs]
    trace_png = plot_traces(store, todo, envs, seed_list[0], study.out / "action-traces.png")
    small = small_settings(quick)
    sections = [
        ("The claim", CLAIM),
        ("The joint action count K^m", count_table()),
        ("Training at an equal budget", "Small envs: " f"{small['steps']:,} env steps per run, "
         f"networks {'x'.join(map(str, small['hidden']))}, batch {small['batch_size']}, "
         f"learning rate 1e-3, {small['learning_starts']:,} random steps. Locomotion envs: "
         f"{_suite.locomotion_settings(quick)['steps']:,} env steps over each algorithm's MuJoCo "
         "preset (256x256 networks, batch 256, 10k random steps). Smoothness from the final "
         "evaluation (mean over its episodes); mean [95% bootstrap interval] over seeds. "
         + _suite.progress(todo, store) + f"\n\n{table}\n\n" + "\n".join(figures)),
        ("The answer", _suite.answer_section(answer_parts(store, todo, envs), study.out, RULE)),
        ("Action traces", f"The first {_suite.TRACE_STEPS} steps of one deterministic "
         f"evaluation episode per policy, seed {seed_list[0]}.\n\n"
         f"{image(trace_png, 'action traces')}"),
    ]
    study.write("Study: discretized against continuous actions", sections, measured=__doc__ or "",
                command=_suite.command(NAME, study, envs, ENVS, seeds))
    return table


RETURN_MARGIN = 0.05
"""How far below SAC's return the grid's must be to count as a loss (a share of SAC's |return|):
one seed's evaluation noise is not a loss."""
RULE = ("How the verdicts are decided (means over the stored seeds): *K^m explodes* holds where "
        f"the K = {GRID_BINS[-1]} joint grid is over dqn-grid's {MAX_ACTIONS:,} actions (a count, "
        "no training); *a coarse grid chatters* where the K = 3 grid's mean |a_t - a_t-1| is at "
        "least twice SAC's; *the grid loses return* where the K = 3 grid's final return is below "
        f"SAC's by more than {RETURN_MARGIN:.0%} of its magnitude. TD3's figure is beside them: "
        "chatter is a property of the trained policy, not only of a discrete action space.")


def answer_parts(store: Any, todo: list[_suite.Task], envs: tuple[str, ...]) -> list[_suite.Part]:
    """Per env: the count, the K = 3 grid's chatter beside SAC's and TD3's, and its return."""
    parts = []
    for env_id in envs:
        m, mine = action_dim(env_id), groups(todo, env_id)
        big = GRID_BINS[-1] ** m
        parts.append(_suite.Part(
            env_id, "K^m explodes",
            f"m = {m}: 3^m = {3 ** m:,}, {GRID_BINS[-1]}^m = {big:,}"
            + (" (refused)" if big > MAX_ACTIONS else " (trains)"), big > MAX_ACTIONS))

        def of(label: str, key: str, mine: dict = mine) -> list[float]:
            return _suite.values(store, mine.get(label, []), key)

        jerk = {label: of(label, "eval/action_jerk") for label in ("DQN-grid K=3", "SAC", "TD3")}
        grid, sac = _suite.mean_of(jerk["DQN-grid K=3"]), _suite.mean_of(jerk["SAC"])
        parts.append(_suite.Part(
            env_id, "a coarse grid chatters",
            "mean |a_t - a_t-1| " + ", ".join(f"{_suite.ci_cell(v)} {k}" for k, v in jerk.items()),
            None if grid is None or sac is None else grid >= 2.0 * sac))
        ret = {label: of(label, "eval/return") for label in ("DQN-grid K=3", "SAC")}
        grid_r, sac_r = (_suite.mean_of(v) for v in ret.values())
        parts.append(_suite.Part(
            env_id, "the grid loses return",
            "final return " + ", ".join(f"{_suite.ci_cell(v)} {k}" for k, v in ret.items()),
            None if grid_r is None or sac_r is None
            else grid_r < sac_r - RETURN_MARGIN * abs(sac_r)))
    return parts


def groups(todo: list[_suite.Task], env_id: str) -> dict[str, list[_suite.Task]]:
    """The tasks of ``env_id`` by variant label (those it trains)."""
    found: dict[str, list[_suite.Task]] = {}
    for t in todo:
        if t.env == env_id:
            found.setdefault(t.label, []).append(t)
    return found


def results_table(store: Any, todo: list[_suite.Task], envs: tuple[str, ...]) -> str:
    """Per env and variant: the Q head's outputs, the final evaluation's return and smoothness
    (mean [interval] over seeds), the seeds stored, the mean wall time."""
    rows: list[list[Any]] = []
    for env_id in envs:
        mine = groups(todo, env_id)
        for label, _, extra in VARIANTS:
            n = joint_actions(env_id, extra.get("bins"), extra.get("factorized", False))
            count = "continuous" if n is None else f"{n:,}"
            sel = mine.get(label, [])
            if not sel:
                rows.append([env_id, label, count, "refused (over --max-actions)", "", "", "",
                             "", None])
                continue
            secs = _suite.values(store, sel, lambda r: r.get("seconds"))
            rows.append([
                env_id, label, count,
                *(_suite.ci_cell(_suite.values(store, sel, k)) for k in (
                    "eval/return", "eval/action_jerk", "eval/sign_flip_rate",
                    "eval/high_freq_power")),
                f"{sum(t.name in store for t in sel)} of {len(sel)}",
                round(float(np.mean(secs))) if secs else None,
            ])
    return markdown_table(
        ["env", "policy", "Q outputs", "final eval return", "mean |a_t - a_t-1|",
         "sign-flip rate", "power above Nyquist/4", "seeds", "wall s"], rows)


def plot_traces(store: Any, todo: list[_suite.Task], envs: tuple[str, ...], seed: int,
                path: Path) -> Path:
    """Action traces side by side: one row per env, one column per variant (seed ``seed``)."""
    fig, axes = figure(len(envs), len(VARIANTS), panel=(3.0, 2.0))
    for r, env_id in enumerate(envs):
        for c, (label, _, _) in enumerate(VARIANTS):
            ax = axes[r, c]
            task = next((t for t in todo if t.env == env_id and t.label == label
                         and t.seed == seed), None)
            result = store.get(task.name) if task else None
            actions = np.asarray((result or {}).get("probe", {}).get("trace", []), dtype=float)
            if actions.ndim == 2:
                for d in range(actions.shape[1]):
                    ax.plot(actions[:, d], lw=0.8)
            ax.set_title(f"{label}, {env_id}", fontsize=7)
            ax.set_xlabel("step")
            ax.grid(True, alpha=0.3)
    axes[0, 0].set_ylabel("action (env units)")
    return save_figure(fig, path)
