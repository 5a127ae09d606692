"""Tests for the image encoders of :mod:`helmsman.core.nets` (issue 43, item 1's building block):
which spaces are images and in which layout, the DrQ/SAC-AE encoder's and the Nature CNN's
shapes and layers, and the uint8 -> [0, 1] scaling inside the network.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from helmsman.core.nets import (
    DrQEncoder,
    NatureCNN,
    NetSpec,
    image_encoder,
    image_layout,
)


def frames(shape, n=4, seed=0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.integers(0, 256, size=(n, *shape), dtype=np.uint8))


@pytest.mark.parametrize(
    "space, layout",
    [
        (gym.spaces.Box(0, 255, (84, 84, 3), np.uint8), "hwc"),
        (gym.spaces.Box(0, 255, (3, 84, 84), np.uint8), "chw"),
        (gym.spaces.Box(0, 255, (9, 64, 64), np.uint8), "chw"),  # three stacked RGB frames
        (gym.spaces.Box(0, 255, (64, 48, 1), np.uint8), "hwc"),  # grey, not square
        (gym.spaces.Box(0.0, 1.0, (84, 84, 3), np.float32), None),  # not uint8
        (gym.spaces.Box(0, 255, (84, 84), np.uint8), None),  # 2-D
        (gym.spaces.Box(0, 10, (3, 8, 8), np.uint8), None),  # not on [0, 255]
        (gym.spaces.Discrete(3), None),
    ],
)
def test_image_spaces_are_recognized_with_their_layout(space, layout):
    assert image_layout(space) == layout


def test_the_drq_encoder_is_sac_aes():
    enc = DrQEncoder((84, 84, 3))
    convs = [m for m in enc.conv if isinstance(m, nn.Conv2d)]
    assert len(convs) == 4 and all(c.out_channels == 32 and c.kernel_size == (3, 3) for c in convs)
    assert [c.stride for c in convs] == [(2, 2), (1, 1), (1, 1), (1, 1)]
    assert convs[0].in_channels == 3
    # 84 -> 41 (stride 2) -> 39 -> 37 -> 35
    assert [type(m) for m in enc.head] == [nn.Linear, nn.LayerNorm, nn.Tanh]
    assert enc.head[0].in_features == 32 * 35 * 35 and enc.out_dim == 50
    out = enc(frames((84, 84, 3)))
    assert out.shape == (4, 50) and out.abs().max() <= 1.0


def test_the_nature_cnn_has_its_three_convolutions():
    enc = NatureCNN((4, 84, 84))
    convs = [m for m in enc.conv if isinstance(m, nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size[0], c.stride[0]) for c in convs] == [
        (32, 8, 4), (64, 4, 2), (64, 3, 1)]
    assert enc.head[0].in_features == 64 * 7 * 7 and enc.out_dim == 512
    assert enc(frames((4, 84, 84), n=2)).shape == (2, 512)


@pytest.mark.parametrize("cls", [DrQEncoder, NatureCNN])
def test_uint8_frames_are_scaled_to_unit_range_inside(cls):
    torch.manual_seed(0)
    enc = cls((3, 64, 64))
    x = frames((3, 64, 64))
    # the conv stack fed [0, 1] floats by hand gives what the encoder gives for the raw frames
    by_hand = enc.head(enc.conv(x.double().div(255.0).float()).flatten(1))
    torch.testing.assert_close(enc(x), by_hand, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(enc(x.float()), enc(x))  # floats on [0, 255] read the same
    scaled = enc.scaled(x)
    assert scaled.dtype == torch.float32 and scaled.min() >= 0.0 and scaled.max() <= 1.0
    assert scaled.max() > 0.9  # scaled, not clipped at 1/255


def test_hwc_and_chw_frames_give_the_same_features():
    torch.manual_seed(0)
    chw = DrQEncoder((3, 32, 32))
    hwc = DrQEncoder((32, 32, 3))
    hwc.load_state_dict(chw.state_dict())
    x = frames((3, 32, 32))
    torch.testing.assert_close(hwc(x.permute(0, 2, 3, 1)), chw(x))
    torch.testing.assert_close(chw(x.flatten(1)), chw(x))  # a flattened frame reads the same


def test_an_image_encoder_plugs_into_the_factory_and_traces():
    space = gym.spaces.Box(0, 255, (48, 48, 3), np.uint8)
    net = NetSpec((16,), encoder=image_encoder(space, "nature")).body(48 * 48 * 3, 2)
    assert isinstance(net.encoder, NatureCNN)
    x = frames((48, 48, 3), n=3).flatten(1)
    traced = torch.jit.trace(net.eval(), x[:1])
    torch.testing.assert_close(traced(x), net(x))  # raw uint8 frames in the exported graph
    with pytest.raises(ValueError, match="not an image"):
        image_encoder(gym.spaces.Box(-1.0, 1.0, (3,)))
    with pytest.raises(ValueError, match="unknown image encoder"):
        image_encoder(space, "resnet")
    with pytest.raises(ValueError, match="too small for the NatureCNN"):
        NatureCNN((16, 16, 3))


@pytest.mark.parametrize("kind", ["drq", "nature"])
def test_the_smallest_frame_side_named_is_the_encoders_own(kind):
    from helmsman.core.nets import IMAGE_ENCODERS
    from helmsman.training.pixels import MIN_FRAME_SIDE

    side = MIN_FRAME_SIDE[kind]
    assert IMAGE_ENCODERS[kind]((side, side, 3)).out_dim > 0
    with pytest.raises(ValueError, match="too small"):
        IMAGE_ENCODERS[kind]((side - 1, side - 1, 3))


def test_frames_too_small_for_the_encoder_are_refused_before_any_file(tmp_path):
    from helmsman.algos import ALGORITHMS
    from helmsman.errors import HelmsmanError

    spec = ALGORITHMS["sac"]
    cfg = spec.make_config("Pendulum-v1", None, run_dir=str(tmp_path / "r"), pixels="on",
                           pixels_size=32, image_encoder="nature", steps=10, progress=False,
                           tensorboard=False)
    with pytest.raises(HelmsmanError, match="too small for the nature image encoder, which "
                                            "needs 36 or more") as err:
        spec.train(cfg)
    assert str(err.value).count(". ") == 0
    assert not (tmp_path / "r" / "config.json").exists()


def test_the_size_check_leaves_the_random_draws_alone():
    from helmsman.algos import ALGORITHMS
    from helmsman.training.pixels import check_image_sizes

    cfg = ALGORITHMS["sac"].make_config("Pendulum-v1", None, pixels="on", pixels_size=40)
    torch.manual_seed(0)
    check_image_sizes(cfg)  # builds an encoder, under a forked RNG
    after = torch.rand(3)
    torch.manual_seed(0)
    assert torch.equal(after, torch.rand(3))
