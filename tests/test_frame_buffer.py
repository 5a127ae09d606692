"""The frame replay buffer stores each pixel frame once and rebuilds exactly the stacks that the
stacks-and-newest-frame buffer holds, with the same draws, across wraps, growth and checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from helmsman.core.buffers import FrameStackReplayBuffer
from helmsman.core.frames import FrameReplayBuffer

H = W = 4
C = 3


def episodes(rng, n, lengths, envs=2):
    """Transitions of ``envs`` interleaved envs whose frame stacks repeat the first frame at a
    reset, as :class:`helmsman.training.pixels.FrameStack` does: (obs, action, reward, next_obs,
    terminated, truncated), flat HWC uint8."""
    def frame():
        return rng.integers(0, 256, (H, W, C), dtype=np.uint8)

    stacks = [[frame()] * n for _ in range(envs)]
    left = [int(rng.choice(lengths)) for _ in range(envs)]
    while True:
        for e in range(envs):
            obs = np.concatenate(stacks[e], -1).reshape(-1)
            stacks[e] = stacks[e][1:] + [frame()]
            left[e] -= 1
            end = left[e] == 0
            terminated, truncated = end and bool(rng.integers(2)), False
            truncated = end and not terminated
            yield (obs, rng.standard_normal(2).astype(np.float32), float(rng.standard_normal()),
                   np.concatenate(stacks[e], -1).reshape(-1), terminated, truncated)
            if end:
                stacks[e] = [frame()] * n
                left[e] = int(rng.choice(lengths))


def fill(buffers, n, count, lengths, seed=0):
    rng = np.random.default_rng(seed)
    source = episodes(rng, n, lengths)
    for _ in range(count):
        t = next(source)
        for b in buffers:
            b.add(*t)


def same_batches(a, b, draws=5, batch=64):
    for seed in range(draws):
        x = a.sample(batch, torch.Generator().manual_seed(seed))
        y = b.sample(batch, torch.Generator().manual_seed(seed))
        for name, u, v in zip(x._fields, x, y, strict=True):
            assert torch.equal(u, v), name


@pytest.mark.parametrize("n, lengths, count", [(3, [20, 50], 230), (1, [5], 190), (4, [1, 2], 333)])
def test_stacks_are_rebuilt_exactly_with_the_same_draws(n, lengths, count):
    capacity = 100
    old = FrameStackReplayBuffer(capacity, (H, W, n * C), 2)
    new = FrameReplayBuffer(capacity, (H, W, n * C), 2)
    fill([old, new], n, count, lengths)  # wraps the ring; episodes of 1-2 steps grow the frames
    assert len(new) == len(old) == capacity
    same_batches(old, new)


def test_frames_are_stored_about_once():
    n, capacity = 3, 1000
    new = FrameReplayBuffer(capacity, (H, W, n * C), 2)
    fill([new], n, 3000, [100])
    # 1 + n / T frames a transition for episodes of T steps, against n + 1 for the stack buffer
    assert new.frames.numel() < 1.1 * capacity * H * W * C


def test_a_checkpoint_restores_the_same_samples_and_what_follows():
    n = 3
    a = FrameReplayBuffer(64, (H, W, n * C), 2)
    b = FrameReplayBuffer(64, (H, W, n * C), 2)
    rng = np.random.default_rng(3)
    source = episodes(rng, n, [7, 30])
    for _ in range(150):
        a.add(*next(source))
    b.load_state_dict(a.state_dict())
    same_batches(a, b)
    for _ in range(40):  # open chains continue after the restore
        t = next(source)
        a.add(*t)
        b.add(*t)
    same_batches(a, b)
    assert b.count == a.count


def test_a_buffer_saved_as_stacks_loads_into_the_frame_buffer():
    n = 3
    old = FrameStackReplayBuffer(50, (H, W, n * C), 2)
    fill([old], n, 120, [9, 14])
    new = FrameReplayBuffer(50, (H, W, n * C), 2)
    new.load_state_dict(old.state_dict())
    assert (new.pos, new.size) == (old.pos, old.size)
    same_batches(old, new)


def test_a_cut_episode_starts_a_chain_of_its_own():
    n = 2
    new = FrameReplayBuffer(10, (H, W, n * C), 2)
    old = FrameStackReplayBuffer(10, (H, W, n * C), 2)
    fill([old, new], n, 5, [100])
    new.cut_episode()
    assert new.chains == []
    fill([old, new], n, 5, [100], seed=1)
    same_batches(old, new)


def test_a_stack_of_partial_frames_is_refused():
    with pytest.raises(ValueError, match="whole number"):
        FrameReplayBuffer(10, (H, W, 7), 2)
