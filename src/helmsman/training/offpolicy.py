"""The off-policy loop of SAC, TD3/DDPG, CrossQ, TQC and DQN-grid: act, store, sample, update.

``num_envs`` envs stepped by the :class:`~helmsman.training.collector.Collector` (true final
observations, finite checks, episode sums, env snapshots and their resume), a transition per env per
step into a :class:`~helmsman.core.buffers.ReplayBuffer` that keeps ``terminated`` and ``truncated``
apart. Actions are stored on ``[-1, 1]^A``; the env gets ``c + s * a`` (:class:`Explorer`).
``learning_starts`` transitions of random actions, then ``utd_ratio`` updates per transition
(:func:`updates_due`: fractions spread evenly, e.g. 0.25 with 16 envs is 4 updates a step). The
run's lifecycle (folder, checkpoints, evaluation, resume) is
:class:`~helmsman.training.lifecycle.Session`'s.

The options that cut across the algorithms attach here once: ``--her`` relabels goals of
goal-conditioned envs in the buffer (:func:`make_buffer`,
:class:`~helmsman.core.buffers.HerReplayBuffer`); ``--norm-obs`` keeps raw observations in the
buffer and normalizes each sampled batch with the running statistics
(:class:`~helmsman.training.collector.RawObservations`); the exploration noise (``--noise
white|pink|ou``, gSDE: :func:`~helmsman.training.noise.noise_bank`) is one process per env, reset by
the collector at each episode start and checkpointed with the envs; a recurrent policy's memory
(SAC ``--recurrent``) is carried per env the same way and its state stored with each transition
(:mod:`helmsman.training.recurrent_replay`).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from helmsman.core.buffers import (
    Batch,
    HerReplayBuffer,
    HerSpec,
    ReplayBuffer,
)
from helmsman.core.frames import FrameReplayBuffer, NStepFrameReplayBuffer
from helmsman.core.multi_input import MultiInputReplayBuffer
from helmsman.core.normalize import ObsNormalizer
from helmsman.core.nstep import NStepBatch, NStepReplayBuffer
from helmsman.core.schedules import LearningRates, remaining
from helmsman.core.sequence_replay import SequenceReplayBuffer
from helmsman.errors import HelmsmanError
from helmsman.training import compile_auto as auto
from helmsman.training.collector import Collector, RawObservations, step_stats
from helmsman.training.compile import compile_update
from helmsman.training.config import ScheduleSettings
from helmsman.training.envs import dict_layout
from helmsman.training.lifecycle import Session, TrainResult
from helmsman.training.networks import NetworkSettings
from helmsman.training.noise import (
    NoiseBank,
    noise_bank,
)
from helmsman.training.pixels import augment_batch, frame_shape, has_images, input_layout
from helmsman.training.precision import PRECISIONS, autocast, resolve_precision
from helmsman.training.recurrent_replay import MemoryCarry
from helmsman.training.update import Metrics, UpdateDefinition


@dataclass(frozen=True)
class OffPolicyConfig(NetworkSettings, ScheduleSettings):
    """Settings every off-policy algorithm shares (each algorithm's config adds its own)."""

    learning_starts: int = 5_000
    """Env steps of random actions before the first update."""
    batch_size: int = 256
    """Transitions per gradient update."""
    gamma: float = 0.99
    """Discount factor."""
    utd_ratio: float = 1.0
    """Gradient updates per env transition (update-to-data ratio; fractions too: 0.25 is one update
    every 4 transitions, summed over parallel envs)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the networks (the actor's and the critics' where --actor-hidden and
    --critic-hidden are not given)."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions."""
    precision: str = "auto"
    """Matrix products of the updates: float32, bf16 (bfloat16 autocast; float32 weights, optimizer
    state, losses, targets and log-probabilities) or auto (bf16 from 512-wide layers on hardware
    with bfloat16 units: AMX, AVX512-BF16, Ampere GPUs; float32 otherwise). Decided at the run's
    start and kept by --resume."""
    compile: bool | Literal["auto"] = "auto"
    """torch.compile each update (inductor; a C++ compiler on CPU; seconds to a minute of compiling
    at the first updates, seconds from inductor's cache in the user cache folder): the algorithm's
    one update definition with functional gradient steps, traced as one graph. auto (the default)
    compiles when the run's updates left repay this machine's compile cost (decided at each
    session start, recorded in config.json); --compile forces it, --no-compile runs eager
    (docs/howto/speed-compile.md)."""
    norm_obs: bool = False
    """Normalize observations by their running mean and std (updated from every observation
    collected; the networks see normalized ones; the saved and exported policy normalizes raw
    observations itself)."""
    her: bool = False
    """Hindsight Experience Replay: relabel sampled goals (goal-conditioned envs: a Dict observation
    with achieved_goal/desired_goal and the env's compute_reward)."""
    her_k: int = 4
    """HER: relabelled goals per real one (a sampled transition is relabelled with probability
    k/(k+1))."""
    her_strategy: str = "future"
    """HER: where relabelled goals come from: future (a later step of the episode), final or
    episode."""
    n_step: int = 1
    """Steps of reward in each Bellman target before it bootstraps with gamma^k (1: the one-step
    target); an episode's end inside them ends the sum, a truncation still bootstraps."""
    augment: Literal["none", "shift"] = "none"
    """Augment pixel observations in every sampled batch (obs and next_obs, for the critic's and
    the actor's losses): 'shift' is DrQ's random shift by -4..4 pixels, border replicated."""
    actor_head: Literal["shared", "own"] = "shared"
    """From pixels, what the actor reads of the critic's image encoder, which the critic's loss
    alone trains: shared, its features (convolutions and projection) detached; own, its
    convolutions detached, then the actor's own projection (linear, LayerNorm, tanh) that the
    actor's loss trains, as DrQ and SAC-AE do (the drq preset)."""

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (self.batch_size >= 1, "batch_size must be at least 1"),
            (self.utd_ratio > 0, "utd_ratio must be positive"),
            (
                not (self.her and self.num_envs > 1),
                "her works with one env; drop --num-envs or --her",
            ),
            (self.buffer_size >= 1, "buffer_size must be at least 1"),
            (self.learning_starts >= 0, "learning_starts must be 0 or more"),
            (0.0 <= self.gamma <= 1.0, "gamma must lie in [0, 1]"),
            (
                len(self.hidden) >= 1 and min(self.hidden) >= 1,
                "hidden needs at least one positive width",
            ),
            (self.precision in PRECISIONS, f"precision must be one of {', '.join(PRECISIONS)}"),
            (self.her_k >= 0, "her_k must be 0 or more"),
            (self.n_step >= 1, "n_step must be at least 1 (1 is the one-step target)"),
            (not (self.her and self.n_step > 1),
             "her relabels the goal and reward of one transition, not the n rewards of an n-step "
             "return; drop --her or --n-step"),
            (self.actor_head == "shared" or (self.pixels != "off" and not self.obs_layout),
             "--actor-head own is for --pixels frames (one image encoder); drop it"),
            (
                self.her_strategy in HerReplayBuffer.STRATEGIES,
                f"her_strategy must be one of {', '.join(HerReplayBuffer.STRATEGIES)}",
            ),
        ]

    def warnings(self) -> list[str]:
        found = super().warnings()
        if self.learning_starts >= self.steps:
            found.append(
                f"learning_starts ({self.learning_starts:,}) >= steps ({self.steps:,}): no update "
                "will happen; lower --learning-starts or raise --steps."
            )
        if self.batch_size > self.buffer_size:
            found.append(
                f"batch_size ({self.batch_size:,}) > buffer_size ({self.buffer_size:,}): every "
                "batch repeats transitions; lower --batch-size or raise --buffer-size."
            )
        return found


def tau_check(tau: float) -> tuple[bool, str]:
    """The check of a target-network ``tau`` (the algorithms with target networks declare one)."""
    return 0.0 < tau <= 1.0, "tau must lie in (0, 1]"


@dataclass
class OffPolicyAlgorithm:
    """What an algorithm's ``build`` hands the loop.

    ``agent`` holds every network (its ``state_dict`` is checkpointed); ``policy`` is the module
    evaluated, saved as the run's policy and returned (it offers ``act`` and
    ``deterministic_action``). ``explore(obs [N, obs_dim], step, noise) -> [N, A]`` (a row per
    env) and ``random_action() -> [A]`` give actions on ``[-1, 1]``; ``noise.sample(like)`` is
    the env's unit-variance exploration draws ``n_t``, a row per env
    (:mod:`helmsman.training.noise`; the loop resets each at its episode start and checkpoints it),
    for an algorithm to scale. ``update(batch, index)`` takes one gradient step (``index`` counts
    updates from 0, for delayed updates: an update reads it only modulo its config's
    ``policy_delay``, which lets ``--compile`` pass that alone) and returns its metrics as 0-d
    tensors.
    """

    agent: nn.Module
    policy: nn.Module
    optimizers: Any
    explore: Callable[[torch.Tensor, int, NoiseBank], torch.Tensor]
    update: Callable[[Batch, int], Metrics]
    random_action: Callable[[], torch.Tensor] | None = None
    traceable_update: Callable[[Batch, int], Metrics] | None = None
    """The same update with functional gradient steps (``torch.func`` gradients, Adam on the
    optimizers' own state: :class:`~helmsman.training.update.FunctionalSteps`), which dynamo traces
    whole; ``--compile`` compiles it instead of ``update`` where an algorithm offers it."""
    carry: MemoryCarry | None = None
    """A recurrent policy's memory, carried per env while acting: the loop reads each step's
    observations through it (``explore`` then gets its features), stores its state with each
    transition in a :class:`~helmsman.core.sequence_replay.SequenceReplayBuffer` and
    checkpoints it (:mod:`helmsman.training.recurrent_replay`)."""

    @classmethod
    def from_definition(
        cls,
        agent: nn.Module,
        policy: nn.Module,
        optimizers: Any,
        explore: Callable[[torch.Tensor, int, NoiseBank], torch.Tensor],
        definition: UpdateDefinition,
        cfg: OffPolicyConfig,
        random_action: Callable[[], torch.Tensor] | None = None,
    ) -> OffPolicyAlgorithm:
        """The algorithm whose eager and traceable updates are both made from ``definition``."""
        # A pixel run's actor shares the critic's encoder, which the functional steps (one
        # module, one optimizer) cannot express (nor can a multi-input run's shared encoders):
        # there --compile compiles the eager update itself, its optimizer steps included
        # (dynamo breaks the graph around them; the convolutions dominate either way).
        eager = definition.update(optimizers, cfg)
        shared = cfg.pixels != "off" or input_layout(cfg) is not None
        traceable = eager if shared else definition.update(optimizers, cfg, functional=True)
        return cls(agent, policy, optimizers, explore, eager, random_action, traceable)


def update_period(cfg: OffPolicyConfig) -> int:
    """Updates after which an update's work repeats: the least common multiple of the policy
    delay and the target interval (1 without either). The compiled update sees its index modulo
    this, so it makes one graph per index value below it."""
    return math.lcm(getattr(cfg, "policy_delay", 1), getattr(cfg, "target_every", 1))


def compiled_update(
    algo: OffPolicyAlgorithm, cfg: OffPolicyConfig, device: torch.device
) -> Callable[[Batch, int], Any]:
    """What ``--compile`` runs: the algorithm's traceable update where it has one, else its eager
    one, compiled with the update index taken modulo :func:`update_period`."""
    update = algo.traceable_update or algo.update
    return compile_update(update, device, update_period(cfg))


def session_update(session: Session, spec: Any, algo: OffPolicyAlgorithm, dims: tuple,
                   precision: Any, ckpt: dict | None) -> tuple[Callable[[Batch, int], Any], dict]:
    """The update this session runs and the decision the checkpoint keeps: ``cfg.compile``
    forced either way, or auto's (:func:`helmsman.training.compile_auto.choose`), decided here
    once, before any update, from the updates left and this machine's costs."""
    cfg, device = session.cfg, session.device
    left = updates_due(cfg.steps, cfg) - updates_due(session.step, cfg)
    key = auto.record_key(spec.name, cfg, dims[0], dims[1], device)
    probes: list[Callable[[int], Any]] = []
    measured: list[float] = []

    def probe() -> auto.Costs:
        probes.append(eager_probe(spec, cfg, dims, device, precision))
        costs = auto.costs_from(auto.median_time(probes[0], device), auto.read_record(key))
        measured.append(costs.eager_s)
        return costs

    recorded = ckpt.get("compile") if ckpt is not None else None
    if cfg.compile == "auto" and algo.traceable_update is None:
        decision = auto.Decision(False, f"eager: {spec.name} has no traceable update", left)
    else:
        decision = auto.choose(cfg, left, recorded, probe)
    if cfg.compile == "auto":
        auto.note(decision, session.run, cfg.steps)
    if not decision.compile:
        return algo.update, decision.entry(cfg.steps)
    if not probes and algo.traceable_update is not None:  # forced or resumed: pair the record too
        try:
            probes.append(eager_probe(spec, cfg, dims, device, precision))
        except Exception:  # the record then falls back to the probe's or the default speed-up
            pass
    eager_once = (lambda i, p=probes[0]: auto.timed(p, i, device)) if probes else None
    update = auto.Recorder(compiled_update(algo, cfg, device), update_period(cfg),
                           key, measured[0] if measured else None, device, eager_once)
    return update, decision.entry(cfg.steps)


def eager_probe(spec: Any, cfg: OffPolicyConfig, dims: tuple, device: torch.device,
                precision: Any) -> Callable[[int], Any]:
    """``update(i)``: one eager update of a copy of the algorithm on a synthetic batch, built and
    run under a forked RNG, so the run's networks, optimizers and random streams are not
    touched (what auto times before deciding, and pairs with the compiled record)."""
    obs_dim, action_dim, low, high = dims
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        copy = spec.build(cfg, obs_dim, action_dim, low, high, device)
        b = cfg.batch_size
        fields = [torch.randn(b, obs_dim), torch.rand(b, action_dim) * 2 - 1, torch.randn(b),
                  torch.randn(b, obs_dim), torch.zeros(b), torch.zeros(b)]
        if cfg.n_step > 1:
            discount = torch.full((b,), cfg.gamma, device=device)
            batch: Any = NStepBatch._make([*(f.to(device) for f in fields), discount])
        else:
            batch = Batch(*(f.to(device) for f in fields))

    def update(index: int) -> Any:
        with torch.random.fork_rng(devices=devices), autocast(precision, device):
            return copy.update(batch, index)

    return update


def note_precision(cfg: OffPolicyConfig, precision: str, widths: list[int],
                   session: Session) -> None:
    """Say once, at a fresh run's start, when ``--precision auto`` chose bfloat16 products (the
    one case where the CPU a run lands on changes its arithmetic)."""
    if cfg.precision == "auto" and precision == "bf16" and not session.resuming:
        why = "image convolutions" if has_images(cfg) else f"{max(widths)}-wide layers"
        print(f"note: precision auto: bfloat16 products ({why} on hardware with bfloat16 "
              "units); --precision float32 keeps float32.", file=sys.stderr)


def make_buffer(
    cfg: Any, env: Any, obs_dim: int, action_dim: int, device: Any,
    carry: MemoryCarry | None = None,
) -> ReplayBuffer | MultiInputReplayBuffer:
    """The run's replay buffer: with a recurrent policy's ``carry`` one of runs of steps with
    the memory's states; with ``cfg.n_step`` > 1 one that samples n-step returns
    (:class:`~helmsman.core.nstep.NStepReplayBuffer`); with ``cfg.her``, a
    :class:`HerReplayBuffer` over the goals of ``env``'s Dict observation (one sentence when the
    env is not goal-conditioned). Frames (``--pixels``, image keys) are stored once, as ``uint8``:
    a multi-input layout's vector keys go in one of those buffers, its image keys beside them."""
    if carry is not None:  # runs of steps with the memory's states (recurrent SAC)
        return SequenceReplayBuffer(cfg.buffer_size, obs_dim, action_dim, carry.state.shape[-1],
                                    cfg.seq_len, cfg.burn_in, cfg.num_envs, device)
    inputs = input_layout(cfg)
    if inputs is not None:  # each image key's uint8 frames once; HER or n-step on the vector keys
        width = sum(k.size for k in inputs.keys if k.kind == "vector")
        vectors = (HerReplayBuffer(cfg.buffer_size, width, action_dim,
                                   her_spec(cfg, env, inputs), device) if cfg.her
                   else NStepReplayBuffer(cfg.buffer_size, width, action_dim, cfg.n_step,
                                          cfg.gamma, cfg.num_envs, device) if cfg.n_step > 1
                   else None)
        return MultiInputReplayBuffer(cfg.buffer_size, inputs, action_dim, device, vectors)
    shape = frame_shape(cfg)
    if shape is not None and cfg.n_step > 1:  # n-step returns over frames stored once
        return NStepFrameReplayBuffer(cfg.buffer_size, shape, action_dim, cfg.n_step, cfg.gamma,
                                      cfg.num_envs, device)
    if shape is not None:  # uint8 frames, each stored once
        return FrameReplayBuffer(cfg.buffer_size, shape, action_dim, device)
    if cfg.n_step > 1:
        return NStepReplayBuffer(cfg.buffer_size, obs_dim, action_dim, cfg.n_step, cfg.gamma,
                                 cfg.num_envs, device)
    if not cfg.her:
        return ReplayBuffer(cfg.buffer_size, obs_dim, action_dim, device)
    return HerReplayBuffer(cfg.buffer_size, obs_dim, action_dim, her_spec(cfg, env), device)


def her_spec(cfg: OffPolicyConfig, env: Any, inputs: Any = None) -> HerSpec:
    """What ``--her`` relabels in ``env``'s flattened Dict observation: its goals' entries (among
    the vector keys alone for a multi-input layout ``inputs``) and its ``compute_reward``; one
    sentence when the env is not goal-conditioned."""
    layout = dict_layout(env)
    if layout is None or not layout.is_goal_env:
        raise HelmsmanError(
            f"--her needs a goal-conditioned env (a Dict observation with achieved_goal and "
            f"desired_goal, and compute_reward), but {cfg.env or 'this env'} has "
            f"{env.observation_space}; drop --her or use a goal env."
        )
    achieved, desired = (layout.layout[k] if inputs is None else inputs.vector_part(k)
                         for k in ("achieved_goal", "desired_goal"))
    return HerSpec(achieved, desired, layout.compute_reward, cfg.her_k, cfg.her_strategy)


def obs_normalizer(cfg: OffPolicyConfig, name: str, policy: nn.Module) -> ObsNormalizer | None:
    """The policy's observation normalizer when ``cfg.norm_obs`` (the collector updates it, the
    loop applies it: :class:`~helmsman.training.collector.RawObservations`)."""
    if not cfg.norm_obs:
        return None
    norm = getattr(policy, "obs_norm", None)
    if not isinstance(norm, ObsNormalizer):
        raise HelmsmanError(f"{name} does not normalize observations; drop --norm-obs.")
    return norm


@dataclass
class Explorer:
    """How the loop acts: ``learning_starts`` env steps of the algorithm's random actions (uniform
    on ``[-1, 1]^A`` without one), then its ``explore`` with the exploration noise; actions on
    ``[-1, 1]^A``, a row per env, and ``c + s * a`` (clipped to the bounds) for the env."""

    algo: OffPolicyAlgorithm
    view: RawObservations
    noise: NoiseBank
    learning_starts: int
    low: np.ndarray
    high: np.ndarray

    def __post_init__(self) -> None:
        self.loc, self.scale = (self.high + self.low) / 2.0, (self.high - self.low) / 2.0

    def __call__(self, obs: np.ndarray, step: int) -> tuple[torch.Tensor, np.ndarray]:
        """``(action: [N, A] on [-1, 1], env action: [N, A])`` at ``obs: [N, obs_dim]`` (raw)."""
        carry = self.algo.carry
        seen = None if carry is None else carry.read(self.view.policy_input(obs))  # every step
        if step < self.learning_starts:
            action = torch.stack([self.random_action() for _ in range(len(obs))])
        else:
            with torch.no_grad():
                x = self.view.policy_input(obs) if seen is None else seen
                action = self.algo.explore(x, step, self.noise).cpu()
        env_action = self.loc + self.scale * action.numpy().astype(np.float64)
        return action, np.clip(env_action, self.low, self.high)

    def stored(self, i: int) -> dict[str, Any]:
        """What the buffer keeps with env ``i``'s transition besides it: a recurrent policy's
        memory state and episode-start flag, nothing otherwise."""
        return {} if self.algo.carry is None else self.algo.carry.stored(i)

    def random_action(self) -> torch.Tensor:
        """``[A]``: the algorithm's random action, else uniform on ``[-1, 1]^A``."""
        if self.algo.random_action is not None:
            return self.algo.random_action()
        return torch.rand(len(self.low)) * 2.0 - 1.0


def memory_state(algo: OffPolicyAlgorithm) -> dict[str, Any]:
    """The checkpoint's entry of a recurrent policy's carried memory (none without one)."""
    return {} if algo.carry is None else {"memory": algo.carry.state_dict()}


def fresh_episodes(buffer: Any, algo: OffPolicyAlgorithm) -> None:
    """A resume into fresh episodes: the buffer's running episodes end there, and a recurrent
    policy's memory starts every env from zero."""
    buffer.cut_episode()
    if algo.carry is not None:
        algo.carry.fresh()


def updates_due(step: int, cfg: OffPolicyConfig) -> int:
    """Gradient updates owed after ``step`` env transitions: ``utd_ratio`` per transition from
    ``learning_starts`` on (floored, so a fractional ratio spreads them evenly)."""
    if step < cfg.learning_starts:
        return 0
    return math.floor((step - max(cfg.learning_starts, 1) + 1) * cfg.utd_ratio + 1e-9)


def train(cfg: OffPolicyConfig, spec: Any, resume: bool = False, stop_at: int | None = None,
          **options: Any) -> TrainResult:
    """Train ``spec``'s algorithm as ``cfg`` says (see :meth:`AlgorithmSpec.train`); ``options``
    holds :class:`~helmsman.training.lifecycle.Session`'s options."""
    with Session(cfg, spec.name, resume, stop_at, **options) as session:
        cfg, device, N = session.cfg, session.device, session.cfg.num_envs
        obs_dim, action_dim, low, high = session.open_env()
        cfg = session.cfg  # with the env's multi-input layout, where it has one
        algo = spec.build(cfg, obs_dim, action_dim, low, high, device)
        session.attach(algo.agent, algo.optimizers, algo.policy)
        rates = LearningRates(algo.optimizers, cfg.lr_schedule)  # before a resume loads them
        widths = [w for name in ("hidden", "critic_hidden") for w in getattr(cfg, name, ())]
        precision = resolve_precision(cfg.precision, device, widths, has_images(cfg))
        probe = session.eval_env  # the env's goal layout and time limit (HER, noise): the same env
        buffer = make_buffer(cfg, probe, obs_dim, action_dim, device, algo.carry)
        noise = noise_bank(cfg, action_dim, getattr(probe.spec, "max_episode_steps", None))
        view = RawObservations(obs_normalizer(cfg, spec.name, algo.policy), device)
        envs = Collector(session, view, noise,
                         lambda: ({"buffer": buffer.state_dict(), "compile": decided,
                                  "precision": precision, **memory_state(algo)}, {}))
        explore = Explorer(algo, view, noise, cfg.learning_starts, low, high)

        ckpt = session.restore()
        if ckpt is not None:
            buffer.load_state_dict(ckpt["buffer"])
            precision = ckpt.get("precision", precision)  # a resume does the run's arithmetic
            if algo.carry is not None:
                algo.carry.load_state_dict(ckpt["memory"])
        note_precision(cfg, precision, widths, session)
        envs.start(ckpt, on_fresh=lambda _obs: fresh_episodes(buffer, algo))  # HER's close
        session.begin()
        update, decided = session_update(session, spec, algo, (obs_dim, action_dim, low, high),
                                         precision, ckpt)
        while session.running():
            # COLLECT: a transition per env
            action, env_action = explore(envs.obs, session.step)
            step = envs.step(env_action)
            for i in range(N):
                buffer.add(step.obs[i], action[i], step.reward[i], step.next_obs[i],
                           step.terminated[i], step.truncated[i], **explore.stored(i))
            if algo.carry is not None:
                algo.carry.after(step.ended)
            if session.rollout_hooks:  # the callbacks' on_rollout_end, when one has it
                session.rollout_end(step_stats(step))

            # UPDATE: utd_ratio per transition, counted over all envs
            rates.apply(remaining(session.step - N, cfg.steps))  # the steps before this one's
            for index in range(updates_due(session.step - N, cfg), updates_due(session.step, cfg)):
                batch = view.batch(buffer.sample(cfg.batch_size))  # raw obs, normalized here
                batch = augment_batch(batch, cfg)  # --augment shift: DrQ's random shift
                with autocast(precision, device):
                    session.acc.add(update(batch, index))

            session.periodic(envs.snapshot)
        session.finish(envs.snapshot)
    return session.result()
