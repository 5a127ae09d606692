"""A replay buffer of stacked pixel frames that stores every frame once.

A pixel run's observation is a stack of its last ``n`` frames (``[H, W, n * C]`` flat, oldest first,
:class:`helmsman.training.pixels.FrameStack`). Consecutive transitions of an episode share ``n - 1``
of their frames, and a transition's ``next_obs`` is the next one's ``obs``, so storing both stacks
keeps each frame ``2n`` times. :class:`FrameReplayBuffer` keeps each frame once, in a ring of
frames numbered by an absolute count: transition ``t`` holds only the ``n + 1`` numbers of its
frames (8 bytes each), and both stacks are rebuilt at sampling, ``obs`` from the first ``n`` and
``next_obs`` from the last ``n``. The frames of one env's episode need not be adjacent in the
ring: the vector envs' transitions arrive interleaved.

What a transition adds:

- it continues a chain (an episode of one of the vector envs, as ``add`` is called env by env)
  when its ``obs`` equals the ``next_obs`` of that chain's last transition, compared frame by
  frame: then only ``next_obs``'s newest frame is new;
- else (an episode's first step, or after :meth:`cut_episode`) all ``n`` frames of ``obs`` are
  stored, then that newest frame.

So the stacks are rebuilt exactly, whatever the stack's padding at a reset, and an episode of
``T`` steps costs ``T + n`` frames: ``1 + n / T`` a transition instead of ``2n``. A frame is
overwritten only once no stored transition reads it: when the ring would overwrite one still read
(episodes shorter than ``16 n`` steps add more frames than the ring's first size holds), it grows
by a sixteenth first. Sampling draws the
indices as :class:`~helmsman.core.buffers.ReplayBuffer` draws them, so a run's draws do not depend
on the buffer's layout.
"""

from __future__ import annotations

import numpy as np
import torch

from helmsman.core.buffers import Batch, ReplayBuffer
from helmsman.core.nstep import NStepBatch, end_episodes, returns


class FrameReplayBuffer(ReplayBuffer):
    """Transitions of flat stacks of ``uint8`` frames, each frame stored once (see the module's
    docstring): HWC stacks of ``shape = (H, W, n * C)``, or with ``axes="chw"`` CHW stacks of
    ``shape = (n * C, H, W)`` (the frames one after another along the channels)."""

    FIELDS = ("action", "reward", "terminated", "truncated", "numbers")
    numbers: torch.Tensor

    def __init__(self, capacity: int, shape: tuple[int, ...], action_dim: int,
                 device: str | torch.device = "cpu", channels: int = 3,
                 axes: str = "hwc") -> None:
        if axes not in ("hwc", "chw") or len(shape) != 3:
            raise ValueError(f"frames are HWC or CHW images, not {axes} of shape {shape}.")
        h, w, stacked = shape if axes == "hwc" else (shape[1], shape[2], shape[0])
        if stacked % channels:
            raise ValueError(f"a stack of {stacked} channels is not a whole number of "
                             f"{channels}-channel frames.")
        super().__init__(capacity, 0, action_dim, device)
        self.shape, self.channels, self.n = (h, w, stacked), channels, stacked // channels
        self.axes = axes
        self.frame_size = h * w * channels
        del self.obs, self.next_obs  # the stacks live in the frame ring
        # [capacity, n + 1]: the numbers of obs's n frames, then of next_obs's newest
        self.numbers = torch.zeros(capacity, self.n + 1, dtype=torch.long, device=self.device)
        # room for episodes of 16 n steps or more (an episode of T steps adds T + n frames)
        self.frames = torch.zeros(capacity + capacity // 16 + 4 * self.n, self.frame_size,
                                  dtype=torch.uint8, device=self.device)
        self.count = 0  # frames ever stored: the number of the next one
        self.safe = 0  # no frame older than this number is read (it only grows)
        self.chains: list[list[int]] = []  # the frame numbers of each open chain's next_obs
        self.chain_frames: list[np.ndarray] = []  # and those frames, [n, F] each

    # -- adding ----------------------------------------------------------------------------------
    def _split(self, stack: np.ndarray | torch.Tensor) -> np.ndarray:
        """A flat stack as its ``n`` frames, oldest first: ``[n, H * W * C]`` (NumPy: a step's
        few frames are copied and compared faster there than through torch's threads)."""
        h, w, _ = self.shape
        x = np.asarray(stack.cpu() if isinstance(stack, torch.Tensor) else stack, dtype=np.uint8)
        if self.axes == "chw":  # the frames are consecutive already
            return x.reshape(self.n, self.frame_size)
        x = x.reshape(h, w, self.n, self.channels).transpose(2, 0, 1, 3)
        return np.ascontiguousarray(x).reshape(self.n, self.frame_size)

    def _stored(self, numbers: torch.Tensor) -> torch.Tensor:
        return self.frames[numbers % len(self.frames)]

    def _chain_of(self, frames: np.ndarray) -> int | None:
        """The open chain whose ``next_obs`` is ``frames`` (its index), else None."""
        for k, held in enumerate(self.chain_frames):
            if np.array_equal(held, frames):
                return k
        return None

    def _push(self, frames: np.ndarray) -> list[int]:
        """Store ``frames: [k, F]`` as the next numbers; returns them."""
        self._make_room(len(frames))
        numbers = list(range(self.count, self.count + len(frames)))
        for number, frame in zip(numbers, frames, strict=True):  # a view's copy: no index_put
            self.frames[number % len(self.frames)].copy_(torch.from_numpy(frame))
        self.count += len(frames)
        return numbers

    def _oldest_read(self) -> int:
        """The number of the oldest frame a stored transition reads (``count`` when none)."""
        if self.size == 0:
            return self.count
        return int(self.numbers[: self.size, 0].min())

    def _make_room(self, k: int) -> None:
        """Grow the ring by a sixteenth (at least ``k`` frames) while storing ``k`` more frames
        would overwrite one that a stored transition or an open chain reads."""
        if self.count + k - len(self.frames) <= self.safe:
            return
        oldest = self.safe = min([self._oldest_read(), *(c[0] for c in self.chains)])
        while self.count + k - len(self.frames) > oldest:
            grown = len(self.frames) + max(k, len(self.frames) // 16)
            numbers = torch.arange(max(oldest, self.count - len(self.frames)), self.count,
                                   device=self.device)
            frames = torch.zeros(grown, self.frame_size, dtype=torch.uint8, device=self.device)
            for chunk in numbers.split(4096):  # no third copy of the ring at its peak
                frames[chunk % grown] = self._stored(chunk)
            self.frames = frames

    def add(self, obs: np.ndarray, action: np.ndarray | torch.Tensor, reward: float,
            next_obs: np.ndarray, terminated: bool, truncated: bool) -> None:
        """Store one transition: its new frames, then its record (the oldest overwritten)."""
        frames, ahead = self._split(obs), self._split(next_obs)[-1:]
        k = self._chain_of(frames)
        if k is not None:
            numbers = self.chains.pop(k)
            self.chain_frames.pop(k)
        else:
            numbers = self._push(frames)
        numbers = numbers + self._push(ahead)
        i = self.pos
        self.numbers[i] = torch.tensor(numbers)
        self.action[i] = torch.as_tensor(action, dtype=torch.float32)
        self.reward[i] = float(reward)
        self.terminated[i] = float(terminated)
        self.truncated[i] = float(truncated)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        if not (terminated or truncated):
            self.chains.append(numbers[1:])
            self.chain_frames.append(np.concatenate([frames[1:], ahead]))

    def cut_episode(self) -> None:
        """Every running episode ends here: the next transitions start chains of their own."""
        self.chains, self.chain_frames = [], []

    # -- sampling --------------------------------------------------------------------------------
    def _stacks(self, numbers: torch.Tensor) -> torch.Tensor:
        """Flat stacks ``[B, H * W * n * C]`` of the frames numbered ``numbers: [B, n]``."""
        h, w, _ = self.shape
        if self.axes == "chw":
            return self._stored(numbers).reshape(len(numbers), -1)
        frames = self._stored(numbers).view(len(numbers), self.n, h, w, self.channels)
        return frames.permute(0, 2, 3, 1, 4).reshape(len(numbers), -1)

    def stacks_at(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``uint8`` stacks ``(obs, next_obs)``, each ``[B, H * W * n * C]``, of the stored
        transitions ``idx``."""
        numbers = self.numbers[idx]
        return self._stacks(numbers[:, :-1]), self._stacks(numbers[:, 1:])

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer.")
        idx = torch.randint(0, self.size, (batch_size,), device=self.device, generator=generator)
        obs, next_obs = self.stacks_at(idx)
        return Batch(obs, self.action[idx], self.reward[idx], next_obs, self.terminated[idx],
                     self.truncated[idx])

    # -- checkpoints -----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The records, the frames still read (with their numbers) and the open chains."""
        oldest = min([self._oldest_read(), *(c[0] for c in self.chains)])
        numbers = torch.arange(oldest, self.count, device=self.device)
        return {
            "capacity": self.capacity, "pos": self.pos, "size": self.size, "count": self.count,
            "chains": list(self.chains), "frame_numbers": numbers.cpu(),
            "frames": self._stored(numbers).cpu().clone(),
            **{name: getattr(self, name)[: self.size].cpu().clone() for name in self.FIELDS},
        }

    def load_state_dict(self, state: dict) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(
                f"buffer capacity differs: saved {state['capacity']}, this buffer {self.capacity}."
            )
        if "numbers" not in state:  # a buffer saved as stacks (helmsman 0.2.0's frame buffer)
            return self._load_stacks(state)
        self.pos, self.size, self.count = int(state["pos"]), int(state["size"]), int(state["count"])
        self.chains = [[int(x) for x in c] for c in state["chains"]]
        self.chain_frames = []  # filled below, once the ring holds the frames
        numbers = state["frame_numbers"].to(self.device)
        self.safe = int(numbers[0]) if len(numbers) else self.count
        if len(numbers) > len(self.frames):
            self.frames = torch.zeros(len(numbers), self.frame_size, dtype=torch.uint8,
                                      device=self.device)
        self.frames[numbers % len(self.frames)] = state["frames"].to(self.device)
        for name in self.FIELDS:
            getattr(self, name)[: self.size] = state[name].to(self.device)
        self.chain_frames = [self._stored(torch.tensor(c, device=self.device)).cpu().numpy()
                             for c in self.chains]

    def _load_stacks(self, state: dict) -> None:
        """Rebuild from a buffer that stored each ``obs`` stack and ``next_obs``'s newest frame:
        its transitions added again in the order they were added, each at its old position."""
        size, pos = int(state["size"]), int(state["pos"])
        order = list(range(pos, size)) + list(range(pos)) if size == self.capacity else range(size)
        h, w, _ = self.shape
        for i in order:
            obs = state["obs"][i]
            frames = obs.view(h, w, self.n * self.channels)[..., self.channels:]
            next_obs = torch.cat([frames, state["next_obs"][i].view(h, w, self.channels)], -1)
            self.pos = i
            self.add(obs.numpy(), state["action"][i], float(state["reward"][i]),
                     next_obs.reshape(-1).numpy(), bool(state["terminated"][i]),
                     bool(state["truncated"][i]))
        self.pos, self.size = pos, size
        return None


class NStepFrameReplayBuffer(FrameReplayBuffer):
    """A :class:`FrameReplayBuffer` whose :meth:`sample` returns ``n``-step returns, as
    :class:`~helmsman.core.nstep.NStepReplayBuffer` does on flat observations: the start
    transition's ``obs`` stack, and the ``next_obs`` stack of the transition the return
    bootstraps from (each rebuilt from the frames stored once), for ``num_envs`` envs added in
    turn."""

    def __init__(self, capacity: int, shape: tuple[int, ...], action_dim: int, n: int,
                 gamma: float, num_envs: int = 1, device: str | torch.device = "cpu") -> None:
        if n < 1:
            raise ValueError(f"n must be at least 1, got {n}.")
        super().__init__(capacity, shape, action_dim, device)
        # self.n is the frames of a stack (FrameReplayBuffer's); the return's steps are n_step
        self.n_step, self.gamma, self.num_envs = n, gamma, num_envs

    def sample(  # type: ignore[override]  # a Batch with discounts, as NStepReplayBuffer's
        self, batch_size: int, generator: torch.Generator | None = None
    ) -> NStepBatch:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer.")
        idx = torch.randint(0, self.size, (batch_size,), device=self.device, generator=generator)
        last, ret, discount = returns(self, idx, self.n_step, self.gamma, self.num_envs)
        numbers = self.numbers
        return NStepBatch(self._stacks(numbers[idx, :-1]), self.action[idx], ret,
                          self._stacks(numbers[last, 1:]), self.terminated[last],
                          self.truncated[last], discount)

    def cut_episode(self) -> None:
        super().cut_episode()
        end_episodes(self, self.num_envs)


__all__ = ["FrameReplayBuffer", "NStepFrameReplayBuffer"]
