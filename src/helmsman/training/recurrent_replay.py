"""Recurrent policies in the off-policy loop (SAC ``--recurrent lstm|gru``): the config fields,
the memory's state carried per env while acting, and the buffer of sequences it fills.

The loop's :class:`~helmsman.training.offpolicy.Explorer` passes each step's observations through
:class:`MemoryCarry` before acting (also during the random warm-up, so every stored step has the
state its memory held), and the loop stores that state and the episode-start flag with the
transition (:class:`~helmsman.core.sequence_replay.SequenceReplayBuffer`, whose ``sample`` gives
runs of ``burn_in + seq_len`` steps; :func:`~helmsman.training.offpolicy.make_buffer` makes it).
The carried states and flags are checkpointed with the envs, so a resumed run acts as an
uninterrupted one; a resume into fresh episodes zeroes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from helmsman.core.recurrent import Memory
from helmsman.training.config import RunSettings


@dataclass(frozen=True)
class RecurrentReplaySettings(RunSettings):
    """The recurrent-policy fields of SAC's config; off (``none``) by default."""

    recurrent: Literal["none", "lstm", "gru"] = "none"
    """Recurrent SAC for partially observed envs: an LSTM or GRU cell of --recurrent-hidden units
    reads each observation, the actor and the critics read its output; its state is carried while
    acting (zeroed at episode starts) and stored with each transition, and the update replays runs
    of --burn-in + --seq-len steps from the stored states (R2D2). The critics' loss trains the
    cell; the actor reads it detached. none: the MLP networks."""
    recurrent_hidden: int = 64
    """Units of the --recurrent cell."""
    seq_len: int = 16
    """--recurrent: steps per replayed run whose losses count (--batch-size / --seq-len runs per
    update): how far back the critics' gradient reaches through the state."""
    burn_in: int = 8
    """--recurrent: steps replayed before each run's --seq-len, without a loss, to bring the
    stored state (written by an older cell) up to date (R2D2's burn-in; 0: none)."""

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + recurrent_replay_checks(self)


def recurrent_replay_checks(cfg: Any) -> list[tuple[bool, str]]:
    """One sentence per setting recurrent SAC cannot take."""
    out = [
        (cfg.recurrent_hidden >= 1, f"recurrent_hidden must be at least 1, not "
                                    f"{cfg.recurrent_hidden}; give e.g. --recurrent-hidden 64"),
        (cfg.seq_len >= 1, f"seq_len must be at least 1, not {cfg.seq_len}; give e.g. "
                           "--seq-len 16"),
        (cfg.burn_in >= 0, f"burn_in must be 0 or more, not {cfg.burn_in}; give e.g. --burn-in 8"),
    ]
    if cfg.recurrent == "none" or cfg.seq_len < 1 or cfg.burn_in < 0:
        return out
    run = (cfg.burn_in + cfg.seq_len) * cfg.num_envs
    unsupported = [
        (cfg.pixels != "off" or bool(cfg.obs_layout), "--pixels or image keys"),
        (cfg.her, "--her"), (cfg.n_step > 1, "--n-step"), (cfg.norm_obs, "--norm-obs"),
        (cfg.gsde, "--gsde"), (cfg.dist != "gaussian", "--dist beta"),
        (cfg.caps_weights() != (0.0, 0.0), "CAPS"), (bool(cfg.encoder), "--encoder"),
        (cfg.compile is True, "--compile"),
    ]
    out += [(not bad, f"SAC --recurrent does not take {what} yet; drop one of them")
            for bad, what in unsupported]
    return out + [
        (cfg.batch_size % cfg.seq_len == 0,
         f"--recurrent samples whole runs of --seq-len {cfg.seq_len} steps, so --batch-size must "
         f"be a multiple of it, not {cfg.batch_size}; give e.g. --batch-size "
         f"{max(1, cfg.batch_size // cfg.seq_len) * cfg.seq_len}"),
        (cfg.learning_starts >= run,
         f"--recurrent replays runs of --burn-in + --seq-len = {cfg.burn_in + cfg.seq_len} steps "
         f"per env, so --learning-starts must be at least {run}, not {cfg.learning_starts}"),
    ]


class MemoryCarry:
    """The memory's state per env while acting: :meth:`read` advances it over a step's
    observations (zeroed first where an episode starts) and gives the features the actor acts on;
    :meth:`stored` is what the buffer keeps with env ``i``'s transition; :meth:`after` marks the
    envs whose episode ended, whose next step starts from zero."""

    def __init__(self, memory: Memory, num_envs: int, device: torch.device) -> None:
        self.memory = memory
        self.state = memory.initial(num_envs, device)
        self.start = torch.ones(num_envs, device=device)
        self.read_from = self.state.clone()  # the state the last read started from, zeroed
        self.read_start = self.start.clone()

    @torch.no_grad()
    def read(self, obs: torch.Tensor) -> torch.Tensor:
        """The memory's features ``[N, H]`` after reading ``obs: [N, obs_dim]``."""
        self.read_from = self.state * (1.0 - self.start).unsqueeze(-1)
        self.read_start = self.start
        features, self.state = self.memory.unroll(obs.unsqueeze(0), self.state,
                                                  self.start.unsqueeze(0))
        self.start = torch.zeros_like(self.start)
        return features[0]

    def stored(self, i: int) -> dict[str, Any]:
        """The memory fields of env ``i``'s transition at the last read."""
        return {"state": self.read_from[i], "start": float(self.read_start[i])}

    def after(self, ended: np.ndarray) -> None:
        """The envs ``ended`` (indices) start an episode at their next step."""
        if len(ended):
            self.start[torch.as_tensor(ended, device=self.start.device)] = 1.0

    def fresh(self) -> None:
        """A resume into fresh episodes: every env starts one."""
        self.start.fill_(1.0)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"state": self.state.cpu().clone(), "start": self.start.cpu().clone()}

    def load_state_dict(self, saved: dict[str, torch.Tensor]) -> None:
        self.state.copy_(saved["state"])
        self.start.copy_(saved["start"])
