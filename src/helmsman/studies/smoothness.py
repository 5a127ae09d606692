"""Smoothness: what CAPS, colored noise, a Beta policy and a deployment filter do to chatter.

The discretization study found the continuous deterministic TD3 policy chattering bang-bang on
Pendulum. This study measures the tools helmsman offers against it, the same way every
evaluation does: the final deterministic evaluation's return, mean ``|a_t - a_{t-1}|`` on the
``[-1, 1]`` scale (``eval/action_jerk``), the sign-flip rate and the share of spectral power
above a quarter of Nyquist, each a mean over seeds.

For TD3, SAC and PPO on each env (each algorithm's own preset for the env, the same budget per
algorithm family): the plain recipe; with CAPS (``--caps``: temporal and spatial terms at their
default weights); with pink exploration noise (TD3, SAC: ``--noise pink``); with gSDE (SAC, PPO:
``--gsde``, a fresh noise matrix per episode for SAC, every 4 steps for PPO); with a Beta policy
(PPO: ``--dist beta``); and the plain policy deployed behind a first-order low-pass filter
(``lowpass:0.5``, evaluated without retraining). Beside them, where Stable-Baselines3 is installed,
SB3's SAC and PPO with ``use_sde=True`` (gSDE) and the plain recipe's settings (for PPO also
its observation and reward normalization, as ``VecNormalize``, its annealed learning rate, and
helmsman's gSDE draw every 4 steps and initial noise std, ``log_std_init = init_log_std - ln
sqrt(H)``; :data:`PEER_RECIPES`). SB3's SAC draws
its noise matrix at every env step (its rollout collection resets the noise at each call, once per
step at ``train_freq=1``), helmsman's once per episode: SB3's row is gSDE at another draw frequency
(``--gsde-sample-freq 1`` is SB3's; benchmarks/RESULTS.md measures it on HalfCheetah). The claim
tested: smoothness at no more than 5% loss of return (``return >= plain - 0.05 |plain|``).

Each training's result goes into ``OUT/results.json`` as it ends, and the report is written from
that file alone (``--report-only`` rewrites it without training). Rerunning the same command after
a cut reads the results stored, resumes each run the cut left short from the checkpoint of its last
evaluation (exactly, as ``helmsman train --resume`` does), and trains the rest.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, cast

import numpy as np

from helmsman.errors import HelmsmanError
from helmsman.studies._report import (
    code_version,
    command_line,
    cpu_model,
    figure,
    image,
    log,
    markdown_table,
    mean_std,
    row_walls,
    save_figure,
    train_run,
    write_report,
)
from helmsman.studies._store import ResultStore
from helmsman.training.caps import DEFAULT_SIGMA

NAME = "smoothness"
ENVS = ("Pendulum-v1", "Reacher-v5", "HalfCheetah-v5", "Hopper-v5")
SEEDS = 3
FILTER = "lowpass:0.5"
# Env steps per run: off-policy (TD3, SAC) and on-policy (PPO) budgets per env.
STEPS = {
    "Pendulum-v1": (15_000, 200_000),
    "Reacher-v5": (50_000, 500_000),
    "HalfCheetah-v5": (100_000, 1_000_000),
    "Hopper-v5": (100_000, 1_000_000),
}
METRICS = ("eval/return", "eval/action_jerk", "eval/sign_flip_rate", "eval/high_freq_power")
# Means over the evaluations of the second half of training: a policy can flip between bang-bang and
# smooth from one evaluation to the next (TD3 on Pendulum, benchmarks/RESULTS.md), which the final
# evaluation alone, over 3 seeds, samples like a coin.
LATE = {"late/return": "eval/return", "late/action_jerk": "eval/action_jerk"}
# With --hours, a training starts only where its estimated time left ends before the deadline; an
# SB3 peer (which cannot resume: it starts again after a cut) only where this many times that does.
PEER_MARGIN = 1.5


@dataclass(frozen=True)
class Variant:
    label: str
    algo: str
    overrides: dict[str, Any] = field(default_factory=dict)
    deploy_filter: str = ""
    """Evaluate the plain run of ``algo`` through this filter instead of training anew."""


VARIANTS = (
    Variant("TD3", "td3"),
    Variant("TD3 + CAPS", "td3", {"caps": True}),
    Variant("TD3 + pink noise", "td3", {"noise": "pink"}),
    Variant(f"TD3 + {FILTER}", "td3", deploy_filter=FILTER),
    Variant("SAC", "sac"),
    Variant("SAC + CAPS", "sac", {"caps": True}),
    Variant("SAC + pink noise", "sac", {"noise": "pink"}),
    Variant("SAC + gSDE", "sac", {"gsde": True}),
    Variant(f"SAC + {FILTER}", "sac", deploy_filter=FILTER),
    Variant("PPO", "ppo"),
    Variant("PPO + CAPS", "ppo", {"caps": True}),
    Variant("PPO + gSDE", "ppo", {"gsde": True}),
    Variant("PPO + Beta", "ppo", {"dist": "beta"}),
    Variant(f"PPO + {FILTER}", "ppo", deploy_filter=FILTER),
)
PEERS = (("SB3 SAC + gSDE", "sac"), ("SB3 PPO + gSDE", "ppo"))
# The version of each peer's settings; a stored peer result of another version is set aside and
# trained again (its result keeps the version as "peer_recipe"; none recorded is version 1). PPO 2:
# version 1 gave SB3's PPO only the plain recipe's optimizer and rollout settings, without the
# observation and reward normalization and the annealed learning rate that helmsman's MuJoCo
# preset trains with, and at SB3's own gSDE defaults (a fresh matrix per rollout, each noise std
# at exp(0), several times the plain policy's action std: benchmarks/RESULTS.md, "PPO's gSDE noise
# at initialization"), so the peer row measured another recipe. Version 2 gives it all of
# helmsman's.
PEER_RECIPES = {"sac": 1, "ppo": 2}
# CAPS's weights (lambda_T = lambda_S = w, relative to E||dQ/da|| for these Q-value actors, see
# helmsman.training.caps) per env, beside --caps's default (the "+ CAPS" rows, which a grid does not
# train
# twice). HalfCheetah's gait is a fast alternation, which SAC's earlier default weight (1) kept from
# being learnt at all on seed 0 (benchmarks/RESULTS.md): its grid looks below the default and keeps
# that weight, as Reacher's does. PPO's weights are absolute (its loss is a normalized advantage).
# Its earlier default, 1, collapsed it to one constant action on Pendulum (which PPO does not solve
# in this budget) and on HalfCheetah's seed 0: HalfCheetah's PPO grid looks below 1, and the other
# envs keep the runs at 1 beside the default's.
CAPS_GRIDS: dict[str, dict[str, tuple[float, ...]]] = {
    "Pendulum-v1": {"td3": (0.3, 1.0, 3.0, 10.0), "sac": (0.3, 1.0, 3.0, 10.0), "ppo": (1.0,)},
    "Reacher-v5": {"sac": (1.0,), "ppo": (1.0,)},
    "HalfCheetah-v5": {"sac": (0.1, 0.3, 1.0), "ppo": (0.1, 0.3, 1.0)},
}
Finals = dict[tuple[str, str], dict[int, dict[str, Any]]]
"""``{(env, row label): {seed: result}}``: what the report's tables read."""


def caps_variant(algo: str, weight: float) -> Variant:
    weights = {"caps_temporal": weight, "caps_spatial": weight}
    return Variant(f"{algo.upper()} + CAPS x{weight:g}", algo, weights)


def settings(algo: str, env: str, quick: bool) -> dict[str, Any]:
    """The budget of a run: the env's preset with this study's steps and evaluation cadence."""
    common = dict(progress=False, tensorboard=False)
    on_policy = algo == "ppo"
    if quick:
        small = (
            dict(steps=512, n_steps=64, num_envs=2, batch_size=64)
            if on_policy
            else dict(steps=400, learning_starts=100, batch_size=32, buffer_size=400)
        )
        return dict(common, hidden=(16, 16), eval_every=small["steps"], eval_episodes=1,
                    log_every=100, checkpoint_every=small["steps"], **small)
    steps = STEPS.get(env, (100_000, 1_000_000))[on_policy]
    # a checkpoint at every evaluation: a study cut mid-run resumes the run from there (train_run)
    every = max(steps // 10, 1)
    return dict(common, steps=steps, eval_every=every, eval_episodes=10, checkpoint_every=every)


def evaluate_filtered(run_dir: Path, deploy_filter: str, episodes: int, seed: int) -> dict:
    """The final policy of ``run_dir`` evaluated behind ``deploy_filter``, as ``eval/*`` metrics."""
    import helmsman
    from helmsman.training.envs import EnvRef
    from helmsman.training.evaluation import evaluate_policy
    from helmsman.training.metrics import eval_metrics
    from helmsman.training.runs import EVAL_SEED_OFFSET

    run = helmsman.load(run_dir, "last")
    ref = EnvRef.of(json.loads((run_dir / "config.json").read_text())["config"])
    env = EnvRef(ref.id, ref.kwargs, ref.factory, ref.spec, deploy_filter).make()
    try:
        return eval_metrics(evaluate_policy(run.policy, env, episodes, seed + EVAL_SEED_OFFSET))
    finally:
        env.close()


# -- the Stable-Baselines3 peers ------------------------------------------------------------------
def sb3_peer(
    algo: str, env_id: str, seed: int, base: dict[str, Any], quick: bool
) -> dict[str, float] | None:
    """SB3's ``algo`` with ``use_sde=True`` and helmsman's plain settings; its final evaluation as
    ``eval/*`` metrics, or None where SB3 is not installed."""
    if not sb3_installed():
        return None
    import torch

    from helmsman.algos import get
    from helmsman.training.envs import EnvRef
    from helmsman.training.evaluation import evaluate_policy
    from helmsman.training.metrics import eval_metrics
    from helmsman.training.runs import EVAL_SEED_OFFSET

    cfg = get(algo).make_config(env_id, seed=seed, **base)
    torch.set_num_threads(1)
    model, normalize = (sb3_sac if algo == "sac" else sb3_ppo)(cfg, env_id, seed)
    model.learn(total_timesteps=cfg.steps)
    if normalize is not None:
        normalize.training = False  # evaluation reads the statistics; it does not move them
    episodes = 1 if quick else 10
    policy = SB3Policy(model, normalize)
    return eval_metrics(
        evaluate_policy(policy, EnvRef(env_id).make(), episodes, seed + EVAL_SEED_OFFSET)
    )


def sb3_sac(cfg: Any, env_id: str, seed: int) -> tuple[Any, None]:
    """SB3's SAC with gSDE at ``cfg``'s plain settings (no observation normalization)."""
    from stable_baselines3 import SAC

    from helmsman.training.envs import EnvRef

    model = SAC(
        "MlpPolicy",
        EnvRef(env_id).make(),
        learning_rate=cfg.actor_lr,
        buffer_size=cfg.buffer_size,
        batch_size=cfg.batch_size,
        learning_starts=cfg.learning_starts,
        gamma=cfg.gamma,
        tau=cfg.tau,
        use_sde=True,
        seed=seed,
        policy_kwargs=dict(net_arch=list(cfg.hidden)),
        device="cpu",
        verbose=0,
    )
    return model, None


def sb3_ppo(cfg: Any, env_id: str, seed: int) -> tuple[Any, Any]:
    """SB3's PPO with gSDE at all of helmsman's PPO recipe (:data:`PEER_RECIPES` version 2): its
    vector envs, ``VecNormalize`` as ``--norm-obs`` / ``--norm-reward``, the annealed learning
    rate, gSDE's draw frequency and initial noise std. Returns the model and its normalizer."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from helmsman.training.envs import EnvRef

    env: Any = DummyVecEnv([EnvRef(env_id).make for _ in range(cfg.num_envs)])
    if cfg.norm_obs or cfg.norm_reward:
        env = VecNormalize(env, norm_obs=cfg.norm_obs, norm_reward=cfg.norm_reward, gamma=cfg.gamma)
    normalize = env if isinstance(env, VecNormalize) else None
    # SB3's progress runs 1 -> 0
    lr = (lambda remaining: cfg.lr * remaining) if cfg.anneal_lr else cfg.lr
    # helmsman's gSDE starts each of the H x A noise stds at exp(init_log_std) / sqrt(H)
    log_std_init = cfg.init_log_std - 0.5 * np.log(cfg.hidden[-1])
    model = PPO(
        "MlpPolicy",
        env,
        learning_rate=lr,
        n_steps=cfg.n_steps,
        batch_size=cfg.batch_size,
        gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clip_coef,
        n_epochs=cfg.n_epochs,
        ent_coef=cfg.ent_coef,
        vf_coef=cfg.vf_coef,
        max_grad_norm=cfg.max_grad_norm,
        normalize_advantage=cfg.norm_adv,
        target_kl=cfg.target_kl,
        use_sde=True,
        sde_sample_freq=cfg.gsde_sample_freq,
        seed=seed,
        device="cpu",
        verbose=0,
        policy_kwargs=dict(net_arch=list(cfg.hidden), log_std_init=float(log_std_init)),
    )
    return model, normalize


class SB3Policy:
    """An SB3 model as helmsman's evaluation calls a policy, observations normalized by the
    statistics it trained with (``normalize``, a frozen ``VecNormalize``, or None)."""

    def __init__(self, model: Any, normalize: Any | None) -> None:
        self.model, self.normalize = model, normalize

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        seen = obs if self.normalize is None else self.normalize.normalize_obs(obs)
        return self.model.predict(seen, deterministic=deterministic)[0]


def sb3_installed() -> bool:
    """Whether Stable-Baselines3, which the peer rows train, can be imported here."""
    import importlib.util

    return importlib.util.find_spec("stable_baselines3") is not None


# -- the plan -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    """One training of the study: a helmsman variant, or an SB3 peer where ``peer`` is set."""

    env: str
    seed: int
    label: str
    algo: str
    overrides: dict[str, Any] = field(default_factory=dict)
    peer: bool = False

    @property
    def caps_weights(self) -> list[float] | None:
        """The CAPS weights ``[lambda_T, lambda_S]`` this training runs with, resolved through the
        algorithm's config (so a ``--caps`` default that moves changes them); None for a peer."""
        from helmsman.algos import get

        cfg: Any = None if self.peer else get(self.algo).config(**self.overrides)  # a CAPS config
        return None if cfg is None else list(cfg.caps_weights())

    def same_training(self, other: Task) -> bool:
        """Whether ``other`` trains what this does: env, seed, algorithm, the non-CAPS overrides and
        the effective CAPS weights ('SAC + CAPS' at a default of 0.3 is 'SAC + CAPS x0.3')."""
        rest = [
            {k: v for k, v in t.overrides.items() if not k.startswith("caps")}
            for t in (self, other)
        ]
        same = (self.env, self.seed, self.algo, self.peer) == (
            other.env,
            other.seed,
            other.algo,
            other.peer,
        )
        return same and rest[0] == rest[1] and self.caps_weights == other.caps_weights

    @property
    def name(self) -> str:
        return f"{slug(self.label)}-{self.env}-s{self.seed}"


def plan(envs: tuple[str, ...], seeds: list[int]) -> list[Task]:
    """Every training of the study, env by env and seed by seed (filtered variants train
    nothing)."""
    from helmsman.algos import get

    tasks = []
    for env_id in envs:
        for s in seeds:
            tasks += [
                Task(env_id, s, v.label, v.algo, v.overrides)
                for v in VARIANTS
                if not v.deploy_filter
            ]
            tasks += [Task(env_id, s, label, algo, peer=True) for label, algo in PEERS]
    grid = [
        t
        for t in grid_tasks(envs, seeds)
        if t.caps_weights != [cast(Any, get(t.algo).config).caps_default] * 2
    ]
    return tasks + grid


def grid_tasks(envs: tuple[str, ...], seeds: list[int]) -> list[Task]:
    """Every weight of :data:`CAPS_GRIDS` as a task, the ``--caps`` default's too (which
    :func:`plan` leaves to the '+ CAPS' row)."""
    return [
        Task(env_id, s, v.label, v.algo, v.overrides)
        for env_id in envs
        for s in seeds
        for algo, weights in CAPS_GRIDS.get(env_id, {}).items()
        for v in (caps_variant(algo, w) for w in weights)
    ]


def filtered_tasks(env_id: str, seed: int) -> list[tuple[Task, str]]:
    """Each deployment-filter row of ``env_id`` and ``seed``: its result's name (a Task that trains
    nothing) and the plain run whose policy it evaluates."""
    return [
        (Task(env_id, seed, v.label, v.algo), Task(env_id, seed, v.algo.upper(), v.algo).name)
        for v in VARIANTS
        if v.deploy_filter
    ]


def filters_of(task: Task) -> list[Task]:
    """The deployment-filter rows that evaluate ``task``'s policy (none unless it is a plain
    run)."""
    return [f for f, plain in filtered_tasks(task.env, task.seed) if plain == task.name]


# -- one training ---------------------------------------------------------------------------------
def perform(
    out: Path, task: Task, quick: bool, deadline: float | None = None
) -> dict[str, Any] | None:
    """Train ``task`` (its run folder in ``out/runs``) and return its result: the final ``eval/*``
    metrics, the second-half means and what it came from; None for a peer whose library is not
    installed, and for a run stopped at ``deadline``, a ``time.time()`` (it checkpointed, and the
    next call resumes it). A module-level function that stores nothing, so that :func:`run` can
    hand it to worker processes and keep the results file its own (:func:`store_result`)."""
    base, t0 = settings(task.algo, task.env, quick), time.perf_counter()
    if task.peer:
        final: dict[str, Any] | None = sb3_peer(task.algo, task.env, task.seed, base, quick)
        if final is None:
            return None
        seconds = time.perf_counter() - t0
    else:
        o = train_run(out, task.algo, slug(task.label), task.env, task.seed, dict(base, threads=1),
                      resume_cut=True, deadline=deadline, **task.overrides)
        if o.cut:
            return None
        final = {k: o.last(k) for k in METRICS} if o.error is None else {k: None for k in METRICS}
        if o.error is not None:
            final["error"] = o.error
        else:
            late = late_metrics(out / "runs" / task.name, base["steps"], final["eval/return"])
            final.update(late or {})
        seconds = o.seconds  # a resumed run's: its sessions' together
    final["code"] = code_version()  # a table that mixes code versions mixes draws, not only seeds
    final["cpu"] = cpu_model()  # so does one that mixes CPUs (and their timings differ)
    final["seconds"] = round(seconds, 1)  # what time_left_line estimates from
    if task.peer:
        final["peer_recipe"] = PEER_RECIPES[task.algo]  # how it was set up (see old_peers_aside)
    else:
        final["caps_weights"] = task.caps_weights  # what the name meant then (see rehome)
    return final


def store_result(store: ResultStore, task: Task, result: dict[str, Any]) -> None:
    """Store ``task``'s new result; a plain run's drops the filter rows that measured the policy
    it replaces (they are evaluated again from its final checkpoint)."""
    for f in filters_of(task):
        store.pop(f.name)
    store.put(task.name, result)


def finished(run_dir: Path, steps: int) -> dict[str, float | None] | None:
    """The final ``eval/*`` metrics of a run that reached ``steps``, else None (a study cut short
    resumes by rerunning its command: finished runs are read, cut ones resumed, the others
    trained)."""
    from helmsman.training.metrics import read_metrics

    try:
        metrics = read_metrics(run_dir)
    except OSError:
        return None
    evals = metrics.get("eval/return", [])
    if not evals or evals[-1][0] < steps:
        return None
    return {k: metrics[k][-1][1] if metrics.get(k) else None for k in METRICS}


def late_metrics(run_dir: Path, steps: int, final_return: float | None) -> dict[str, float] | None:
    """:data:`LATE`: each metric's mean over the evaluations after ``steps / 2`` of the run in
    ``run_dir``, if it reached ``steps`` and its final return is ``final_return`` (the result's
    own run, not a stale folder), else None."""
    from helmsman.training.metrics import read_metrics

    try:
        metrics = read_metrics(run_dir)
    except OSError:
        return None
    out = {}
    for name, key in LATE.items():
        evals = metrics.get(key, [])
        if not evals or evals[-1][0] < steps:
            return None
        out[name] = float(np.mean([v for step, v in evals if step > steps / 2]))
    return out if metrics["eval/return"][-1][1] == final_return else None


# -- the stored results ---------------------------------------------------------------------------
def final_checkpoint(out: Path, name: str, steps: int) -> bool:
    """Whether the run ``name`` has its final checkpoint: a ``last.pt`` and its evaluation at
    ``steps`` (a run still training, or cut, has an earlier one)."""
    from helmsman.training.runs import RunDir

    run_dir = out / "runs" / name
    return RunDir(run_dir).last.exists() and finished(run_dir, steps) is not None


def awaits_checkpoint(store: ResultStore, task: Task, quick: bool = False) -> bool:
    """Whether ``task``'s run is to be trained again although its result is stored: a filter row
    has yet to evaluate its policy and its checkpoint is gone (a results file carried without
    its runs)."""
    steps = settings(task.algo, task.env, quick)["steps"]
    return any(f.name not in store for f in filters_of(task)) and not final_checkpoint(
        store.out, task.name, steps
    )


def rehome(
    store: ResultStore, tasks: list[Task], envs: tuple[str, ...], seeds: list[int]
) -> list[str]:
    """After a ``--caps`` default moved: move each stored result (and its run folder) whose recorded
    CAPS weights are no longer what its task trains to the task of ``tasks`` that trains them
    (where that has none stored), else aside into the file's ``superseded`` section, so that it is
    trained anew and nothing measured is lost; then give a grid weight that became the default
    (and so left the plan) to the '+ CAPS' row. Returns a line per move."""
    moves = []

    def home_of(was: Task) -> Task | None:
        return next((t for t in tasks if t.same_training(was) and t.name not in store), None)

    for task in tasks:
        weights = (store.get(task.name) or {}).get("caps_weights")
        if weights is not None and weights != task.caps_weights:
            was = Task(task.env, task.seed, task.label, task.algo,
                       {"caps_temporal": weights[0], "caps_spatial": weights[1]})
            moves.append(move_result(store, task, home_of(was), weights))
    names = {t.name for t in tasks}
    for task in grid_tasks(envs, seeds):
        if task.name not in names and task.name in store:
            home = home_of(task)
            if home is not None:
                moves.append(move_result(store, task, home, cast(list[float], task.caps_weights)))
    return moves


def move_result(store: ResultStore, task: Task, home: Task | None, weights: list[float]) -> str:
    """Move ``task``'s result, trained at CAPS ``weights``, and its run folder to ``home``, or
    aside where ``home`` is None (the run folder too: the task trains anew in a fresh one)."""
    runs = store.out / "runs"
    if home is None:
        aside = f"{task.name}-caps{weights[0]:g}-{weights[1]:g}"
        store.set_aside(task.name, aside)
        new_dir, line = (
            runs / "superseded" / aside,
            (
                f"{task.name} was trained at CAPS weights {weights}, now {task.caps_weights}: "
                f"set aside as superseded/{aside} in {store.path}"
            ),
        )
    else:
        store.put(home.name, dict(store.get(task.name) or {}, caps_weights=weights))
        store.pop(task.name)
        new_dir, line = (
            runs / home.name,
            (f"{task.name} was trained at CAPS weights {weights}: now {home.name}"),
        )
    if (runs / task.name).exists() and not new_dir.exists():
        new_dir.parent.mkdir(parents=True, exist_ok=True)
        (runs / task.name).replace(new_dir)
    return line


def old_peers_aside(store: ResultStore, tasks: list[Task]) -> list[str]:
    """Move each stored peer result of another :data:`PEER_RECIPES` version than its algorithm's
    aside into the file's ``superseded`` section (kept, not deleted), so that the peer trains again
    at the current settings. Returns a line per move."""
    moves = []
    for task in tasks:
        result = store.get(task.name)
        if not task.peer or result is None:
            continue
        was = result.get("peer_recipe", 1)
        if was != PEER_RECIPES[task.algo]:
            store.set_aside(task.name, f"{task.name}-recipe{was}")
            now, aside = PEER_RECIPES[task.algo], f"{task.name}-recipe{was}"
            moves.append(
                f"{task.name} was trained at peer recipe {was}, now {now}: set aside as "
                f"superseded/{aside}"
            )
    return moves


def stored(store: ResultStore, task: Task, quick: bool) -> dict[str, Any] | None:
    """The result of a training an earlier (cut) session of the study completed, else None."""
    result = store.get(task.name)
    if result is not None:
        return result
    if not task.peer:  # a run folder from before results were stored
        steps = settings(task.algo, task.env, quick)["steps"]
        return finished(store.out / "runs" / task.name, steps)
    return None


def read_stored(
    store: ResultStore, tasks: list[Task], envs: tuple[str, ...], seeds: list[int], quick: bool
) -> list[dict[str, Any] | None]:
    """Each task's stored result, after settling the results that changed meaning
    (:func:`rehome`, :func:`old_peers_aside`); a result stored before :data:`LATE` gets its
    second-half means from its run folder, where kept."""
    for line in rehome(store, tasks, envs, seeds) + old_peers_aside(store, tasks):
        log(f"{NAME}: {line}")
    results = [stored(store, t, quick) for t in tasks]
    for t, r in zip(tasks, results, strict=True):
        if r is not None and not t.peer and "late/action_jerk" not in r and "error" not in r:
            steps = settings(t.algo, t.env, quick)["steps"]
            late = late_metrics(store.out / "runs" / t.name, steps, r["eval/return"])
            if late is not None:
                r.update(late)
                store.put(t.name, r)
    return results


# -- how long the rest takes ----------------------------------------------------------------------
def run_seconds(out: Path, task: Task, result: dict | None) -> float | None:
    """How long ``task``'s stored training took: as its result recorded it, else (a result from
    before results kept it) the span of its run folder's ``metrics.csv``; None where neither
    says."""
    if result is None:
        return None
    if result.get("seconds") is not None:
        return float(result["seconds"])
    walls = row_walls(out / "runs" / task.name)
    return walls[-1] - walls[0] if walls else None


def done_share(out: Path, task: Task, quick: bool) -> float:
    """The share of its steps that ``task``'s run folder has evaluated, where a cut left one (the
    study checkpoints at every evaluation, so it resumes from there); 0 for a peer, or no
    folder."""
    from helmsman.training.metrics import read_metrics

    if task.peer:
        return 0.0
    try:
        evals = read_metrics(out / "runs" / task.name).get("eval/return", [])
    except OSError:
        return 0.0
    return min(evals[-1][0] / settings(task.algo, task.env, quick)["steps"], 1.0) if evals else 0.0


def estimate_keys(t: Task) -> tuple[tuple, ...]:
    """What :func:`estimates` goes by for ``t``, the most alike first."""
    steps = settings(t.algo, t.env, False)["steps"]
    own = ((t.env, t.label), (t.env, t.algo, t.peer), (t.label, t.peer, steps),
           (t.algo, t.peer, steps))
    return own + ((t.env, t.algo, False), (t.algo, False, steps)) if t.peer else own


def estimates(store: ResultStore, tasks: list[Task], results: list) -> list[float | None]:
    """How long each of ``tasks`` is expected to train, in seconds: the median time of the stored
    trainings of its env and recipe (its other seeds), else of its env and algorithm, else of its
    recipe and then its algorithm on envs with the same step budget (another simulator's step costs
    differently); an SB3 peer with none of those takes helmsman's same algorithm on the same env,
    else at the same budget (SB3's updates are slower than helmsman's: benchmarks/RESULTS.md,
    "Speed"). The stored runs of the study's other envs count too (a study of one env goes by
    another's at the same budget). None where nothing stored is alike. Times measured under another
    load, or on another CPU, differ."""
    times: dict[tuple, list[float]] = {}
    others = plan(
        tuple(e for e in ENVS if e not in {t.env for t in tasks}), sorted({t.seed for t in tasks})
    )
    pairs = [*zip(tasks, results, strict=True), *((o, stored(store, o, False)) for o in others)]
    for t, r in pairs:
        seconds = run_seconds(store.out, t, r)
        if seconds is not None and seconds > 0:
            for key in estimate_keys(t)[:4]:
                times.setdefault(key, []).append(seconds)
    return [
        next((float(np.median(times[k])) for k in estimate_keys(t) if k in times), None)
        for t in tasks
    ]


def pace(guesses: list[float | None], took: dict[int, float]) -> float:
    """How much faster or slower than :func:`estimates` said this machine trains: the median of
    ``took[i] / guesses[i]`` over the helmsman trainings that ran here from their start (``took``:
    their seconds, by task index), 1 where none has. The stored times come from other machines,
    loads and code versions (which can differ severalfold, benchmarks/RESULTS.md), which would keep
    ``--hours`` from starting trainings that fit, or start ones that do not."""
    ratios = [took[i] / guess for i in took if (guess := guesses[i])]
    return float(np.median(ratios)) if ratios else 1.0


def time_left_line(store: ResultStore, tasks: list[Task], results: list, jobs: int,
                   pending: list[int] | None = None) -> str:
    """An estimate of the training still to run (``pending``: the indices of ``tasks`` to train,
    by default those without a result) at ``jobs`` trainings at a time, from :func:`estimates`
    (hence "about")."""
    pending = [i for i, r in enumerate(results) if r is None] if pending is None else pending
    guesses = estimates(store, tasks, results)
    known = [guess for i in pending if (guess := guesses[i]) is not None]
    unknown = len(pending) - len(known)
    text = f"Training left: {len(pending)} training{'s' * (len(pending) != 1)}"
    if known:
        some = f", for {len(known)} of them" if unknown else ""
        text += (
            f", about {sum(known) / jobs / 3600:.1f} h at {jobs} job{'s' * (jobs != 1)} "
            "(from the times of the stored runs of the same env and recipe, else algorithm, "
            f"else of another env at the same budget{some})"
        )
    if unknown:
        text += f"; {unknown} with no stored run of their algorithm at their budget to go by"
    return text + "."


# -- training the queue ---------------------------------------------------------------------------
def follow_parent(parent: int) -> None:
    """A worker process's initializer: exit once the study's process ``parent`` is gone (killed,
    say), so that no orphaned worker trains on, into a run folder a rerun of the study would use.
    It watches the sentinel that multiprocessing gives a child of its parent (a pipe on POSIX, a
    process handle on Windows, where a dead parent's id stays the child's ``getppid``) and, for a
    pipe a forked sibling could hold open, the parent's id as well."""
    import multiprocessing
    import threading

    process = multiprocessing.parent_process()

    def watch() -> None:
        while os.getppid() == parent:
            if process is None:
                time.sleep(1.0)
                continue
            process.join(1.0)  # returns at once when the parent's sentinel closes
            if not process.is_alive():
                break
        os._exit(1)

    threading.Thread(target=watch, name="follow-parent", daemon=True).start()


class Queue:
    """The trainings of one call of :func:`run` still to start, taken in order where they fit
    before the deadline (``--hours``), their results stored as they come back."""

    def __init__(self, store: ResultStore, tasks: list[Task], results: list, quick: bool,
                 deadline: float | None) -> None:
        self.store, self.tasks, self.results, self.quick = store, tasks, results, quick
        self.deadline = deadline
        # new results first; plain runs trained again only for a filter row's checkpoint go last
        self.pending = sorted(
            (
                i
                for i, r in enumerate(results)
                if r is None or awaits_checkpoint(store, tasks[i], quick)
            ),
            key=lambda i: results[i] is not None,
        )
        self.guesses: list[float | None] = []
        self.took: dict[int, float] = {}  # the seconds of the trainings this call ran from step 0
        self.fresh: set[int] = set()  # the trainings this call started from step 0

    def fits(self, i: int, left: float) -> bool:
        """Whether training ``i`` is expected to end within ``left`` seconds."""
        t, guess, speed = self.tasks[i], self.guesses[i], pace(self.guesses, self.took)
        if guess is None:
            return not t.peer
        if t.peer:  # SB3's pace is not helmsman's, and a peer cannot stop at the deadline
            return PEER_MARGIN * guess * max(speed, 1.0) <= left
        return guess * speed * (1.0 - done_share(self.store.out, t, self.quick)) <= left

    def take(self) -> int | None:
        """The next task of the queue that may start now (see ``hours``), taken off it."""
        now = time.time()
        if self.deadline is not None and now >= self.deadline:
            return None
        left = None if self.deadline is None else self.deadline - now
        i = next((i for i in self.pending if left is None or self.fits(i, left)), None)
        if i is not None:
            self.pending.remove(i)
            t = self.tasks[i]
            if not t.peer and done_share(self.store.out, t, self.quick) == 0.0:
                self.fresh.add(i)
            log(f"{NAME}: {t.label} on {t.env}, seed {t.seed}")
        return i

    def record(self, i: int, new: dict | None) -> None:
        """Store what training ``i`` returned (a cut one keeps what it had: a stored result whose
        checkpoint it was retraining), and update this machine's pace."""
        t = self.tasks[i]
        if new is not None:
            self.results[i] = new
            store_result(self.store, t, new)
            if i in self.fresh and new.get("seconds") and self.guesses[i]:
                was = pace(self.guesses, self.took)
                self.took[i] = float(new["seconds"])
                if self.deadline is not None and (now := pace(self.guesses, self.took)) != was:
                    n = len(self.took)
                    log(
                        f"{NAME}: this machine trains in {now:.2f}x the stored runs' times (the "
                        f"median over the {n} training{'s' * (n != 1)} this call ran); "
                        "--hours scales the estimates by that"
                    )
        why = (
            "skipped: Stable-Baselines3 is not installed"
            if t.peer
            else "stopped at the deadline, to resume"
        )
        log(f"{NAME}: {t.label} on {t.env}, seed {t.seed} " + ("done" if new is not None else why))

    def train(self, jobs: int) -> None:
        """Train the queue, ``jobs`` at a time in worker processes (in this one for 1)."""
        if self.pending:
            line = time_left_line(self.store, self.tasks, self.results, jobs, self.pending)
            log(f"{NAME}: {line}")
        self.guesses = estimates(self.store, self.tasks, self.results)
        out, quick, deadline = self.store.out, self.quick, self.deadline
        if jobs <= 1:
            while (i := self.take()) is not None:
                self.record(i, perform(out, self.tasks[i], quick, deadline))
        elif self.pending:
            import multiprocessing
            from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

            with ProcessPoolExecutor(
                jobs,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=follow_parent,
                initargs=(os.getpid(),),
            ) as pool:
                running: dict = {}
                while True:
                    while len(running) < jobs and (i := self.take()) is not None:
                        running[pool.submit(perform, out, self.tasks[i], quick, deadline)] = i
                    if not running:
                        break
                    done, _ = wait(running, return_when=FIRST_COMPLETED)
                    for future in done:
                        self.record(running.pop(future), future.result())
        if self.pending:
            n = len(self.pending)
            log(
                f"{NAME}: --hours left {n} training{'s' * (n != 1)} unstarted (the same command "
                "trains them)"
            )


# -- the study ------------------------------------------------------------------------------------
def run(out: Path, quick: bool = False, seed: int = 0, envs: tuple[str, ...] = (), jobs: int = 1,
        report_only: bool = False, hours: float | None = None) -> str:
    """Train every variant on every env and seed (``jobs`` trainings at a time, one torch thread
    each), store each result in ``out/results.json``, write ``out/report.md`` from it, return the
    main table. With ``report_only``, train nothing: the report of the results stored so far (a
    long study's progress). With ``hours``, stop by then: a training starts only where its estimate
    (:func:`estimates`, less the share a cut run has done; one with none to go by starts, as it can
    resume) ends before the deadline, an SB3 peer only where :data:`PEER_MARGIN` times it does (it
    cannot resume, and has no estimate of its own until one ran); the trainings still in flight at
    the deadline checkpoint and stop (rerunning resumes them)."""
    t0 = time.perf_counter()
    if hours is not None and not hours > 0:
        raise HelmsmanError(f"--hours must be more than 0, got {hours}.")
    deadline = None if hours is None else time.time() + hours * 3600
    out, envs = Path(out), tuple(envs) or (("Pendulum-v1",) if quick else ENVS)
    seeds = [seed] if quick else [seed + i for i in range(SEEDS)]
    store = ResultStore(out)
    if store.migrated:
        log(
            f"{NAME}: moved {len(store.migrated)} result files of {out / 'results'} into "
            f"{store.path}"
        )
    tasks = plan(envs, seeds)
    results = read_stored(store, tasks, envs, seeds, quick)
    if not report_only:
        Queue(store, tasks, results, quick, deadline).train(max(jobs, 1))
    finals = collect_finals(store, tasks, results, envs, seeds, quick)
    table = "\n\n".join(
        [
            results_table(finals, envs),
            versions_line(finals, envs),
            progress_line(tasks, results, envs),
        ]
    )
    # what this machine can still train: a peer without SB3 here is named by progress_line instead
    pending = [
        i for i, r in enumerate(results) if r is None and (not tasks[i].peer or sb3_installed())
    ]
    if pending:
        table += " " + time_left_line(store, tasks, results, max(jobs, 1), pending)
    sections = report_sections(table, finals, caps_grid(tasks, results), envs, seeds, out)
    command = command_line(NAME, out, quick, seed) + "".join(
        f" --envs {e}" for e in envs if envs != ENVS
    )
    write_report(out, "Study: smooth control", sections, measured=__doc__ or "", command=command,
                 seconds=time.perf_counter() - t0)
    return table


def collect_finals(store: ResultStore, tasks: list[Task], results: list, envs: tuple[str, ...],
                   seeds: list[int], quick: bool) -> Finals:
    """The results of every row of the main table by env and seed: the trainings' and the
    filter rows', which are evaluated here (and stored) where their plain run has its final
    checkpoint and no filter result is stored yet."""
    finals: Finals = {}
    by_key = {(t.env, t.seed, t.label): r for t, r in zip(tasks, results, strict=True)}
    for env_id in envs:
        for s in seeds:
            filtered = {f.label: (f, plain) for f, plain in filtered_tasks(env_id, s)}
            for v in VARIANTS + tuple(Variant(label, algo) for label, algo in PEERS):
                if v.deploy_filter:
                    found = filter_result(store, *filtered[v.label], v, quick)
                else:
                    found = by_key[(env_id, s, v.label)]
                if found is not None:
                    finals.setdefault((env_id, v.label), {})[s] = found
    return finals


def filter_result(
    store: ResultStore, task: Task, plain: str, variant: Variant, quick: bool
) -> dict[str, Any] | None:
    """The stored result of the filter row ``task``, evaluated now from the final checkpoint of
    its ``plain`` run where none is stored; None where neither is there."""
    steps = settings(variant.algo, task.env, quick)["steps"]
    if task.name not in store and final_checkpoint(store.out, plain, steps):
        metrics = evaluate_filtered(
            store.out / "runs" / plain, variant.deploy_filter, 1 if quick else 10, task.seed
        )
        store.put(task.name, dict(metrics, code=code_version(), cpu=cpu_model()))
    return store.get(task.name)


def caps_grid(tasks: list[Task], results: list) -> dict[tuple[str, str, float], dict[int, dict]]:
    """The stored results of the CAPS grid's trainings: ``{(env, algo, w): {seed: result}}``."""
    grid: dict[tuple[str, str, float], dict[int, dict]] = {}
    for t, r in zip(tasks, results, strict=True):
        if "CAPS x" in t.label and r is not None:
            grid.setdefault((t.env, t.algo, t.overrides["caps_temporal"]), {})[t.seed] = r
    return grid


def report_sections(
    table: str, finals: Finals, grid: dict, envs: tuple[str, ...], seeds: list[int], out: Path
) -> list[tuple[str, str]]:
    """The report's sections: the main table and its scatter plot, then the CAPS grid's table."""
    scatter = plot_tradeoff(finals, envs, out / "return-vs-jerk.png")
    sections = [
        (
            "Return against smoothness",
            f"Seeds {seeds}; final deterministic evaluation, mean +- std "
            "over seeds. 'vs plain' is the change of the seed-mean return against the same "
            "algorithm's plain recipe on the same seeds (a row with fewer seeds is compared with "
            "plain's runs of those seeds), as a share of the plain return's magnitude, +- the "
            "standard error of that difference of seed means; 'smoother at <= 5% loss' needs a "
            "lower "
            "mean jerk and a return no more than 5% below plain, on those seeds. The last three "
            "columns do the same with each run's mean over the evaluations of its second half of "
            "training (where a run folder kept them): a policy can flip between bang-bang and "
            "smooth "
            "from one evaluation to the "
            f"next.\n\n{table}\n\n{image(scatter, 'return against jerk')}",
        ),
    ]
    if grid:
        sections.append(
            (
                "CAPS weights",
                "lambda_T = lambda_S = w relative to E||dQ/da|| "
                f"(helmsman.training.caps), sigma {DEFAULT_SIGMA:g}; w = 0 is the plain "
                "recipe and "
                "the algorithm's `--caps` default is the table's '+ CAPS' row. 'best' is "
                "the weight with the lowest second-half jerk among those whose "
                "second-half return is within 5% of plain's on the same seeds (every seed "
                "with its second-half means).\n\n" + caps_grid_table(finals, grid),
            )
        )
    return sections


# -- the tables -----------------------------------------------------------------------------------
def within_band(ret: float, plain: float) -> bool:
    """The claim under test: a return no more than 5% (of its magnitude) below the plain
    recipe's."""
    return ret >= plain - 0.05 * abs(plain)


class Comparison(NamedTuple):
    """A row's runs against the plain recipe's runs of the same seeds."""

    change: float
    """The seed-mean return's change, percent of plain's magnitude."""
    jerk: float
    """The row's mean jerk on those seeds."""
    smoother: bool
    """Lower jerk, return within the 5% band: the claim under test."""
    in_band: bool
    seeds: int
    """Seeds compared: those where both have both values."""
    se: float | None
    """Standard error of ``change`` (the two seed means' difference, Welch), None below 2 seeds."""


def against_plain(
    runs: dict[int, dict], plain: dict[int, dict], ret_key: str, jerk_key: str
) -> Comparison | None:
    """``runs`` (by seed) against ``plain``'s runs of the same seeds on ``ret_key`` and
    ``jerk_key``; None where no seed is compared."""
    keys = (ret_key, jerk_key)
    seeds = sorted(
        s
        for s in set(runs) & set(plain)
        if None not in [r[s].get(k) for r in (runs, plain) for k in keys]
    )
    if not seeds:
        return None
    rets, base_rets = (np.array([r[s][ret_key] for s in seeds]) for r in (runs, plain))
    ret, base_ret = float(rets.mean()), float(base_rets.mean())
    jerk, base_jerk = (float(np.mean([r[s][jerk_key] for s in seeds])) for r in (runs, plain))
    band, scale = within_band(ret, base_ret), 100 / max(abs(base_ret), 1e-9)
    se = (
        None
        if len(seeds) < 2
        else scale * float(np.sqrt((rets.var(ddof=1) + base_rets.var(ddof=1)) / len(seeds)))
    )
    smoother = jerk < base_jerk and band
    return Comparison(scale * (ret - base_ret), jerk, smoother, band, len(seeds), se)


def slug(label: str) -> str:
    return label.replace(" + ", "-").replace(" ", "").replace(":", "").replace(".", "")


def _mean(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept and len(kept) == len(values) else None


def change_cells(by_seed: dict[int, dict], plain: dict[int, dict]) -> list[tuple[str, str]]:
    """The 'vs plain' and 'smoother' cells of a row, at the final evaluation and over the second
    half of training."""
    cells = []
    for keys in (("eval/return", "eval/action_jerk"), tuple(LATE)):
        c = against_plain(by_seed, plain, *keys)
        if c is None:
            cells.append(("", ""))
            continue
        few = f" ({c.seeds} of {len(by_seed)} seeds)" if c.seeds < len(by_seed) else ""
        se = f" \u00b1 {c.se:.1f}" if c.se is not None else ""
        cells.append((f"{c.change:+.1f}%{se}{few}", "yes" if c.smoother else "no"))
    return cells


def results_table(finals: Finals, envs: tuple[str, ...]) -> str:
    """The main table: each row's runs by seed, compared with its algorithm's plain runs of the
    same seeds, on the final evaluation and on the second-half means."""
    rows = []
    for env_id in envs:
        for (env, label), by_seed in finals.items():
            if env != env_id:
                continue
            algo = label.split(" ")[1] if label.startswith("SB3") else label.split(" ")[0]
            plain, runs = finals.get((env_id, algo.upper()), {}), list(by_seed.values())
            cells = [("", "")] * 2 if label == algo.upper() else change_cells(by_seed, plain)
            rows.append(
                [
                    env_id,
                    label,
                    len(runs),
                    mean_std([r["eval/return"] for r in runs]),
                    cells[0][0],
                    *(mean_std([r[k] for r in runs]) for k in METRICS[1:]),
                    cells[0][1],
                    *(mean_std([r.get(k) for r in runs]) for k in LATE),
                    cells[1][0],
                    cells[1][1],
                ]
            )
    return markdown_table(
        [
            "env",
            "policy",
            "seeds",
            "final eval return",
            "vs plain",
            "mean |a_t - a_t-1|",
            "sign-flip rate",
            "power above Nyquist/4",
            "smoother at <= 5% loss",
            "return, 2nd-half evals",
            "jerk, 2nd-half evals",
            "vs plain, 2nd half",
            "smoother, 2nd half",
        ],
        rows,
    )


def caps_grid_table(finals: Finals, grid: dict) -> str:
    """Return and jerk by CAPS weight per env and algorithm (0: plain; the --caps default: its
    '+ CAPS' runs), each weight's return against plain's on the same seeds, at the final evaluation
    and over the second half of training; 'best' by the second half."""
    rows = []
    for env_id, algo in dict.fromkeys((e, a) for e, a, _ in grid):
        rows += caps_grid_rows(finals, grid, env_id, algo)
    return markdown_table(
        [
            "env",
            "algo",
            "w",
            "seeds",
            "final eval return",
            "vs plain",
            "mean |a_t - a_t-1|",
            "return, 2nd-half evals",
            "vs plain, 2nd half",
            "jerk, 2nd-half evals",
            "power above Nyquist/4",
            "",
        ],
        rows,
    )


def caps_grid_rows(finals: Finals, grid: dict, env_id: str, algo: str) -> list[list]:
    """The CAPS grid table's rows of one env and algorithm, a row per weight."""
    from helmsman.algos import get

    default, name = cast(Any, get(algo).config).caps_default, algo.upper()
    found = {0.0: finals.get((env_id, name)), default: finals.get((env_id, f"{name} + CAPS"))}
    found.update({w: r for (e, a, w), r in grid.items() if (e, a) == (env_id, algo)})
    runs = {w: rs for w, rs in found.items() if rs}
    plain = runs.get(0.0, {})
    final = {
        w: against_plain(rs, plain, "eval/return", "eval/action_jerk") for w, rs in runs.items()
    }
    late = {w: against_plain(rs, plain, *LATE) for w, rs in runs.items()}
    # the second half: TD3's final evaluation samples its bang-bang flips like a coin (see LATE);
    # plain qualifies
    ok = {
        w: c.jerk
        for w, c in late.items()
        if c is not None and c.in_band and c.seeds == len(runs[w])
    }
    best = min(ok, key=lambda w: ok[w]) if ok else None

    def change(c: Comparison | None, w: float) -> str:
        return f"{c.change:+.1f}%" if c is not None and w else ""

    rows = []
    for w in sorted(runs):
        rs = list(runs[w].values())
        rows.append(
            [
                env_id,
                name,
                f"{w:g}",
                len(rs),
                mean_std([r["eval/return"] for r in rs]),
                change(final[w], w),
                mean_std([r["eval/action_jerk"] for r in rs]),
                mean_std([r.get("late/return") for r in rs]),
                change(late[w], w),
                mean_std([r.get("late/action_jerk") for r in rs]),
                mean_std([r["eval/high_freq_power"] for r in rs]),
                "best" if w == best else "",
            ]
        )
    return rows


def versions_line(finals: Finals, envs: tuple[str, ...]) -> str:
    """Which helmsman code, and which CPUs, the table's results come from, per env, with their
    counts."""
    from collections import Counter

    lines = []
    for key, title in (
        ("code", "Code of the results (commit, results)"),
        ("cpu", "CPUs of the results"),
    ):
        parts = []
        for env_id in envs:
            counts = Counter(
                r.get(key, "unrecorded")
                for (env, _), by_seed in finals.items()
                if env == env_id
                for r in by_seed.values()
            )
            if counts:
                listed = ", ".join(f"{v} ({n})" for v, n in sorted(counts.items()))
                parts.append(f"{env_id}: {listed}")
        lines.append(f"{title}: " + "; ".join(parts) + ".")
    return " ".join(lines)


def progress_line(tasks: list[Task], results: list, envs: tuple[str, ...]) -> str:
    """How many of each env's trainings (peers included, filter rows excluded: they train nothing)
    have a stored result, by seed: a long study's report says what it still lacks."""
    parts = []
    for env_id in envs:
        by_seed: dict[int, tuple[int, int]] = {}
        for t, r in zip(tasks, results, strict=True):
            if t.env == env_id:
                done, total = by_seed.get(t.seed, (0, 0))
                by_seed[t.seed] = (done + (r is not None), total + 1)
        done, total = (sum(x[i] for x in by_seed.values()) for i in (0, 1))
        seeds = ", ".join(f"seed {s} {d}/{n}" for s, (d, n) in sorted(by_seed.items()))
        parts.append(f"{env_id}: {done} of {total}" + ("" if done == total else f" ({seeds})"))
    line = "Trainings stored: " + "; ".join(parts) + "."
    missing = sum(t.peer and r is None for t, r in zip(tasks, results, strict=True))
    if missing and not sb3_installed():
        line += (
            f" The {missing} SB3 peer training{'s' * (missing != 1)} need "
            'Stable-Baselines3, which is not installed: pip install -e ".[bench]" and run the '
            "same command again."
        )
    return line


def plot_tradeoff(finals: Finals, envs: tuple[str, ...], path: Path) -> Path:
    fig, axes = figure(1, len(envs), panel=(4.2, 3.4))
    for ax, env_id in zip(axes[0], envs, strict=True):
        for (env, label), by_seed in finals.items():
            runs = list(by_seed.values())
            ret = _mean([r["eval/return"] for r in runs])
            jerk = _mean([r["eval/action_jerk"] for r in runs])
            if env == env_id and ret is not None and jerk is not None:
                ax.scatter(jerk, ret, s=18)
                ax.annotate(label, (jerk, ret), fontsize=6)
        # jerk spans decades (a filtered or CAPS policy against a bang-bang one): a log axis
        ax.set_xscale("log")
        ax.set(title=env_id, xlabel="mean |a_t - a_t-1| ([-1, 1] scale, log)",
               ylabel="final eval return")
        ax.grid(True, alpha=0.3)
    return save_figure(fig, path)
