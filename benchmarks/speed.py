"""Speed of helmsman beside Stable-Baselines3 on HalfCheetah-v5 shapes, in one run (issue 7).

Measurements (``--only`` picks some; each ``measure_*`` function says what it times): SAC and TD3
updates/s from a filled buffer (``updates``, ``td3``), env steps/s of whole SAC and PPO runs
(``e2e``, ``ppo``), the update's matrix products alone (``floor``), and ``SquashedGaussian``
beside ``torch.distributions`` (``dist``). Each pair runs interleaved ``--reps`` times; the table
shows medians and the ratio helmsman / other (above 1: helmsman is faster).

    python -m benchmarks.speed --out benchmarks/out/speed.json
    python -m benchmarks.speed --threads-sweep 1,2
"""

from __future__ import annotations

import itertools
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, Literal

import numpy as np
import torch
import tyro
from torch import nn
from torch.distributions import AffineTransform, Normal, TanhTransform, TransformedDistribution

import helmsman
from benchmarks.common import (
    SB3Policy,
    args_record,
    interleave,
    median,
    per_second,
    run_main,
    write_json,
)
from helmsman.algos import get
from helmsman.core.buffers import ReplayBuffer
from helmsman.core.distributions import LOG_STD_MAX, LOG_STD_MIN, SquashedGaussian
from helmsman.errors import HelmsmanError
from helmsman.tools.report import markdown_table
from helmsman.training.envs import make_env
from helmsman.training.evaluation import evaluate_policy
from helmsman.training.lifecycle import torch_threads
from helmsman.training.runs import EVAL_SEED_OFFSET

ENV = "HalfCheetah-v5"
OBS, ACT = 17, 6  # HalfCheetah-v5's observation and action sizes
LOW, HIGH = -np.ones(ACT, dtype=np.float32), np.ones(ACT, dtype=np.float32)  # its action bounds
HIDDEN = (256, 256)
LR = 3e-4
BUFFER = 100_000  # replay capacity of the updates-only measurements
FILL = 20_000  # transitions stored before timing
WARMUP = 20  # untimed updates after building
MEASUREMENTS = ("updates", "e2e", "ppo", "td3", "floor", "dist")


def scaled(count: int, batch: int, least: int = 10) -> int:
    """``count`` at batch 256, proportionally fewer at bigger batches (similar time per timing)."""
    return max(least, count * 256 // batch)


# -- 1 and 4: updates per second on a pre-filled buffer ------------------------------------------
def random_transitions(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """``n`` made-up transitions of HalfCheetah's shapes, the same for both libraries."""
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.standard_normal((n, OBS)).astype(np.float32),
        "action": rng.uniform(-1.0, 1.0, (n, ACT)).astype(np.float32),
        "reward": rng.standard_normal(n).astype(np.float32),
        "next_obs": rng.standard_normal((n, OBS)).astype(np.float32),
    }


class HelmsmanUpdates:
    """helmsman's SAC or TD3 (the spec's ``build``, as its training loop) updating from a filled
    buffer."""

    def __init__(
        self, algo: str, batch: int, data: dict[str, np.ndarray], device: torch.device
    ) -> None:
        spec = get(algo)
        cfg = spec.make_config(ENV, batch_size=batch, hidden=HIDDEN)
        torch.manual_seed(0)
        self.algo = spec.build(cfg, OBS, ACT, LOW, HIGH, device)
        self.buffer = ReplayBuffer(BUFFER, OBS, ACT, device)
        for i in range(len(data["obs"])):
            self.buffer.add(data["obs"][i], data["action"][i], data["reward"][i],
                            data["next_obs"][i], False, False)
        self.batch, self.device, self.index = batch, device, 0
        self.run(WARMUP)

    def run(self, n: int) -> None:
        for _ in range(n):
            self.algo.update(self.buffer.sample(self.batch), self.index)
            self.index += 1  # TD3's delayed steps keep their phase across timings

    def rate(self, n: int) -> float:
        self.run(2)  # re-warm after the other library's turn (2: TD3's phase is kept)
        return per_second(lambda: self.run(n), n, self.device)


class SB3Updates:
    """Stable-Baselines3's SAC or TD3 ``train(gradient_steps=n)`` from a filled buffer."""

    def __init__(
        self, algo: str, batch: int, data: dict[str, np.ndarray], device: torch.device
    ) -> None:
        from stable_baselines3 import SAC, TD3

        cls = {"sac": SAC, "td3": TD3}[algo]
        self.model = cls("MlpPolicy", ENV, learning_rate=LR, batch_size=batch, buffer_size=BUFFER,
                         learning_starts=0, seed=0, device=str(device),
                         policy_kwargs=dict(net_arch=list(HIDDEN)), verbose=0)
        rb = self.model.replay_buffer
        for i in range(len(data["obs"])):
            one = slice(i, i + 1)
            rb.add(data["obs"][one], data["next_obs"][one], data["action"][one],
                   data["reward"][one], np.zeros(1), [{}])
        self.model._setup_learn(total_timesteps=1)
        self.batch, self.device = batch, device
        self.run(WARMUP)

    def run(self, n: int) -> None:
        self.model.train(gradient_steps=n, batch_size=self.batch)

    def rate(self, n: int) -> float:
        self.run(2)
        return per_second(lambda: self.run(n), n, self.device)


# -- 2 and 3: whole training runs ----------------------------------------------------------------
def helmsman_run(algo: str, steps: int, **fields: Any) -> tuple[float, float]:
    """``(env steps/s of the whole helmsman.train call, of its loop alone as it logs time/sps)``.

    The run ends on its one evaluation (1 episode, ``eval_every`` is past the end) and checkpoint.
    """
    run_dir = tempfile.mkdtemp(prefix=f"helmsman-speed-{algo}-")
    try:
        t0 = time.perf_counter()
        run = helmsman.train(algo, ENV, steps=steps, run_dir=run_dir, eval_every=10 * steps,
                             eval_episodes=1, tensorboard=False, progress=False, device="cpu",
                             **fields)
        wall = time.perf_counter() - t0
        logged = run.metrics().get("time/sps")  # absent when the run is shorter than log_every
        loop_sps = logged[-1][1] if logged else float("nan")
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)
    return steps / wall, loop_sps


def sb3_final_eval(model: Any, seed: int, vec_normalize: Any = None) -> None:
    """The one deterministic episode helmsman's run ends on, for SB3's policy: equal work."""
    env = make_env(ENV)
    evaluate_policy(SB3Policy(model, vec_normalize), env, 1, seed + EVAL_SEED_OFFSET)
    env.close()


def sb3_sac_run(steps: int, learning_starts: int, seed: int) -> float:
    """Env steps/s of building SB3's SAC, ``learn``-ing ``steps`` and one evaluation episode."""
    from stable_baselines3 import SAC

    def run() -> None:
        model = SAC("MlpPolicy", ENV, learning_rate=LR, learning_starts=learning_starts,
                    batch_size=256, buffer_size=1_000_000, seed=seed, device="cpu",
                    policy_kwargs=dict(net_arch=list(HIDDEN)), verbose=0)
        model.learn(total_timesteps=steps)
        sb3_final_eval(model, seed)

    return per_second(run, steps)


def sb3_ppo_run(steps: int, cfg: Any) -> float:
    """Env steps/s of building SB3's PPO with the settings of ``cfg`` (a helmsman PPO config),
    ``learn``-ing ``steps`` and one evaluation episode."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    def run() -> None:
        env = make_vec_env(ENV, n_envs=cfg.num_envs, seed=cfg.seed, vec_env_cls=DummyVecEnv)
        norm = None
        if cfg.norm_obs or cfg.norm_reward:
            env = norm = VecNormalize(
                env, norm_obs=cfg.norm_obs, norm_reward=cfg.norm_reward, gamma=cfg.gamma
            )
        policy_kwargs = dict(net_arch=dict(pi=list(cfg.hidden), vf=list(cfg.hidden)),
                             activation_fn=nn.Tanh, log_std_init=cfg.init_log_std)
        model = PPO(
            "MlpPolicy",
            env,
            learning_rate=lambda f: cfg.lr * f,
            n_steps=cfg.n_steps,
            batch_size=cfg.batch_size,
            n_epochs=cfg.n_epochs,
            gamma=cfg.gamma,
            gae_lambda=cfg.gae_lambda,
            clip_range=cfg.clip_coef,
            ent_coef=cfg.ent_coef,
            vf_coef=cfg.vf_coef,
            max_grad_norm=cfg.max_grad_norm,
            policy_kwargs=policy_kwargs,
            seed=cfg.seed,
            device="cpu",
            verbose=0,
        )
        model.learn(total_timesteps=steps)
        sb3_final_eval(model, cfg.seed, norm)

    return per_second(run, steps)


# -- 5: the floor, the update's matrix products alone --------------------------------------------
@dataclass(frozen=True)
class MatMul:
    """One product of an update, ``[n, m, k] @ [n, k, p]`` (``n`` ensemble members batched)."""

    n: int
    m: int
    k: int
    p: int

    @property
    def flops(self) -> int:
        return 2 * self.n * self.m * self.k * self.p


def forward(dims: Sequence[int], batch: int, n: int = 1) -> list[MatMul]:
    """A forward pass through ``Linear`` layers ``dims[0] -> ... -> dims[-1]``: ``x @ W`` each."""
    return [MatMul(n, batch, d_in, d_out) for d_in, d_out in zip(dims[:-1], dims[1:], strict=True)]


def backward(
    dims: Sequence[int], batch: int, n: int = 1, weights: bool = True, inputs_from: int = 1
) -> list[MatMul]:
    """The backward pass: ``x^T @ g`` per layer for the weight gradients (when ``weights``) and
    ``g @ W^T`` for the input gradient of each layer from ``inputs_from`` on. Layer 0's input
    needs one (``inputs_from=0``) only when the gradient must reach what fed the network."""
    layers = list(zip(dims[:-1], dims[1:], strict=True))
    grads = [MatMul(n, d_in, batch, d_out) for d_in, d_out in layers] if weights else []
    return grads + [MatMul(n, batch, d_out, d_in) for d_in, d_out in layers[inputs_from:]]


def sac_products(
    batch: int, n_critics: int = 2, critic_weight_grads_in_actor_step: bool = False
) -> list[MatMul]:
    """The matrix products of one SAC update, in the order of helmsman's ``sac.update``.

    With ``critic_weight_grads_in_actor_step`` the actor loss's backward also takes the critics'
    weight gradients, as SB3's does (its critic parameters are not detached there).
    """
    actor, critic, n = (OBS, *HIDDEN, 2 * ACT), (OBS + ACT, *HIDDEN, 1), n_critics
    return [
        # CRITIC: the target (no gradient), then Q(obs, a) and its backward; (obs, a) is data
        *forward(actor, batch),  # a' ~ pi(. | next_obs)
        *forward(critic, batch, n),  # Q_targ(next_obs, a')
        *forward(critic, batch, n),  # Q(obs, a)
        *backward(critic, batch, n, weights=True, inputs_from=1),
        # ACTOR: Q(obs, a_pi), critic parameters detached; the gradient goes through a_pi
        *forward(actor, batch),  # a_pi ~ pi(. | obs)
        *forward(critic, batch, n),  # Q(obs, a_pi)
        *backward(critic, batch, n, weights=critic_weight_grads_in_actor_step, inputs_from=0),
        *backward(actor, batch, weights=True, inputs_from=1),
    ]


def td3_products(batch: int, actor_step_members: int = 1, n_critics: int = 2, policy_delay: int = 2,
                 critic_weight_grads_in_actor_step: bool = False) -> list[MatMul]:
    """The products of ``policy_delay`` TD3 updates: that many critic steps and one actor step.

    The actor loss needs ``Q_1`` alone (``actor_step_members=1``), and helmsman's evaluates just
    that member (``CriticEnsemble(..., members=1)``; before that it ran the whole ensemble and
    kept member 0, ``actor_step_members=2``). SB3's ``q1_forward`` evaluates
    ``Q_1`` alone but, its critic parameters not detached, takes their weight gradients too.
    """
    actor, critic, n = (OBS, *HIDDEN, ACT), (OBS + ACT, *HIDDEN, 1), n_critics
    critic_step = [
        *forward(actor, batch),  # mu_targ(next_obs)
        *forward(critic, batch, n),  # Q_targ(next_obs, a')
        *forward(critic, batch, n),  # Q(obs, a)
        *backward(critic, batch, n, weights=True, inputs_from=1),
    ]
    actor_step = [
        *forward(actor, batch),  # mu(obs)
        *forward(critic, batch, actor_step_members),  # Q_1(obs, mu(obs))
        *backward(
            critic,
            batch,
            actor_step_members,
            weights=critic_weight_grads_in_actor_step,
            inputs_from=0,
        ),
        *backward(actor, batch, weights=True, inputs_from=1),
    ]
    return critic_step * policy_delay + actor_step


def gflop(products: Sequence[MatMul], updates: int = 1) -> float:
    """GFLOP per update of ``products`` that cover ``updates`` updates."""
    return sum(p.flops for p in products) / updates / 1e9


def floor_rate(
    products: Sequence[MatMul], iters: int, device: torch.device, batched: bool = True
) -> float:
    """Passes per second over ``products``, each into a preallocated output from operands made
    once: one ``bmm`` per ensemble product (``batched``, as helmsman's critics) or one ``mm`` per
    member (as SB3's separate critics)."""
    calls = []
    for p in products:
        n, per_call = (1, p.n) if batched else (p.n, 1)
        for _ in range(n):
            a = torch.randn(per_call, p.m, p.k, device=device)
            b = torch.randn(per_call, p.k, p.p, device=device)
            out = torch.empty(per_call, p.m, p.p, device=device)
            calls.append((torch.bmm, a, b, out) if per_call > 1 else (torch.mm, a[0], b[0], out[0]))

    def passes(k: int) -> None:
        for _ in range(k):
            for f, a, b, out in calls:
                f(a, b, out=out)

    passes(2)
    return per_second(lambda: passes(iters), iters, device)


def count_ops(fn: Callable[[], object]) -> tuple[int, int]:
    """``(aten operators, matmul FLOPs)`` that ``fn`` dispatches, backward passes included:
    counted, not timed (the FLOPs by ``torch.utils.flop_counter``, a check on the derivation)."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils.flop_counter import FlopCounterMode

    ops = 0

    class Count(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204
            nonlocal ops
            ops += 1
            return func(*args, **(kwargs or {}))

    with FlopCounterMode(display=False) as flops, Count():
        fn()
    return ops, flops.get_total_flops()


# -- 6: distributions ----------------------------------------------------------------------------
def dist_runners(
    batch: int, calls: int, backward_pass: bool, device: torch.device
) -> dict[str, Callable[[], float]]:
    """Timers (calls/s) of helmsman's ``SquashedGaussian.rsample`` and of the same
    distribution built from ``torch.distributions``, on the same ``mean`` and ``log_std``."""
    gen = torch.Generator(device=device).manual_seed(0)
    mean = torch.randn(batch, ACT, device=device, generator=gen)
    log_std = torch.randn(batch, ACT, device=device, generator=gen) - 1.0
    mean.requires_grad_(backward_pass)
    log_std.requires_grad_(backward_pass)
    low, high = torch.as_tensor(LOW, device=device), torch.as_tensor(HIGH, device=device)
    loc, scale = (high + low) / 2.0, (high - low) / 2.0

    def helmsman_call() -> None:
        action, log_prob = SquashedGaussian(mean, log_std, low, high).rsample()
        if backward_pass:
            torch.autograd.grad(action.sum() + log_prob.sum(), (mean, log_std))

    def torch_call() -> None:
        std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp()  # helmsman's clamp, for equal work
        d = TransformedDistribution(
            Normal(mean, std, validate_args=False),
            [TanhTransform(cache_size=1), AffineTransform(loc, scale, cache_size=1)],
            validate_args=False,
        )
        action = d.rsample()
        log_prob = d.log_prob(action).sum(-1)  # the caches score the very sample drawn
        if backward_pass:
            torch.autograd.grad(action.sum() + log_prob.sum(), (mean, log_std))

    def timer(call: Callable[[], None]) -> Callable[[], float]:
        def rate() -> float:
            with torch.set_grad_enabled(backward_pass):
                for _ in range(10):  # warm-up
                    call()
                return per_second(lambda: [call() for _ in range(calls)], calls, device)

        return rate

    return {"helmsman": timer(helmsman_call), "torch.distributions": timer(torch_call)}


# -- the harness ---------------------------------------------------------------------------------
class Results:
    """Paired measurements (raw values, medians, ratio) and the floors, printed and saved."""

    def __init__(self) -> None:
        self.rows: dict[str, dict[str, Any]] = {}
        self.floor: dict[str, dict[str, Any]] = {}

    def add(self, key: str, unit: str, values: dict[str, list[float]], **extra: Any) -> None:
        """``values``: ``{"helmsman": [...], other library: [...]}``, higher is faster."""
        (_, h), (other, o) = values.items()
        self.rows[key] = {
            "unit": unit,
            "other": other,
            "raw": values,
            "helmsman": median(h),
            "other_median": median(o),
            "ratio": median(h) / median(o),
            **extra,
        }

    def table(self) -> str:
        rows = []
        for key, r in self.rows.items():
            floor = self.floor.get(r.get("floor", ""))
            multiples = ["", ""]
            if floor is not None:  # update time / floor time = floor rate / update rate
                multiples = [f"{floor['rate'] / r[k]:.2f}x" for k in ("helmsman", "other_median")]
            rows.append(
                [
                    key,
                    f"{r['helmsman']:.4g} {r['unit']}",
                    f"{r['other_median']:.4g} ({r['other']})",
                    f"{r['ratio']:.2f}x",
                    *multiples,
                ]
            )
        header = [
            "measurement",
            "helmsman",
            "SB3 or reference",
            "helmsman / other",
            "helmsman / floor",
            "SB3 / floor",
        ]
        return markdown_table(header, rows)

    def floor_table(self) -> str:
        rows = [
            [
                key,
                f"{f['member_products']:g}",
                f"{f['gflop']:.4f}",
                f"{f['gflop_helmsman']:.4f} / {f['gflop_sb3']:.4f}",
                f"{f['ms_bmm']:.3f} / {f['ms_mm']:.3f}",
                f"{1e3 / f['rate']:.3f}",
                f"{f['gflop'] * f['rate']:.1f}",
                *(f"{f[k]:g}" if k in f else "" for k in ("helmsman_ops", "sb3_ops")),
            ]
            for key, f in self.floor.items()
        ]
        header = [
            "floor",
            "matmuls / update",
            "GFLOP / update",
            "GFLOP computed, helmsman / SB3",
            "ms, ensemble as bmm / as mm",
            "floor ms / update",
            "floor GFLOP/s",
            "helmsman ops / update",
            "SB3 ops / update",
        ]
        return markdown_table(header, rows)


def measure_floor(
    batches: Sequence[int], args: Args, device: torch.device, results: Results
) -> None:
    """``floor``: the matrix products of one update alone (:func:`sac_products` at each batch,
    :func:`td3_products` at 256), each a ``mm``/``bmm`` on preallocated contiguous operands, timed
    in a tight loop with the same threads; the update rows show each library's update time as a
    multiple of it. Also the aten operators one update of each library dispatches at batch 256,
    counted (not timed): the size of the per-operation overhead."""
    plans = [  # (algo, batch, floor = the fewest products, helmsman's, SB3's, updates covered)
        *(
            (
                "sac",
                b,
                sac_products(b),
                sac_products(b),
                sac_products(b, critic_weight_grads_in_actor_step=True),
                1,
            )
            for b in batches
        ),
        (
            "td3",
            256,
            td3_products(256),
            td3_products(256),
            td3_products(256, critic_weight_grads_in_actor_step=True),
            2,
        ),
    ]
    data = random_transitions(2_000)
    for algo, batch, products, helmsman_products, sb3_products, updates in plans:
        key = f"{algo.upper()} batch {batch}"
        iters = scaled(args.floor_iters, batch)
        timers = {
            "bmm passes/s": partial(floor_rate, products, iters, device, True),
            "mm passes/s": partial(floor_rate, products, iters, device, False),
        }
        passes = interleave(timers, args.reps, key)
        best = max(median(v) for v in passes.values())  # the faster way to run the ensemble

        entry: dict[str, Any] = {
            "member_products": sum(p.n for p in products) / updates,
            "calls_bmm": len(products) / updates,
            "gflop": gflop(products, updates),
            "gflop_helmsman": gflop(helmsman_products, updates),
            "gflop_sb3": gflop(sb3_products, updates),
            "rate": best * updates,  # the updates/s that the products alone allow
            "ms_bmm": 1e3 / (median(passes["bmm passes/s"]) * updates),
            "ms_mm": 1e3 / (median(passes["mm passes/s"]) * updates),
            "raw_passes_per_s": passes,
            "updates_per_pass": updates,
        }
        if batch == 256:
            for lib, cls in (("helmsman", HelmsmanUpdates), ("sb3", SB3Updates)):
                ops, flops = count_ops(partial(cls(algo, batch, data, device).run, updates))
                entry[f"{lib}_ops"] = ops / updates
                entry[f"gflop_{lib}_counted"] = flops / updates / 1e9
                if abs(entry[f"gflop_{lib}_counted"] / entry[f"gflop_{lib}"] - 1) > 1e-3:
                    print(
                        f"  note: {lib}'s {algo.upper()} update computes "
                        f"{entry[f'gflop_{lib}_counted']:.4f} GFLOP, not the "
                        f"{entry[f'gflop_{lib}']:.4f} derived here: its structure has changed"
                    )
        results.floor[key] = entry


def measure_updates(
    algo: str, batches: Sequence[int], args: Args, device: torch.device, results: Results
) -> None:
    """``updates`` (SAC, at each batch) and ``td3`` (batch 256): gradient updates/s from a replay
    buffer pre-filled with the same made-up transitions, updates only, each library sampling its
    own buffer inside the timed loop. Obs 17, action 6, a 256x256 actor and two 256x256 critics,
    Adam 3e-4; SAC with a learned temperature, TD3 moving the actor and the targets every second
    update (policy_delay 2)."""
    data = random_transitions(FILL)
    for batch in batches:
        n = scaled(args.updates, batch)
        n += n % 2  # TD3: whole delay cycles, the same actor steps for both
        h, s = HelmsmanUpdates(algo, batch, data, device), SB3Updates(algo, batch, data, device)
        key = f"{algo.upper()} updates/s, batch {batch}"
        print(f"{key}: {n} updates per timing", flush=True)
        runners = {"helmsman": lambda h=h, n=n: h.rate(n), "SB3": lambda s=s, n=n: s.rate(n)}
        results.add(key, "updates/s", interleave(runners, args.reps, key),
                    floor=f"{algo.upper()} batch {batch}", updates_per_timing=n)


def measure_dist(args: Args, device: torch.device, results: Results) -> None:
    """``dist``: ``SquashedGaussian(...).rsample()`` (action and log-prob) beside the same
    distribution from ``torch.distributions`` (Normal + TanhTransform + AffineTransform, rsample
    + log_prob, argument validation off: its fastest path), batch 256 x 6, calls/s: forward
    without autograd (as in the Bellman target) and forward + backward to mean and log-std (as
    in the actor loss)."""
    for backward_pass in (False, True):
        passes = "fwd+bwd" if backward_pass else "fwd"
        key = f"SquashedGaussian rsample calls/s, 256 x {ACT}, {passes}"
        runners = dist_runners(256, args.dist_calls, backward_pass, device)
        results.add(key, "calls/s", interleave(runners, args.reps, key))


def measure_e2e(args: Args, results: Results) -> None:
    """``e2e``: SAC env steps/s of whole training runs on HalfCheetah-v5 (random actions for
    ``--e2e-learning-starts`` steps, then one update per step), timed for both from construction
    through the run to one final deterministic episode (helmsman's run ends on an evaluation and
    a checkpoint; SB3's policy gets the same episode through the same ``evaluate_policy``). The
    JSON also keeps helmsman's loop-only rate (its ``time/sps``). Repetition i runs seed i; one
    short untimed run of each library comes first. Always on the CPU."""
    steps, starts = args.e2e_steps, args.e2e_learning_starts
    key = f"SAC e2e env steps/s ({steps:,} steps, {starts:,} random)"
    seeds, sb3_seeds = itertools.count(), itertools.count()  # repetition i runs seed i
    loop: list[float] = []

    def run_helmsman() -> float:
        sps, loop_sps = helmsman_run("sac", steps, seed=next(seeds), learning_starts=starts)
        loop.append(loop_sps)
        return sps

    runners = {"helmsman": run_helmsman, "SB3": lambda: sb3_sac_run(steps, starts, next(sb3_seeds))}
    # untimed: the first run in a process pays one-time costs (lazy imports, MuJoCo, allocator)
    helmsman_run("sac", 200, learning_starts=100)
    sb3_sac_run(200, 100, 0)
    results.add(key, "steps/s", interleave(runners, args.reps, key), helmsman_loop_only_sps=loop)


def measure_ppo(args: Args, results: Results) -> None:
    """``ppo``: PPO env steps/s of whole runs, timed as ``e2e``, at equal n_steps, batch, epochs
    and env count; 64x64 tanh networks and helmsman's PPO defaults for both (annealed lr 3e-4,
    clip 0.2, GAE 0.95, grad-norm 0.5); observation and reward normalization on for both (SB3:
    ``VecNormalize``) or, with ``--no-ppo-norm``, off for both. SB3 steps a ``DummyVecEnv``.
    Always on the CPU."""
    rollout = args.ppo_n_steps * args.ppo_envs
    steps = -(-args.ppo_steps // rollout) * rollout  # whole rollouts, as SB3 runs them
    fields = dict(n_steps=args.ppo_n_steps, batch_size=args.ppo_batch, n_epochs=args.ppo_epochs,
                  num_envs=args.ppo_envs, norm_obs=args.ppo_norm, norm_reward=args.ppo_norm)
    cfg = get("ppo").make_config(ENV, **fields)  # what helmsman.train builds too, given to SB3
    norm = "on" if cfg.norm_obs else "off"
    key = (
        f"PPO env steps/s ({steps:,} steps, {cfg.num_envs} env, n_steps {cfg.n_steps}, "
        f"batch {cfg.batch_size}, {cfg.n_epochs} epochs, normalization {norm})"
    )
    loop: list[float] = []

    def run_helmsman() -> float:
        sps, loop_sps = helmsman_run("ppo", steps, **fields)
        loop.append(loop_sps)
        return sps

    runners = {"helmsman": run_helmsman, "SB3": lambda: sb3_ppo_run(steps, cfg)}
    small = dict(fields, n_steps=64, n_epochs=1)  # untimed warm-up runs, as in measure_e2e
    helmsman_run("ppo", 64 * cfg.num_envs, **small)
    sb3_ppo_run(64 * cfg.num_envs, get("ppo").make_config(ENV, **small))
    results.add(key, "steps/s", interleave(runners, args.reps, key), helmsman_loop_only_sps=loop)


def threads_sweep(threads: Sequence[int], args: Args, device: torch.device) -> dict:
    """helmsman's SAC update at batch 256 under each thread count, interleaved."""
    h = HelmsmanUpdates("sac", 256, random_transitions(FILL), device)

    def at(t: int) -> Callable[[], float]:
        def rate() -> float:
            with torch_threads(t):
                return h.rate(args.updates)

        return rate

    names = {t: f"{t} thread{'s' if t > 1 else ''}" for t in threads}
    values = interleave({names[t]: at(t) for t in threads}, args.reps, "SAC, batch 256")
    rows = [[name, f"{median(v):.4g}", f"{1e3 / median(v):.3f}"] for name, v in values.items()]
    print("\n" + markdown_table(["torch threads", "updates/s (median)", "ms / update"], rows))
    return {name: {"raw": v, "median": median(v)} for name, v in values.items()}


@dataclass(frozen=True)
class Args:
    only: str = ",".join(MEASUREMENTS)
    """Comma-separated measurements among updates, e2e, ppo, td3, floor, dist."""
    reps: int = 5
    """Interleaved repetitions of each."""
    threads: int = 0
    """Torch CPU threads for both libraries (0: torch's default)."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Device of updates, td3, floor and dist (e2e and ppo always run on the CPU)."""
    threads_sweep: str = ""
    """Only time helmsman's SAC update (batch 256) at these thread counts (a bare --threads-sweep:
    1,2)."""
    batches: str = "256,1024"
    """SAC batch sizes (updates, floor)."""
    updates: int = 300
    """Updates per timing at batch 256 (bigger batches: proportionally fewer)."""
    e2e_steps: int = 3_000
    """Env steps of each timed SAC run."""
    e2e_learning_starts: int = 1_000
    """Random steps before the first update of each SAC run."""
    ppo_steps: int = 8_192
    """Env steps of each timed PPO run, rounded up to whole rollouts."""
    ppo_n_steps: int = 2_048
    """Steps per env per rollout."""
    ppo_batch: int = 64
    """PPO minibatch size."""
    ppo_epochs: int = 10
    """PPO epochs per rollout."""
    ppo_envs: int = 1
    """PPO envs."""
    ppo_norm: bool = True
    """Observation and reward normalization, for both libraries."""
    floor_iters: int = 200
    """Passes over the products per timing at batch 256."""
    dist_calls: int = 2_000
    """Calls per timing."""
    out: str = ""
    """JSON path (default: benchmarks/out/speed.json; benchmarks/out/speed_threads.json for a
    sweep)."""

    @property
    def measurements(self) -> list[str]:
        return [m.strip() for m in self.only.split(",") if m.strip()]

    @property
    def batch_sizes(self) -> list[int]:
        return [int(b) for b in self.batches.split(",")]

    @property
    def out_path(self) -> str:
        return (
            self.out or f"benchmarks/out/{'speed_threads' if self.threads_sweep else 'speed'}.json"
        )

    def record(self) -> dict[str, Any]:
        """The arguments for the JSON, lists and the output path resolved."""
        return {
            **args_record(self),
            "only": self.measurements,
            "batches": self.batch_sizes,
            "out": self.out_path,
        }


def parse_args(argv: Sequence[str] | None = None) -> Args:
    argv = list(sys.argv[1:] if argv is None else argv)
    for i, arg in enumerate(argv):  # a bare --threads-sweep means 1,2
        if arg == "--threads-sweep" and (i + 1 == len(argv) or argv[i + 1].startswith("-")):
            argv.insert(i + 1, "1,2")
    args = tyro.cli(Args, args=argv, description=__doc__, prog="python -m benchmarks.speed")
    unknown = sorted(set(args.measurements) - set(MEASUREMENTS))
    if unknown:
        raise HelmsmanError(
            f"unknown measurement {', '.join(unknown)}; choose among {', '.join(MEASUREMENTS)}."
        )
    if args.device == "cuda" and not torch.cuda.is_available():
        raise HelmsmanError(
            "--device cuda needs a CUDA build of torch and a GPU; use --device cpu."
        )
    return args


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(argv)
    warnings.filterwarnings("ignore")  # MuJoCo and SB3 deprecation chatter
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}")

    if args.threads_sweep:
        sweep = threads_sweep([int(t) for t in args.threads_sweep.split(",")], args, device)
        write_json(
            args.out_path, {"benchmark": "speed_threads", "args": args.record(), "sweep": sweep}
        )
        print(f"\nwrote {args.out_path}")
        return

    results = Results()
    only = args.measurements
    if "floor" in only:  # first: the update rows are shown as multiples of it
        measure_floor(args.batch_sizes, args, device, results)
    if "updates" in only:
        measure_updates("sac", args.batch_sizes, args, device, results)
    if "td3" in only:
        measure_updates("td3", [256], args, device, results)
    if "dist" in only:
        measure_dist(args, device, results)
    if "e2e" in only:
        measure_e2e(args, results)
    if "ppo" in only:
        measure_ppo(args, results)

    if results.floor:
        print("\n" + results.floor_table())
    if results.rows:
        print("\n" + results.table())
    write_json(
        args.out_path,
        {
            "benchmark": "speed",
            "args": args.record(),
            "device": str(device),
            "rows": results.rows,
            "floor": results.floor,
        },
    )
    print(f"\nwrote {args.out_path}")


if __name__ == "__main__":
    run_main(main)
