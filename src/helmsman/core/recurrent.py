"""Recurrent policies for partially observed tasks: the memory cell, the recurrent actor-critic
and the rollout cut into sequences for its update.

A partially observed env (Pendulum-v1 without its angular velocity, a sensor with lag) needs a
policy that remembers: :class:`Memory` is one LSTM or GRU cell that reads each (normalized)
observation and carries a hidden state from step to step; the policy's and the value network's
usual layers (the on-policy spec's ``--hidden`` tanh layers, their heads) read its output
instead of the observation. The actor and the critic each own one (sb3-contrib's RecurrentPPO
default: no shared memory, so the value loss does not pull on the policy's state).

The state is one tensor per env, ``[N, S]``: ``h`` for a GRU (``S = H``), the concatenation
``(h, c)`` for an LSTM (``S = 2H``), so an exported graph takes and returns one ``h``. At an
episode's first step the state is zeroed before the cell reads the observation
(:meth:`Memory.unroll` multiplies it by ``1 - episode_start``), in the rollout as in the update,
so no episode sees another's past and the gradient through time stops at episode starts.

The update (:class:`Sequences`) replays the rollout ``[T, N]`` as each env's run of
``seq_len`` consecutive steps, from the state the rollout stored at each sequence's first step.
sb3-contrib cuts the rollout at episode starts too and pads the pieces to one length, masking the
padding out of the loss; here a sequence may span an episode start and the state is reset inside
it, which gives the same loss with no padding (every step is a real one and counts once). A
rollout cut short (the run's last one) leaves a shorter tail sequence per env; those form
minibatches of their own. The stored states are the collecting policy's, so on an update's first
minibatch the recomputed log-probabilities equal the stored ones up to float32 rounding, as for
the MLP policy.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, Literal, cast

import numpy as np
import torch
from torch import nn

from helmsman.core.nets import (
    VALUE_GAIN,
    BetaActor,
    NetSpec,
    SquashedGaussianActor,
    numpy_policy_call,
    to_bounds,
)
from helmsman.core.normalize import ObsNormalizer

CellKind = Literal["lstm", "gru"]


class Memory(nn.Module):
    """One LSTM or GRU cell of ``hidden`` units over ``obs_dim`` inputs, its state ``[B, S]``
    (``S`` = :attr:`state_size`: ``2 * hidden`` for the LSTM's ``(h, c)``, ``hidden`` for the
    GRU's ``h``). PyTorch's own initialization of the cell.

    ``encoder`` (an image encoder, say, with an ``out_dim``) reads each observation before the
    cell: from pixels the memory remembers the frames' features, and :meth:`unroll` encodes a
    whole sequence's frames in one batched pass before stepping the cell through them. Without
    one the cell reads the observation itself (and the parameters are the plain cell's)."""

    def __init__(self, kind: CellKind, obs_dim: int, hidden: int,
                 encoder: nn.Module | None = None) -> None:
        super().__init__()
        self.kind, self.hidden = kind, hidden
        self.encoder = encoder
        inputs = obs_dim if encoder is None else int(cast(int, encoder.out_dim))
        self.cell: nn.LSTMCell | nn.GRUCell = (
            nn.LSTMCell(inputs, hidden) if kind == "lstm" else nn.GRUCell(inputs, hidden)
        )

    @property
    def state_size(self) -> int:
        return 2 * self.hidden if self.kind == "lstm" else self.hidden

    def initial(self, n: int, device: torch.device | None = None) -> torch.Tensor:
        """The state of ``n`` fresh episodes: zeros ``[n, S]``."""
        return torch.zeros(n, self.state_size, device=device)

    def step(self, x: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(features [B, H], next state [B, S])`` after reading ``x: [B, obs_dim]``."""
        if isinstance(self.cell, nn.LSTMCell):
            h, c = self.cell(x, tuple(state.chunk(2, dim=-1)))
            return h, torch.cat([h, c], dim=-1)
        h = self.cell(x, state)
        return h, h

    def unroll(self, x: torch.Tensor, state: torch.Tensor,
               episode_start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(features [L, B, H], state after the last step [B, S])`` over ``x: [L, B, obs_dim]``
        from ``state: [B, S]``; where ``episode_start: [L, B]`` is 1 the state is zeroed before
        the step (a product, so the gradient through time stops there too)."""
        states = self.trace(x, state, episode_start)
        return self.features(states), states[-1]

    def trace(self, x: torch.Tensor, state: torch.Tensor,
              episode_start: torch.Tensor) -> torch.Tensor:
        """The state after every step, ``[L, B, S]``, of :meth:`unroll` (whose features are
        :meth:`features` of it)."""
        if self.encoder is not None:  # every step's frames in one pass: [L, B, features]
            x = self.encoder(x.reshape(-1, x.shape[-1])).reshape(*x.shape[:2], -1)
        out = []
        for t in range(x.shape[0]):
            state = state * (1.0 - episode_start[t]).unsqueeze(-1)
            _, state = self.step(x[t], state)
            out.append(state)
        return torch.stack(out)

    def features(self, state: torch.Tensor) -> torch.Tensor:
        """The features ``[..., H]`` a state ``[..., S]`` gives the layers after the memory: the
        cell's output ``h`` (an LSTM's state is ``(h, c)``, ``h`` first)."""
        return state[..., : self.hidden]


class RecurrentPolicy(nn.Module):
    """The recurrent policy: the observation normalizer, a :class:`Memory` and an on-policy actor
    (``head``: a Gaussian or Beta policy, its trunk the ``--hidden`` layers) on the memory's
    features. The actor interface the on-policy loop and PPO's loss use (``sample``,
    ``log_prob``, ``to_env``, ``base_dist``, ...) is the head's.

    For deployment it is stateful like the env: :meth:`act` carries the state across calls (one
    per row of a batch) and :meth:`reset` starts fresh episodes, which ``evaluate`` and ``enjoy``
    call at every ``env.reset``; :meth:`step` is the same with the state explicit (what an
    exported graph computes)."""

    recurrent = True
    """Marks a policy whose actions depend on a carried state (export, evaluate)."""

    def __init__(self, obs_dim: int, memory: Memory, head: Any, norm_obs: bool) -> None:
        super().__init__()
        self.obs_norm = ObsNormalizer(obs_dim, norm_obs)
        self.memory = memory
        self.head = head
        self._state: torch.Tensor | None = None

    # -- the head's interface, for the loop and the loss -----------------------------------------
    def dist(self, features: torch.Tensor) -> Any:
        """The policy at the memory's ``features: [B, H]``."""
        return self.head.dist(features)

    def sample(self, dist: Any) -> tuple[torch.Tensor, torch.Tensor]:
        return self.head.sample(dist)

    def log_prob(self, dist: Any, sample: torch.Tensor) -> torch.Tensor:
        return self.head.log_prob(dist, sample)

    def base_dist(self, dist: Any) -> Any:
        return self.head.base_dist(dist)

    def to_unit(self, sample: torch.Tensor) -> torch.Tensor:
        return self.head.to_unit(sample)

    def to_env(self, sample: torch.Tensor) -> torch.Tensor:
        return self.head.to_env(sample)

    @property
    def action_loc(self) -> torch.Tensor:
        return self.head.action_loc

    # -- deployment ------------------------------------------------------------------------------
    def step(self, obs: torch.Tensor, state: torch.Tensor, episode_start: torch.Tensor,
             deterministic: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """``(action [B, A] in env units, next state [B, S])`` from *raw* ``obs: [B, obs_dim]``,
        the state ``[B, S]`` after the step before and ``episode_start: [B]`` (1: the state is
        zeroed first). Pure tensor code: it traces for export."""
        features, state = self.memory.unroll(self.obs_norm(obs).unsqueeze(0), state,
                                             episode_start.reshape(1, -1))
        return self._action(features[0], deterministic), state

    def _action(self, features: torch.Tensor, deterministic: bool) -> torch.Tensor:
        """The action in env units at ``features``: as the head's ``deterministic_action`` and
        ``act`` map it (the Gaussian's mean clipped or squashed, the Beta's mean), or a draw."""
        head = self.head
        if isinstance(head, SquashedGaussianActor):  # recurrent SAC: tanh(mu), or a draw
            if deterministic:
                return head.deterministic_action(features)
            return head.to_env(head.dist(features).sample()[0])
        if isinstance(head, BetaActor):
            dist = head.dist(features)
            if deterministic:
                return to_bounds(head, dist.mean)
            return head.to_env(dist.sample_latent())
        base = head.base_dist(head.dist(features))
        return head.to_env(base.mean if deterministic else base.sample())

    def reset(self) -> None:
        """Forget the carried state: the next :meth:`act` starts fresh episodes."""
        self._state = None

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """One action (or a batch, one carried state per row) in the env's units from *raw*
        observations, carrying the state from the call before; a call after :meth:`reset` (or
        with another batch size) starts fresh episodes."""

        def action(obs_t: torch.Tensor) -> torch.Tensor:
            fresh = self._state is None or self._state.shape[0] != obs_t.shape[0]
            state = self.memory.initial(obs_t.shape[0], obs_t.device) if fresh else self._state
            assert state is not None
            start = torch.full((obs_t.shape[0],), float(fresh), device=obs_t.device)
            out, self._state = self.step(obs_t, state, start, deterministic)
            return out

        return numpy_policy_call(obs, self.action_loc.device, action)


class RecurrentActorCritic(nn.Module):
    """The recurrent agent: :class:`RecurrentPolicy` and a value network with its own
    :class:`Memory` (``critic_memory``, then ``critic``: the value spec's layers to one output).
    :meth:`policy_dist` and :meth:`batch_value` read a minibatch of :class:`Sequences`."""

    def __init__(self, actor: RecurrentPolicy, critic_memory: Memory, critic_net: NetSpec) -> None:
        super().__init__()
        self.actor = actor
        self.critic_memory = critic_memory
        self.critic = critic_net.init_(critic_net.body(critic_memory.hidden, 1),
                                       last_gain=VALUE_GAIN)

    def value_step(self, obs: torch.Tensor, state: torch.Tensor,
                   episode_start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(V [N], next state [N, S])`` at normalized ``obs: [N, obs_dim]``."""
        features, state = self.critic_memory.unroll(obs.unsqueeze(0), state,
                                                    episode_start.unsqueeze(0))
        return self.critic(features[0]).squeeze(-1), state

    def policy_dist(self, mb: Sequences) -> Any:
        """The policy at every step of the minibatch's sequences (``[S * L]`` rows)."""
        return self.actor.dist(mb.features(self.actor.memory, mb.actor_state))

    def batch_value(self, mb: Sequences) -> torch.Tensor:
        """``V [S * L]`` at every step of the minibatch's sequences."""
        return self.critic(mb.features(self.critic_memory, mb.critic_state)).squeeze(-1)


# -- the update's sequences -------------------------------------------------------------------
@dataclass
class Sequences:
    """``S`` sequences of ``length`` consecutive steps of one env each. The per-step fields are
    flat ``[S * length, ...]``, sequence after sequence (the loss reads them as a
    :class:`~helmsman.training.onpolicy.RolloutBatch`'s); ``actor_state`` and ``critic_state``
    ``[S, state]`` are the memories' states before each sequence's first step."""

    length: int
    obs: torch.Tensor
    sample: torch.Tensor
    log_prob: torch.Tensor
    value: torch.Tensor
    advantage: torch.Tensor
    returns: torch.Tensor
    next_obs: torch.Tensor
    episode_start: torch.Tensor
    actor_state: torch.Tensor
    critic_state: torch.Tensor

    STATES = ("actor_state", "critic_state")

    @property
    def count(self) -> int:
        return int(self.actor_state.shape[0])

    def features(self, memory: Memory, state: torch.Tensor) -> torch.Tensor:
        """``memory``'s features ``[S * L, H]`` over the sequences from ``state: [S, S_m]``."""
        s, n = self.count, self.length
        x = self.obs.reshape(s, n, -1).transpose(0, 1)  # [L, S, obs_dim]
        start = self.episode_start.reshape(s, n).transpose(0, 1)
        features, _ = memory.unroll(x, state, start)
        return features.transpose(0, 1).reshape(s * n, -1)

    def index(self, idx: torch.Tensor) -> Sequences:
        """The sequences ``idx`` (``[k]`` indices of sequences)."""
        out: dict[str, Any] = {"length": self.length}
        for f in fields(self)[1:]:
            x = getattr(self, f.name)
            if f.name in self.STATES:
                out[f.name] = x[idx]
            else:
                x = x.reshape(self.count, self.length, *x.shape[1:])[idx]
                out[f.name] = x.reshape(-1, *x.shape[2:])
        return Sequences(**out)

    def minibatches(self, size: int) -> list[Sequences]:
        """A random partition into minibatches of ``size // length`` sequences (at least one;
        the last may hold fewer)."""
        k = max(1, size // self.length)
        perm = torch.randperm(self.count, device=self.obs.device)
        return [self.index(perm[i : i + k]) for i in range(0, self.count, k)]


def cut_sequences(rows: dict[str, torch.Tensor], start: int, length: int) -> Sequences:
    """The sequences of the rows ``[start, start + length)`` of ``rows`` (``{field: [T, N, ...]}``,
    the states ``[T // L, N, S]`` indexed by sequence), one per env."""
    out: dict[str, Any] = {"length": length}
    for name in (f.name for f in fields(Sequences)[1:]):
        x = rows[name]
        if name in Sequences.STATES:
            out[name] = x  # [N, S]: already the states at this start
            continue
        x = x[start : start + length].transpose(0, 1)  # [N, L, ...]
        out[name] = x.reshape(-1, *x.shape[2:])
    return Sequences(**out)


@dataclass
class SequenceRollout:
    """A rollout's sequences for PPO's update: ``full`` ones of ``seq_len`` steps and, when the
    rollout stopped short of a multiple of ``seq_len`` rows, one ``tail`` sequence per env. Its
    flat fields (for the rollout's statistics) are every step once."""

    full: Sequences | None
    tail: Sequences | None

    def _parts(self) -> list[Sequences]:
        return [p for p in (self.full, self.tail) if p is not None]

    def _flat(self, name: str) -> torch.Tensor:
        return torch.cat([getattr(p, name) for p in self._parts()])

    @property
    def obs(self) -> torch.Tensor:
        return self._flat("obs")

    @property
    def value(self) -> torch.Tensor:
        return self._flat("value")

    @property
    def advantage(self) -> torch.Tensor:
        return self._flat("advantage")

    @property
    def returns(self) -> torch.Tensor:
        return self._flat("returns")

    def minibatches(self, size: int) -> list[Sequences]:
        """The full sequences' minibatches (:meth:`Sequences.minibatches`), then the tail's."""
        out: list[Sequences] = []
        for part in self._parts():
            out += part.minibatches(size)
        return out


def sequence_rollout(rows: dict[str, torch.Tensor], states: Callable[[int], dict[str, Any]],
                     seq_len: int) -> SequenceRollout:
    """The :class:`SequenceRollout` of a rollout's rows ``{field: [T, N, ...]}`` (advantages and
    returns among them); ``states(k)`` gives the memories' states ``{name: [N, S]}`` stored at
    row ``k * seq_len``."""
    t = int(rows["obs"].shape[0])
    n_full, rest = divmod(t, seq_len)
    full = tail = None
    if n_full:
        parts = [cut_sequences({**rows, **states(k)}, k * seq_len, seq_len)
                 for k in range(n_full)]
        full = Sequences(seq_len, **{
            f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(Sequences)[1:]
        })
    if rest:
        tail = cut_sequences({**rows, **states(n_full)}, n_full * seq_len, rest)
    return SequenceRollout(full, tail)
