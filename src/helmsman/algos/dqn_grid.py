"""DQN over a grid of discretized actions: the baseline the seed argues against.

Each of the ``m`` action dimensions is cut into ``K`` evenly spaced values on ``[-1, 1]`` (mapped
onto the env's bounds when acting); the Q network has one output per joint action, ``K^m`` of
them, and the policy is their argmax. ``K = 3`` is the seed's gamepad: hard left, centre, hard
right. The count grows exponentially, so it is computed before anything is built and a grid too
large to evaluate is refused with the memory and arithmetic one argmax would need (the seed's
7-joint arm with 10 bins: 10^7 Q-values a step).

Learning is Double DQN (van Hasselt et al. 2016, arXiv 1509.06461): the online network picks the
next action, the Polyak-averaged target network scores it; Huber loss; epsilon-greedy exploration
annealed linearly from ``epsilon_start`` to ``epsilon_end`` over ``exploration_fraction`` of the
run. Transitions are stored with the continuous grid value of the action (the shared replay
buffer stays continuous); the index is recovered exactly from it.

``--factorized`` replaces the joint head by one head per action dimension, as in decoupled
Q-networks (DecQN: Seyde et al. 2023, "Solving Continuous Control via Q-learning", arXiv
2210.12566), so that ``K^m`` outputs become ``K·m``. The network gives per-dimension utilities
``Q_d(s, k)`` (``[B, m, K]``) and the joint value is their mean over dimensions,
``Q(s, a) = (1/m) sum_d Q_d(s, a_d)``. That mean decomposes over dimensions, so the greedy joint
action is the per-dimension argmax (``K·m`` comparisons, not ``K^m``), and the Double-DQN target
picks each dimension's argmax with the online network and scores it with the target network,
averaged over dimensions: one scalar TD target per transition, the Huber loss on the mean, the
rest of the update unchanged. The mean (DecQN's choice) rather than BDQ's per-branch targets
(Tavakoli et al. 2018, arXiv 1711.08946, where each branch regresses its own ``Q_d(s, a_d)`` on
the shared target): with one TD error on the mean each utility only has to carry its share of the
joint value and the dimensions learn their coordination through that one error, while a
per-branch regression asks every utility to be the whole return on its own; and the mean, unlike
the sum, keeps ``Q`` on the scale of the return whatever ``m``, so the learning rate and the Huber
threshold mean the same at every action dimension. Exploration stays random per joint action
(each dimension an independent uniform bin, which is the uniform joint action).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from helmsman.core.buffers import Batch, continuation
from helmsman.core.nets import (
    EncoderFactory,
    NetSpec,
    as_spec,
    numpy_policy_call,
    register_action_bounds,
    to_bounds,
)
from helmsman.core.optim import Optimizers, make_adam, polyak_
from helmsman.errors import HelmsmanError
from helmsman.training.networks import network
from helmsman.training.noise import NoiseBank
from helmsman.training.offpolicy import OffPolicyAlgorithm, OffPolicyConfig, tau_check
from helmsman.training.registry import AlgorithmSpec
from helmsman.training.update import Metrics, Steps, UpdateDefinition, metrics

# Arithmetic rate assumed by the refusal message's time estimate: what two cores of this class
# reach on large float32 matrix products (benchmarks/RESULTS.md measures what they reach at best).
ASSUMED_FLOPS = 100e9


@dataclass(frozen=True)
class DQNGridConfig(OffPolicyConfig):
    """DQN over K bins per action dimension: every field is a flag of ``helmsman train
    dqn-grid``."""

    label = "DQN-grid"
    has_actor = False

    tau: float = 0.005
    """Polyak step of the target network towards the online one (1 = hard copy)."""

    bins: int = 3
    """Values per action dimension (K), evenly spaced from low to high; K^m joint actions."""
    max_actions: int = 65_536
    """Refuse grids with more joint actions than this (K^m Q-values per step and per sample)."""
    lr: float = 3e-4
    """Adam learning rate of the Q network."""
    epsilon_start: float = 1.0
    """Exploration rate when learning starts."""
    epsilon_end: float = 0.05
    """Exploration rate after the annealing."""
    exploration_fraction: float = 0.1
    """Share of the run over which epsilon anneals linearly."""
    double_q: bool = True
    """Double DQN: the online network picks the next action, the target network scores it."""
    factorized: bool = False
    """One Q head per action dimension (DecQN): K·m outputs instead of K^m, the joint value is the
    mean of the per-dimension utilities and the greedy action their per-dimension argmax."""

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            tau_check(self.tau),
            (self.bins >= 2, "bins must be at least 2"),
            (self.max_actions >= 1, "max_actions must be at least 1"),
            (self.lr > 0, "lr must be positive"),
            (
                0.0 <= self.epsilon_end <= 1.0 and 0.0 <= self.epsilon_start <= 1.0,
                "epsilons must lie in [0, 1]",
            ),
            (0.0 <= self.exploration_fraction <= 1.0, "exploration_fraction must lie in [0, 1]"),
        ]


PRESETS: dict[str, dict[str, Any]] = {
    # The same budget-friendly Pendulum settings as SAC's and TD3's presets.
    "pendulum": dict(lr=1e-3, learning_starts=1_000, eval_every=1_000, buffer_size=100_000,
                     checkpoint_every=10_000),
    "mujoco": dict(learning_starts=10_000),
}


# -- the grid
# ---------------------------------------------------------------------------------------
def _gib(n_bytes: float) -> str:
    return f"{n_bytes / 2**30:,.1f} GiB" if n_bytes >= 2**30 else f"{n_bytes / 2**20:,.1f} MiB"


def _duration(seconds: float) -> str:
    for unit, size in (("h", 3600.0), ("min", 60.0), ("s", 1.0)):
        if seconds >= size:
            return f"{seconds / size:,.1f} {unit}"
    return f"{seconds * 1e3:,.2f} ms"


def check_grid(
    bins: int, action_dim: int, hidden_last: int, batch_size: int, max_actions: int, env_id: str
) -> int:
    """The joint action count ``K^m``, or a :class:`HelmsmanError` when it exceeds ``max_actions``.

    The message gives what the grid would cost: the Q head's weights, the Q-values of one argmax,
    and the time of one argmax and of one update at :data:`ASSUMED_FLOPS`.
    """
    n = bins**action_dim  # exact integer: no float overflow for huge grids
    if n <= max_actions:
        return n
    head_bytes = 4.0 * hidden_last * n  # float32 weights of the last layer alone
    argmax_flops = 2.0 * hidden_last * n  # one observation through the head
    # An update: online Q(s), online and target Q(s') for the batch, then backward (~2x forward).
    update_flops = argmax_flops * batch_size * 5
    raise HelmsmanError(
        f"dqn-grid with {bins} bins on each of {env_id}'s {action_dim} action dimensions is "
        f"{bins}^{action_dim} = {n:,} discrete actions: the Q head alone holds {_gib(head_bytes)} "
        f"of float32 weights, one greedy action evaluates {n:,} Q-values ({_gib(4.0 * n)}, about "
        f"{_duration(argmax_flops / ASSUMED_FLOPS)} at {ASSUMED_FLOPS / 1e9:.0f} GFLOP/s) and one "
        f"batch-{batch_size} update about {_duration(update_flops / ASSUMED_FLOPS)}; lower --bins "
        f"(the limit is --max-actions {max_actions:,}), add --factorized (one Q head per "
        f"dimension: {bins}x{action_dim} = {bins * action_dim:,} outputs) or use a continuous "
        f"policy (sac, td3)."
    )


def check_factorized(bins: int, action_dim: int, max_actions: int, env_id: str) -> int:
    """The factorized head's output count ``K·m``, or a :class:`HelmsmanError` when it exceeds
    ``max_actions`` (``K^m`` does not apply: no joint action is ever enumerated)."""
    n = bins * action_dim
    if n <= max_actions:
        return n
    raise HelmsmanError(
        f"dqn-grid --factorized with {bins} bins on each of {env_id}'s {action_dim} action "
        f"dimensions has {bins}x{action_dim} = {n:,} Q outputs, more than --max-actions "
        f"{max_actions:,}; lower --bins or raise --max-actions."
    )


class BinQPolicy(nn.Module):
    """What the joint and the factorized Q policies share: bins on ``[-1, 1]`` mapped onto the
    env's bounds, the greedy action from the argmax of the last axis, epsilon-greedy acting.

    A subclass gives ``forward`` (the Q outputs, argmax over the last axis), ``index_of`` and
    ``unit_of`` (stored actions to argmax indices and back) and ``random_units`` and
    ``random_action`` (uniform joint actions, batched on a device or one on the CPU).
    """

    action_loc: torch.Tensor  # buffers (register_action_bounds), for the type checker
    action_scale: torch.Tensor
    action_low: torch.Tensor
    action_high: torch.Tensor
    bins: int
    action_dim: int

    def index_of(self, action_unit: torch.Tensor) -> torch.Tensor:
        """The argmax indices of grid actions ``[B, m]`` on ``[-1, 1]``."""
        raise NotImplementedError

    def unit_of(self, index: torch.Tensor) -> torch.Tensor:
        """Argmax indices to actions ``[B, m]`` on ``[-1, 1]``."""
        raise NotImplementedError

    def random_units(self, n: int, device: torch.device) -> torch.Tensor:
        """``n`` uniform joint actions ``[n, m]`` on ``[-1, 1]``, drawn on ``device``."""
        raise NotImplementedError

    def random_action(self) -> torch.Tensor:
        """One uniform joint action ``[m]`` on ``[-1, 1]``, on the CPU (warm-up, exploration)."""
        raise NotImplementedError

    def to_env(self, action_unit: torch.Tensor) -> torch.Tensor:
        return to_bounds(self, action_unit)

    def greedy(self, obs: torch.Tensor) -> torch.Tensor:
        """The argmax grid action on ``[-1, 1]``: ``[B, m]``."""
        return self.unit_of(self(obs).argmax(-1))

    def deterministic_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The greedy action in env units: ``[B, obs_dim] -> [B, m]``."""
        return self.to_env(self.greedy(obs))

    def act(self, obs: np.ndarray, deterministic: bool = True, epsilon: float = 0.05) -> np.ndarray:
        """Greedy action(s) in env units; ``deterministic=False`` is epsilon-greedy."""

        def action(obs_t: torch.Tensor) -> torch.Tensor:
            unit = self.greedy(obs_t)
            if not deterministic:
                rand = self.random_units(len(unit), unit.device)
                explore = torch.rand(len(unit), 1, device=unit.device) < epsilon
                unit = torch.where(explore, rand, unit)
            return self.to_env(unit)

        return numpy_policy_call(obs, self.action_loc.device, action)


class GridQPolicy(BinQPolicy):
    """``Q(obs: [B, obs_dim]) -> [B, K^m]`` and the greedy grid action in env units.

    ``grid: [K^m, m]`` lists every joint action on ``[-1, 1]`` in row-major order (the last
    dimension varies fastest), so action ``j`` has per-dimension indices ``j``'s base-K digits.
    """

    grid: torch.Tensor  # buffers (register_buffer), for the type checker
    place: torch.Tensor

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 net: NetSpec | Sequence[int], bins: int) -> None:
        super().__init__()
        self.bins, self.action_dim = bins, action_dim
        self.q = as_spec(net, NetSpec()).body(obs_dim, bins**action_dim)
        values = torch.linspace(-1.0, 1.0, bins)
        mesh = torch.meshgrid(*([values] * action_dim), indexing="ij")
        self.register_buffer("grid", torch.stack([m.reshape(-1) for m in mesh], dim=-1))  # [K^m, m]
        digit_weights = bins ** torch.arange(action_dim - 1, -1, -1)  # [m]
        self.register_buffer("place", digit_weights)
        register_action_bounds(self, low, high)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.q(obs).float()  # float32 under bf16 autocast

    def index_of(self, action_unit: torch.Tensor) -> torch.Tensor:
        """The joint index ``[B]`` of grid actions ``[B, m]`` on ``[-1, 1]`` (rounding to the
        nearest bin)."""
        digits = torch.round((action_unit + 1.0) * 0.5 * (self.bins - 1)).long()
        digits = digits.clamp(0, self.bins - 1)
        return (digits * self.place).sum(-1)

    def unit_of(self, index: torch.Tensor) -> torch.Tensor:
        return self.grid[index]

    def random_units(self, n: int, device: torch.device) -> torch.Tensor:
        return self.grid[torch.randint(len(self.grid), (n,), device=device)]

    def random_action(self) -> torch.Tensor:
        return self.grid[torch.randint(len(self.grid), ())].cpu()


class FactorizedQPolicy(BinQPolicy):
    """``Q(obs: [B, obs_dim]) -> [B, m, K]``: per-dimension utilities (DecQN), ``K·m`` outputs.

    The joint value of ``a`` with bin indices ``k_d`` is ``mean_d Q[:, d, k_d]`` (see the module
    docstring), so the greedy action takes each dimension's argmax and no ``K^m`` grid is built:
    ``values: [K]`` holds the bins on ``[-1, 1]``, shared by every dimension.
    """

    values: torch.Tensor  # buffer (register_buffer), for the type checker

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 net: NetSpec | Sequence[int], bins: int) -> None:
        super().__init__()
        self.bins, self.action_dim = bins, action_dim
        self.q = as_spec(net, NetSpec()).body(obs_dim, bins * action_dim)
        self.register_buffer("values", torch.linspace(-1.0, 1.0, bins))  # [K]
        register_action_bounds(self, low, high)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # dimension d's K utilities are contiguous; float32 under bf16 autocast
        return self.q(obs).float().unflatten(-1, (self.action_dim, self.bins))  # [B, m, K]

    def index_of(self, action_unit: torch.Tensor) -> torch.Tensor:
        """The per-dimension bin indices ``[B, m]`` of grid actions ``[B, m]`` on ``[-1, 1]``
        (rounding to the nearest bin)."""
        digits = torch.round((action_unit + 1.0) * 0.5 * (self.bins - 1)).long()
        return digits.clamp(0, self.bins - 1)

    def unit_of(self, index: torch.Tensor) -> torch.Tensor:
        return self.values[index]

    def random_units(self, n: int, device: torch.device) -> torch.Tensor:
        return self.values[torch.randint(self.bins, (n, self.action_dim), device=device)]

    def random_action(self) -> torch.Tensor:
        return self.values.cpu()[torch.randint(self.bins, (self.action_dim,))]


def make_policy(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                cfg: DQNGridConfig, encoder: EncoderFactory | None = None) -> BinQPolicy:
    """The Q network over ``hidden`` ReLU layers (what a checkpoint's weights load into): the
    joint ``K^m`` head, or one head per dimension with ``factorized``."""
    net = network(cfg, "critic", encoder)
    kind = FactorizedQPolicy if cfg.factorized else GridQPolicy
    return kind(obs_dim, action_dim, low, high, net, cfg.bins)


class DQNAgent(nn.Module):
    """The Q network and its target; ``encoder`` builds their observation encoders (None: flat
    observations)."""

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 cfg: DQNGridConfig, encoder: EncoderFactory | None = None) -> None:
        super().__init__()
        self.policy = make_policy(obs_dim, action_dim, low, high, cfg, encoder)
        self.target = make_policy(obs_dim, action_dim, low, high, cfg, encoder)
        self.target.load_state_dict(self.policy.state_dict())
        self.target.requires_grad_(False)


# -- loss -----------------------------------------------------------------------------------------
class QLoss(NamedTuple):
    """The Q network's Huber loss and the mean of its estimates."""

    loss: torch.Tensor
    q_mean: torch.Tensor

    def metrics(self) -> Metrics:
        return {"train/q_loss": self.loss, "train/q_mean": self.q_mean}


def value_at(q: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """The joint value ``[B]`` of the actions ``index`` picks on the last axis of ``q``.

    Joint head: ``q: [B, K^m]``, ``index: [B]``, the picked entry. Factorized head:
    ``q: [B, m, K]``, ``index: [B, m]``, the mean over dimensions of the picked utilities (DecQN).
    """
    picked = q.gather(-1, index.unsqueeze(-1)).squeeze(-1)  # [B] or [B, m]
    return picked.mean(-1) if picked.ndim > 1 else picked


def q_loss(agent: DQNAgent, batch: Batch, cfg: DQNGridConfig) -> QLoss:
    """Huber loss between ``Q(s, a)`` and the (Double) DQN target (per dimension when
    factorized: the online argmax of each dimension, scored by the target net, averaged)."""
    with torch.no_grad():
        next_q_target = agent.target(batch.next_obs)  # [B, K^m] or [B, m, K]
        chooser = agent.policy(batch.next_obs) if cfg.double_q else next_q_target
        next_q = value_at(next_q_target, chooser.argmax(-1))
        # Truncated transitions bootstrap: only `terminated` zeroes the continuation.
        target = batch.reward + continuation(batch, cfg.gamma) * next_q
    taken = agent.policy.index_of(batch.action)  # [B] or [B, m]
    q = value_at(agent.policy(batch.obs), taken)
    loss = nn.functional.smooth_l1_loss(q, target)
    return QLoss(loss, q.detach().mean())


def epsilon_at(step: int, cfg: DQNGridConfig) -> float:
    """Linear annealing from ``epsilon_start`` (at ``learning_starts``) to ``epsilon_end``."""
    span = max(1.0, cfg.exploration_fraction * cfg.steps)
    frac = min(1.0, max(0.0, step - cfg.learning_starts) / span)
    return cfg.epsilon_start + frac * (cfg.epsilon_end - cfg.epsilon_start)


# -- the update -----------------------------------------------------------------------------------
def update(agent: DQNAgent, cfg: DQNGridConfig, steps: Steps, batch: Batch, index: int) -> Metrics:
    """One step of the Q network, then the Polyak step of its target."""
    q = steps("q", q_loss, agent, batch, cfg)
    polyak_(agent.target, agent.policy, cfg.tau)
    return metrics(q)


# -- training -------------------------------------------------------------------------------------
def build(cfg: DQNGridConfig, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
          device: torch.device) -> OffPolicyAlgorithm:
    if cfg.factorized:
        check_factorized(cfg.bins, action_dim, cfg.max_actions, cfg.env)
    else:
        width = cfg.widths("critic")[-1]
        check_grid(cfg.bins, action_dim, width, cfg.batch_size, cfg.max_actions, cfg.env)
    agent = DQNAgent(obs_dim, action_dim, low, high, cfg).to(device)
    opt = Optimizers(q=make_adam(agent.policy.parameters(), cfg.lr))
    random_action = agent.policy.random_action

    # epsilon-greedy: no noise
    def explore(obs: torch.Tensor, step: int, noise: NoiseBank) -> torch.Tensor:
        explore_env = torch.rand(len(obs)) < epsilon_at(step, cfg)  # [N]: which envs act at random
        greedy = agent.policy.greedy(obs)  # [N, A]
        rows = zip(explore_env, greedy, strict=True)
        return torch.stack([random_action() if e else g for e, g in rows])

    definition = UpdateDefinition(partial(update, agent, cfg), {"q": agent.policy})
    return OffPolicyAlgorithm.from_definition(
        agent, agent.policy, opt, explore, definition, cfg, random_action
    )


SPEC = AlgorithmSpec(
    name="dqn-grid",
    summary=(
        "Double DQN over a K-bin action grid: the baseline the seed argues against "
        "(refuses huge K^m)"
    ),
    config=DQNGridConfig,
    loop="off-policy",
    build=build,
    make_policy=make_policy,
    presets=PRESETS,
)
