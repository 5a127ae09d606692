"""Recurrent PPO in the on-policy loop: the config fields (``--recurrent``, ``--recurrent-hidden``,
``--seq-len``), the agent they build, and the rollout that carries the memories' states.

The networks and the update's sequences are :mod:`helmsman.core.recurrent`'s. Here the
:class:`RecurrentRollout` does what the loop's :class:`~helmsman.training.onpolicy.Rollout` does
and carries, per env, the policy's and the value network's states from step to step, zeroed at
each episode's first step: ``V(true final obs)`` at an episode's end reads the state the episode
reached, the bootstrap ``V`` after the rollout's last row the state the next rollout starts from.
It stores each sequence's first state (the update replays the sequences from them) and the
episode-start flags, and puts the states and flags in the checkpoint, so a run cut and resumed
mid-rollout equals an uninterrupted one; a resume into fresh episodes zeroes them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Literal, cast

import numpy as np
import torch
from torch import nn

from helmsman.core.recurrent import (
    CellKind,
    Memory,
    RecurrentActorCritic,
    RecurrentPolicy,
    SequenceRollout,
    sequence_rollout,
)
from helmsman.training.collector import Transitions
from helmsman.training.config import RunSettings
from helmsman.training.onpolicy import (
    OnPolicyConfig,
    Rollout,
    Targets,
    cut_rollout,
    make_actor,
    network_spec,
    rollout_batch,
)
from helmsman.training.pixels import pixel_encoder

Recurrence = Literal["none", "lstm", "gru"]


@dataclass(frozen=True)
class RecurrentSettings(RunSettings):
    """The recurrent-policy fields of PPO's config; off (``none``) by default."""

    recurrent: Recurrence = "none"
    """Recurrent policy and value network for partially observed envs: an LSTM or GRU cell of
    --recurrent-hidden units reads each observation before the --hidden layers, its state carried
    through the rollout and zeroed at episode starts; the update replays sequences of --seq-len
    steps (sb3-contrib's RecurrentPPO). none: the MLP policy."""
    recurrent_hidden: int = 64
    """Units of the --recurrent cell (one each for the policy and the value network)."""
    seq_len: int = 16
    """Steps per sequence in the --recurrent update (a divisor of --n-steps and of
    --batch-size): how far back the gradient reaches through the state."""

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + recurrent_checks(self)


def recurrent_checks(cfg: Any) -> list[tuple[bool, str]]:
    """One sentence per setting a recurrent run cannot take."""
    out = [
        (cfg.recurrent_hidden >= 1, f"recurrent_hidden must be at least 1, not "
                                    f"{cfg.recurrent_hidden}; give e.g. --recurrent-hidden 64"),
        (cfg.seq_len >= 1, f"seq_len must be at least 1, not {cfg.seq_len}; give e.g. "
                           "--seq-len 16"),
    ]
    if cfg.recurrent == "none" or cfg.seq_len < 1:
        return out
    n_steps, batch = cfg.n_steps, cfg.batch_size
    return out + [
        (n_steps % cfg.seq_len == 0,
         f"--recurrent replays each env's rollout in sequences of --seq-len {cfg.seq_len} steps, "
         f"so --n-steps must be a multiple of it, not {n_steps}; give e.g. --n-steps "
         f"{max(1, n_steps // cfg.seq_len) * cfg.seq_len}"),
        (batch % cfg.seq_len == 0,
         f"--recurrent minibatches whole sequences, so --batch-size must be a multiple of "
         f"--seq-len {cfg.seq_len}, not {batch}; give e.g. --batch-size "
         f"{max(1, batch // cfg.seq_len) * cfg.seq_len}"),
        (not cfg.gsde, "--gsde does not work with --recurrent yet; drop one of them"),
        (cfg.caps_weights() == (0.0, 0.0),
         "CAPS does not work with --recurrent yet (its terms read single steps); drop --caps"),
        (not cfg.encoder, "--encoder does not work with --recurrent yet; drop one of them"),
    ]


# -- the agent ----------------------------------------------------------------------------------
def make_policy(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                cfg: OnPolicyConfig, encoder: Any = None) -> Any:
    """PPO's policy: :func:`~helmsman.training.onpolicy.make_actor`'s, or with ``--recurrent``
    a :class:`RecurrentPolicy` (also what a checkpoint's weights load into)."""
    kind = getattr(cfg, "recurrent", "none")
    if kind == "none":
        return make_actor(obs_dim, action_dim, low, high, cfg, encoder)
    hidden = cast(Any, cfg).recurrent_hidden
    head_cfg = replace(cfg, norm_obs=False)  # the normalizer is the RecurrentPolicy's own
    head = make_actor(hidden, action_dim, low, high, on_features(head_cfg))
    memory = Memory(cast(CellKind, kind), obs_dim, hidden, image_encoder_of(cfg, obs_dim, encoder))
    return RecurrentPolicy(obs_dim, memory, head, cfg.norm_obs)


def on_features(cfg: OnPolicyConfig) -> OnPolicyConfig:
    """The config of the layers after a memory: they read its features, a flat vector, so no
    image encoder of their own (a pixel run's is the memory's, :func:`image_encoder_of`)."""
    return replace(cfg, pixels="off", obs_layout=())


def image_encoder_of(cfg: OnPolicyConfig, obs_dim: int, encoder: Any = None) -> nn.Module | None:
    """The encoder a memory reads observations through: ``encoder``'s, else a pixel run's own
    image encoder (each memory gets its own, as each on-policy network does), else none."""
    factory = encoder if encoder is not None else pixel_encoder(cfg)
    return None if factory is None else factory(obs_dim)


def make_agent(obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
               cfg: OnPolicyConfig) -> RecurrentActorCritic:
    """The recurrent agent: :func:`make_policy`'s policy and a value network with its own
    memory, its layers the on-policy value spec's."""
    actor = make_policy(obs_dim, action_dim, low, high, cfg)
    kind, hidden = cast(Any, cfg).recurrent, cast(Any, cfg).recurrent_hidden
    net = network_spec(on_features(replace(cfg, norm_obs=False)), None, "critic")
    memory = Memory(kind, obs_dim, hidden, image_encoder_of(cfg, obs_dim))
    return RecurrentActorCritic(actor, memory, net)


# -- the rollout --------------------------------------------------------------------------------
class RecurrentRollout(Rollout):
    """:class:`~helmsman.training.onpolicy.Rollout` with the memories' states (see the module
    docstring): ``actor_state``, ``critic_state`` ``[N, S]`` after each env's last step,
    ``start [N]`` (1: its next step starts an episode), and per rollout the episode-start flags
    ``[T, N]`` and each sequence's first states ``[T // L, N, S]``."""

    recurrent_agent: RecurrentActorCritic
    seq_len: int

    @classmethod
    def of(cls, agent: Any, cfg: OnPolicyConfig, obs_dim: int, action_dim: int,
           device: torch.device) -> Rollout:
        rollout = cast(RecurrentRollout, super().of(agent, cfg, obs_dim, action_dim, device))
        rollout.setup(agent, cast(Any, cfg).seq_len)
        return rollout

    def setup(self, agent: RecurrentActorCritic, seq_len: int) -> None:
        n, t, device = self.buffer.num_envs, self.buffer.n_steps, self.buffer.device
        self.recurrent_agent, self.seq_len = agent, seq_len
        actor_size = agent.actor.memory.state_size
        critic_size = agent.critic_memory.state_size
        self.actor_state = torch.zeros(n, actor_size, device=device)
        self.critic_state = torch.zeros(n, critic_size, device=device)
        self.start = torch.ones(n, device=device)
        self.starts = torch.zeros(t, n, device=device)
        n_seq = -(-t // seq_len)
        self.first_actor = torch.zeros(n_seq, n, actor_size, device=device)
        self.first_critic = torch.zeros(n_seq, n, critic_size, device=device)

    def act(self, obs: torch.Tensor, theta: torch.Tensor | None
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step of both memories from the carried states (zeroed where an episode starts),
        stored where a sequence starts; the policy's sample and the value there."""
        agent, pos = self.recurrent_agent, self.buffer.pos
        self.starts[pos] = self.start
        if pos % self.seq_len == 0:
            self.first_actor[pos // self.seq_len] = self.actor_state
            self.first_critic[pos // self.seq_len] = self.critic_state
        memory = agent.actor.memory
        features, self.actor_state = memory.unroll(obs.unsqueeze(0), self.actor_state,
                                                   self.start.unsqueeze(0))
        sample, log_prob = agent.actor.sample(agent.actor.dist(features[0]))
        value, self.critic_state = agent.value_step(obs, self.critic_state, self.start)
        return sample, log_prob, value

    def add(self, step: Transitions, sample: torch.Tensor, log_prob: torch.Tensor,
            value: torch.Tensor) -> None:
        super().add(step, sample, log_prob, value)
        ended = np.logical_or(step.terminated, step.truncated)
        self.start = torch.as_tensor(ended, dtype=torch.float32, device=self.start.device)

    def final_values(self, step: Transitions) -> torch.Tensor:
        """``V(true final obs)`` where an episode ended, from the state that episode reached."""
        final_value = torch.zeros(len(step.reward), device=step.obs.device)
        if len(step.ended):
            ended = torch.as_tensor(step.ended, device=step.obs.device)
            no_start = torch.zeros(len(step.ended), device=step.obs.device)
            with torch.no_grad():
                final_value[ended], _ = self.recurrent_agent.value_step(
                    step.next_obs[ended], self.critic_state[ended], no_start)
        return final_value

    def bootstrap(self, obs: torch.Tensor) -> torch.Tensor:
        """``V(obs) [N]`` where the envs are now, from the carried states (not advanced)."""
        value, _ = self.recurrent_agent.value_step(obs, self.critic_state, self.start)
        return value

    def batch(self, obs: torch.Tensor, targets: Targets, cfg: OnPolicyConfig) -> SequenceRollout:
        """The rollout's sequences (:func:`~helmsman.core.recurrent.sequence_rollout`) with their
        advantages and returns, bootstrapped from the carried states."""
        rows = self.buffer.rows()
        flat = rollout_batch(rows, self.bootstrap(obs), targets, cfg)
        t, n = rows["obs"].shape[:2]
        seq_rows = {name: getattr(flat, name).reshape(t, n, *getattr(flat, name).shape[1:])
                    for name in flat._fields}
        seq_rows["episode_start"] = self.starts[:t]
        return sequence_rollout(
            seq_rows,
            lambda k: {"actor_state": self.first_actor[k], "critic_state": self.first_critic[k]},
            self.seq_len,
        )

    def state(self) -> tuple[dict[str, Any], dict[str, Any]]:
        entries, loop = super().state()
        pos, n_seq = self.buffer.pos, -(-self.buffer.pos // self.seq_len)
        entries["recurrent"] = {
            "actor_state": self.actor_state.cpu().clone(),
            "critic_state": self.critic_state.cpu().clone(),
            "start": self.start.cpu().clone(),
            "starts": self.starts[:pos].cpu().clone(),
            "first_actor": self.first_actor[:n_seq].cpu().clone(),
            "first_critic": self.first_critic[:n_seq].cpu().clone(),
        }
        return entries, loop

    def load(self, ckpt: dict[str, Any]) -> None:
        super().load(ckpt)
        saved = ckpt["recurrent"]
        for name in ("actor_state", "critic_state", "start"):
            getattr(self, name).copy_(saved[name])
        for name in ("starts", "first_actor", "first_critic"):
            getattr(self, name)[: len(saved[name])] = saved[name].to(self.start.device)

    def cut(self, obs: torch.Tensor) -> None:
        """A resume into fresh episodes: the running ones end where they had reached ``obs``
        (bootstrapped from the states they had reached), and every env starts an episode."""
        with torch.no_grad():
            cut_rollout(self.buffer, self.bootstrap(obs))
        self.scaler.ret[:] = 0.0
        self.start.fill_(1.0)
