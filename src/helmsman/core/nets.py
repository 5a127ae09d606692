"""Networks: the factory every actor and critic is built by (:class:`NetSpec`: an observation
encoder, a trunk, the head of its class), SAC's squashed-Gaussian actor, TD3's deterministic actor,
the on-policy Gaussian and Beta actors, a critic ensemble run as one batched matmul (with DroQ's
dropout and LayerNorm, CrossQ's Batch Renormalization and quantile outputs as options),
``BatchRenorm`` itself, SimBa's residual blocks, and the image encoders (DrQ's and the Nature CNN)
that take raw ``uint8`` frames.

Actors work in the *normalized* action space ``[-1, 1]^A``: the actor's distribution is a
:class:`~helmsman.core.distributions.SquashedGaussian` on ``[-1, 1]``, critics and replay buffers
see normalized actions, and only :meth:`SquashedGaussianActor.act` maps onto the environment's own
bounds ``c + s * a`` (asymmetric ones included). Working on ``[-1, 1]`` makes entropy (and so SAC's
default target entropy ``-dim(A)``) mean the same thing on every environment, whatever its units.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple, Protocol, cast

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from helmsman.core.distributions import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    Beta,
    DiagGaussian,
    Jacobian,
    SquashedGaussian,
)
from helmsman.core.normalize import ObsNormalizer


class Encoded(NamedTuple):
    """Observations already through a network's encoder: its ``features``, which the network's
    layers after the encoder read as they are. An actor that reads its critic's encoder
    (detached) and that critic can so share one pass of it on the same observations
    (:func:`helmsman.training.pixels.encoded_once`)."""

    features: torch.Tensor


Observations = torch.Tensor | Encoded
"""What a network reads: observations ``[B, obs_dim]``, or their :class:`Encoded` features."""


class MLP(nn.Sequential):
    """An ``nn.Sequential`` whose forward applies its ``Linear``, ``Tanh`` and ``ReLU`` layers as
    the functions they call (``F.linear``, ``torch.tanh``, ``torch.relu``), so the same kernels give
    the same numbers (and gradients) without a module call per layer: at a batch of one
    observation, the on-policy loop's case at every env step, those calls cost more than the
    arithmetic (benchmarks/RESULTS.md measures it). Other layers are called as modules; the
    ``state_dict`` and indexing are a Sequential's."""

    out_dim: int  # the width of what it returns (set by NetSpec.body)

    def forward(self, x: Observations) -> torch.Tensor:
        layers = iter(self)
        if isinstance(x, Encoded):  # the encoder's features, computed already
            x = x.features
            if "encoder" in self._modules:
                next(layers)
        for layer in layers:
            kind = type(layer)
            if kind is nn.Linear:
                linear = cast(nn.Linear, layer)  # `kind is nn.Linear` is no narrowing to mypy
                x = F.linear(x, linear.weight, linear.bias)
            elif kind is nn.Tanh:
                x = torch.tanh(x)
            elif kind is nn.ReLU:
                x = torch.relu(x)
            else:
                x = layer(x)
        return x


def mlp(
    in_dim: int, hidden: Sequence[int], out_dim: int | None, activation: type[nn.Module] = nn.ReLU
) -> MLP:
    """``Linear -> activation`` for each hidden width, then a final ``Linear`` to ``out_dim``.

    With ``out_dim=None`` the stack ends on the last hidden activation (a feature trunk).
    """
    layers: list[nn.Module] = []
    last = in_dim
    for width in hidden:
        layers += [nn.Linear(last, width), activation()]
        last = width
    if out_dim is not None:
        layers.append(nn.Linear(last, out_dim))
    return MLP(*layers)


def orthogonal_init(
    module: nn.Module, gain: float = math.sqrt(2.0), last_gain: float | None = None
) -> nn.Module:
    """Orthogonal weights and zero biases on every ``nn.Linear`` (the last one with ``last_gain``).

    The initialization of the PPO implementations the field measures (Engstrom et al. 2020,
    arXiv 2005.12729; Andrychowicz et al. 2021, arXiv 2006.05990).
    """
    linears = [m for m in module.modules() if isinstance(m, nn.Linear)]
    for i, layer in enumerate(linears):
        g = last_gain if (last_gain is not None and i == len(linears) - 1) else gain
        nn.init.orthogonal_(layer.weight, g)
        nn.init.zeros_(layer.bias)
    return module


def register_action_bounds(module: nn.Module, low: np.ndarray, high: np.ndarray) -> None:
    """Give ``module`` the float32 buffers ``action_loc = (high + low) / 2`` and ``action_scale =
    (high - low) / 2``, which map ``[-1, 1]`` onto the env's bounds and travel with its
    ``state_dict``, and the bounds themselves (not saved: a checkpoint stores them beside the
    weights)."""
    low_t = torch.as_tensor(np.asarray(low, dtype=np.float64), dtype=torch.float32)
    high_t = torch.as_tensor(np.asarray(high, dtype=np.float64), dtype=torch.float32)
    module.register_buffer("action_loc", (high_t + low_t) / 2.0)
    module.register_buffer("action_scale", (high_t - low_t) / 2.0)
    module.register_buffer("action_low", low_t, persistent=False)
    module.register_buffer("action_high", high_t, persistent=False)


class HasActionBounds(Protocol):
    """A module given its bounds by :func:`register_action_bounds` (what mypy knows of them)."""

    action_loc: torch.Tensor
    action_scale: torch.Tensor
    action_low: torch.Tensor
    action_high: torch.Tensor


def to_bounds(module: HasActionBounds, action_unit: torch.Tensor) -> torch.Tensor:
    """``c + s * a`` for actions ``a`` on ``[-1, 1]``, clamped to the env's float32 bounds: in
    float32 a saturated ``a`` can land one ulp outside asymmetric bounds. Min/max, not clamp with
    tensor bounds, so it exports to ONNX as Min and Max."""
    action = module.action_loc + module.action_scale * action_unit
    return torch.maximum(torch.minimum(action, module.action_high), module.action_low)


def add_obs_norm(actor: nn.Module, obs_dim: int, enabled: bool) -> None:
    """Give an off-policy actor its ``obs_norm``: an :class:`ObsNormalizer` whose statistics the
    training loop updates (``--norm-obs``), or the identity. The actor's raw-observation entry
    points (``deterministic_action``, ``act``) apply it; ``forward`` and ``dist``, which the
    losses call on batches the loop has normalized already, do not."""
    actor.obs_norm = ObsNormalizer(obs_dim) if enabled else nn.Identity()


@torch.no_grad()
def numpy_policy_call(
    obs: np.ndarray, device: torch.device, fn: Callable[[torch.Tensor], torch.Tensor],
    frame: tuple[int, ...] | None = None,
) -> np.ndarray:
    """``fn`` on raw observations ``[obs_dim]`` or ``[B, obs_dim]`` as float32 tensors on
    ``device``; the result comes back as NumPy with the same batch shape (``[A]`` or ``[B, A]``).
    A policy on images (``frame``, its frames' shape) also takes one frame as it comes, ``[H, W,
    C]``, or a batch of them."""
    obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=device)
    single = obs_t.ndim == 1 or (frame is not None and tuple(obs_t.shape) == tuple(frame))
    out = fn(obs_t.unsqueeze(0) if single else obs_t).cpu().numpy()
    return out[0] if single else out


def frame_shape(module: nn.Module) -> tuple[int, ...] | None:
    """The frame shape of the first image encoder in ``module``, None without one."""
    return next((m.shape for m in module.modules() if isinstance(m, PixelEncoder)), None)


GSDE_INIT_LOG_STD = -3.0
"""Initial log-std of SAC's gSDE noise matrix (SB3's default for SAC with ``use_sde``)."""
GSDE_EPS = 1e-6
"""Added to gSDE's state-dependent variance (SB3's epsilon), so a state whose features are all
zero still has a finite log-probability."""


def gsde_log_std(z: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """gSDE's state-dependent log-std ``0.5 log(z^2 @ sigma^2 + eps)`` before any clamp:
    ``z: [B, H]`` the features (detached), ``log_std: [H, A]`` the noise matrix's; ``[B, A]``."""
    return 0.5 * torch.log(z.detach().float().square() @ log_std.exp().square() + GSDE_EPS)


def gsde_rescaled(noise: torch.Tensor, z: torch.Tensor, log_std: torch.Tensor,
                  scored: torch.Tensor) -> torch.Tensor:
    """gSDE's noise ``z @ theta: [B, A]`` rescaled to the std its log-probability uses.

    The noise has the std ``sigma_a(s)`` of :func:`gsde_log_std`; the policy's distribution
    clamps that log-std (to ``[log_std_min, log_std_max]``), so above the clamp the drawn noise
    would be wider than the Gaussian that scores it. Scaling it per state and action by
    ``exp(scored - log sigma_a(s))`` (``scored``: the clamped log-std, ``[B, A]``) makes the sample
    one of the scored distribution; inside the clamp the factor is ``exp(0) = 1`` exactly, so
    nothing changes there."""
    return noise * torch.exp(scored - gsde_log_std(z, log_std))


# -- the network factory --------------------------------------------------------------------------
@dataclass(frozen=True)
class RenormSettings:
    """How a :class:`BatchRenorm` layer normalizes, and when it moves from BatchNorm to BRN."""

    momentum: float = 0.01
    """Step of the running mean and variance towards each batch's (CrossQ's reference: 0.01)."""
    eps: float = 1e-3
    """Added to the variances (CrossQ's reference: 1e-3)."""
    warmup_steps: int = 100_000
    """Training-mode forwards of plain BatchNorm (r_max = 1, d_max = 0) before the relaxation."""
    relax_steps: int = 40_000
    """Forwards over which r_max and d_max then grow linearly to their limits (0: at once)."""
    r_max: float = 3.0
    """Limit of the scale correction r = sigma_B / sigma (Ioffe 2017: 3)."""
    d_max: float = 5.0
    """Limit of the shift correction d = (mu_B - mu) / sigma (Ioffe 2017: 5)."""


class BatchRenorm(nn.Module):
    """Batch Renormalization (Ioffe 2017, arXiv 1702.03275) over the batch dim ``-2``.

    ``x: [B, F]`` (``members=None``), or member-stacked ``[n, B, F]`` (or a shared ``[B, F]``
    input, which broadcasts to ``[n, B, F]``) with per-member statistics and affine parameters
    ``[n, 1, F]``. In training mode the output is ``(x - mu_B) / sigma_B * r + d`` with
    ``r = clip(sigma_B / sigma, 1/r_max, r_max)`` and ``d = clip((mu_B - mu) / sigma, -d_max,
    d_max)`` held constant (no gradient), then the running ``mu, sigma^2`` move towards the
    batch's; in eval mode it is ``(x - mu) / sigma``. While ``r_max = 1, d_max = 0`` (the first
    ``warmup_steps`` training forwards) that is BatchNorm; the limits then grow linearly, as
    the paper's schedule does. The running statistics and the step count are buffers, so a
    ``state_dict`` carries them. Variances are the biased batch ones, in both modes.
    """

    running_mean: torch.Tensor  # buffers (register_buffer), declared for the type checker
    running_var: torch.Tensor
    steps: torch.Tensor

    def __init__(
        self, features: int, members: int | None = None, settings: RenormSettings = RenormSettings()
    ) -> None:
        super().__init__()
        shape = (1, features) if members is None else (members, 1, features)
        self.settings = settings
        self.weight = nn.Parameter(torch.ones(shape))
        self.bias = nn.Parameter(torch.zeros(shape))
        self.register_buffer("running_mean", torch.zeros(shape))
        self.register_buffer("running_var", torch.ones(shape))
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))

    def limits(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(r_max, d_max)`` at the current step, as 0-d tensors (no host sync)."""
        s = self.settings
        past = (self.steps - s.warmup_steps).float()
        frac = (past / s.relax_steps).clamp(0.0, 1.0) if s.relax_steps > 0 else (past >= 0).float()
        return 1.0 + (s.r_max - 1.0) * frac, s.d_max * frac

    def forward(self, x: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """Normalize ``x: [..., B, F]`` over ``B``; ``detach`` detaches the affine parameters."""
        eps = self.settings.eps
        x = x.float()  # statistics in float32 (a bf16-autocast product feeds it bfloat16)
        weight: torch.Tensor = self.weight
        bias: torch.Tensor = self.bias
        if detach:
            weight, bias = weight.detach(), bias.detach()
        if not self.training:
            scale = weight * torch.rsqrt(self.running_var + eps)
            return torch.addcmul(bias - self.running_mean * scale, x, scale)
        mean = x.mean(-2, keepdim=True)
        centered = x - mean
        # The biased variance from the centered values (torch.var and square() are slower on CPU).
        var = (centered * centered).mean(-2, keepdim=True)
        inv_std = torch.rsqrt(var + eps)
        with torch.no_grad():
            r_max, d_max = self.limits()
            running_std = (self.running_var + eps).sqrt()
            r = torch.minimum(torch.maximum((var + eps).sqrt() / running_std, 1.0 / r_max), r_max)
            d = (mean - self.running_mean) / running_std
            d = torch.minimum(torch.maximum(d, -d_max), d_max)
            # After r and d are read: they correct towards the statistics before this batch.
            self.running_mean.lerp_(mean.expand_as(self.running_mean), self.settings.momentum)
            self.running_var.lerp_(var.expand_as(self.running_var), self.settings.momentum)
            self.steps += 1
        # (x - mu_B) / sigma_B * r + d, then the affine map: folded into one multiply-add.
        return torch.addcmul(bias + weight * d, centered, weight * r * inv_std)


EncoderFactory = Callable[[int], nn.Module]
"""What builds an observation encoder: called with ``obs_dim``, it returns a module ``[B, obs_dim]
-> [B, out_dim]`` with an int attribute ``out_dim`` (an ``nn.Module`` subclass taking ``obs_dim``
is one). Each network calls it once, so the actor, the critics and their targets each own an
encoder, initialised and trained as a part of that network."""

HEAD_GAIN = 0.01
"""Orthogonal gain of a policy's output layer where the spec asks for orthogonal weights: near-zero
initial means (CleanRL, SB3)."""
VALUE_GAIN = 1.0
"""Orthogonal gain of a value or Q network's output layer (CleanRL, SB3)."""

_FUNCTIONAL: dict[type[nn.Module], Callable[[torch.Tensor], torch.Tensor]] = {
    nn.ReLU: torch.relu,
    nn.Tanh: torch.tanh,
}

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "silu": nn.SiLU, "gelu": nn.GELU,
}
"""The hidden layers' nonlinearities by the names ``--activation`` takes."""

RESIDUAL_EXPANSION = 4
"""Inner width of a residual block, in multiples of its width (SimBa: 4)."""


class ResidualBlock(nn.Module):
    """SimBa's residual block (Lee et al. 2024, arXiv 2410.09754): ``x + MLP(LayerNorm(x))`` with
    the MLP ``Linear(w, 4w) -> [LayerNorm] -> activation -> Linear(4w, w)``.

    The pre-LayerNorm keeps each block's input at unit scale whatever the depth, and the skip
    connection leaves a path of identity maps from the input to the head, so stacking blocks (and
    widening them) does not make the gradients vanish or the early features drift the way a deep
    plain MLP's do; that is what lets a critic grow. ``layer_norm`` adds a LayerNorm after the
    inner linear layer, as ``--layer-norm`` does in a plain layer."""

    def __init__(self, width: int, activation: type[nn.Module], layer_norm: bool = False) -> None:
        super().__init__()
        inner = RESIDUAL_EXPANSION * width
        layers: list[nn.Module] = [nn.LayerNorm(width), nn.Linear(width, inner)]
        layers += [nn.LayerNorm(inner)] if layer_norm else []
        layers += [activation(), nn.Linear(inner, width)]
        self.mlp = MLP(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.mlp(x)


@dataclass(frozen=True)
class NetSpec:
    """One network as the factory builds it: an observation encoder, a trunk of hidden layers, then
    the head its class adds (a Gaussian's mean, the critics' Q-values). Every actor and critic is
    built from one, so an option added here reaches every algorithm at once; each algorithm's
    ``make_actor`` and ``make_critic`` read their config's fields (``hidden``, ``critic_hidden``,
    ``critic_layer_norm``, the renorm settings, ...) into it.

    ``encoder=None`` takes flat observation vectors as they come (normalized upstream where
    ``norm_obs``) and adds no module, so those networks have the layers, the ``state_dict`` keys
    and the random draws of the networks before encoders. A given encoder comes first in the
    network, named ``encoder``, and the layers after it keep their indices.
    """

    hidden: tuple[int, ...] = (256, 256)
    """Widths of the hidden layers."""
    activation: type[nn.Module] = nn.ReLU
    """Nonlinearity of the hidden layers (the on-policy networks': nn.Tanh)."""
    layer_norm: bool = False
    """LayerNorm after every hidden linear layer (DroQ's critics)."""
    dropout: float = 0.0
    """Dropout rate on every hidden layer, before the LayerNorm (DroQ's critics: 0.01)."""
    batch_renorm: RenormSettings | None = None
    """A :class:`BatchRenorm` with these settings before every linear layer, the head's too
    (CrossQ)."""
    orthogonal: bool = False
    """Orthogonal weights (gain sqrt 2; the output layer's is its class's) and zero biases, drawn
    after PyTorch's own initialization of the layers, as the on-policy implementations do (Engstrom
    et al. 2020). The encoder keeps its own initialization."""
    norm_obs: bool = False
    """The actor holds a running observation normalizer (``obs_norm``) for raw observations."""
    encoder: EncoderFactory | None = None
    """The observation encoder (None: flat vectors as they come)."""
    residual: bool = False
    """SimBa's layout (Lee et al. 2024) instead of plain layers: a ``Linear`` to the width, one
    :class:`ResidualBlock` per entry of ``hidden`` (all of one width: a skip adds a block's input
    to its output), then a LayerNorm before the head."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(w) for w in self.hidden))
        if any(w < 1 for w in self.hidden) or not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"NetSpec: widths must be positive and dropout in [0, 1), got {self}")
        if self.residual and (len(set(self.hidden)) != 1 or self.dropout > 0.0
                              or self.batch_renorm is not None):
            raise ValueError(f"NetSpec: residual blocks need one width and neither dropout nor "
                             f"batch renormalization, got {self}")

    def make_encoder(self, obs_dim: int) -> nn.Module | None:
        """The encoder for ``obs_dim`` observations, checked to say its ``out_dim``; None for flat
        ones."""
        if self.encoder is None:
            return None
        encoder = self.encoder(obs_dim)
        width = getattr(encoder, "out_dim", None)
        if not (isinstance(encoder, nn.Module) and isinstance(width, int)):
            raise TypeError(
                f"the encoder factory {self.encoder!r} must return an nn.Module with an int out_dim"
            )
        return encoder

    def body(self, obs_dim: int, out_dim: int | None = None) -> MLP:
        """The encoder, then ``Linear -> [Dropout] -> [LayerNorm] -> activation`` per hidden width
        (with a BatchRenorm before every Linear; with ``residual``, SimBa's blocks instead), then a
        ``Linear`` to ``out_dim``; with ``None`` it ends on the features (a trunk under heads of
        its own). Its ``out_dim`` attribute is the width of what it returns."""
        encoder = self.make_encoder(obs_dim)
        last = obs_dim if encoder is None else cast(int, encoder.out_dim)
        layers: list[nn.Module] = []
        if self.residual:
            width = self.hidden[0]
            layers.append(nn.Linear(last, width))
            layers += [ResidualBlock(width, self.activation, self.layer_norm) for _ in self.hidden]
            layers.append(nn.LayerNorm(width))
            last = width
        for width in () if self.residual else self.hidden:
            layers += [*self._renorm(last), nn.Linear(last, width)]
            layers += [nn.Dropout(self.dropout)] if self.dropout > 0.0 else []
            layers += [nn.LayerNorm(width)] if self.layer_norm else []
            layers.append(self.activation())
            last = width
        layers += self._renorm(last)
        if out_dim is not None:
            layers.append(nn.Linear(last, out_dim))
        net = MLP()
        if encoder is not None:
            net.add_module("encoder", encoder)
        for i, layer in enumerate(layers):
            net.add_module(str(i), layer)
        net.out_dim = last if out_dim is None else out_dim
        return net

    def replace(self, **changes: object) -> NetSpec:
        """This spec with ``changes`` to its fields (``dataclasses.replace``)."""
        return type(self)(**{**vars(self), **changes})

    def _renorm(self, features: int) -> list[nn.Module]:
        if self.batch_renorm is None:
            return []
        return [BatchRenorm(features, settings=self.batch_renorm)]

    def init_(
        self, module: nn.Module, gain: float = math.sqrt(2.0), last_gain: float | None = None
    ) -> nn.Module:
        """:func:`orthogonal_init` of ``module``'s own linear layers (not its encoder's) where the
        spec asks for orthogonal weights; ``module`` unchanged otherwise."""
        if self.orthogonal:
            own = [module]
            if isinstance(module, MLP):
                own = [m for name, m in module.named_children() if name != "encoder"]
            orthogonal_init(nn.ModuleList(own), gain, last_gain)
        return module


def as_spec(net: NetSpec | Sequence[int], default: NetSpec) -> NetSpec:
    """``net`` itself, or for bare widths the class's ``default`` spec with those widths."""
    return net if isinstance(net, NetSpec) else default.replace(hidden=tuple(net))


ON_POLICY_NET = NetSpec(hidden=(64, 64), activation=nn.Tanh, orthogonal=True)
"""The score-function family's networks: tanh layers, orthogonal weights (policy and value)."""


@dataclass(frozen=True)
class SquashedGaussianHead:
    """The head of :class:`SquashedGaussianActor`: how its distribution is shaped."""

    jacobian: Jacobian = "exact"
    """How ``log(1 - tanh(u)^2)`` is computed (see
    :class:`~helmsman.core.distributions.SquashedGaussian`)."""
    log_std_min: float = LOG_STD_MIN
    """Lower clamp of the log-std."""
    log_std_max: float = LOG_STD_MAX
    """Upper clamp of the log-std."""
    gsde: bool = False
    """gSDE: the head gives the mean alone; the stds are a ``[H, A]`` parameter over the
    features."""


@dataclass(frozen=True)
class GaussianHead:
    """The head of :class:`GaussianActor`: how its distribution is shaped."""

    squash: bool = False
    """A :class:`SquashedGaussian` instead of a Gaussian clipped to the bounds."""
    state_dependent_std: bool = False
    """The log-std from a second head instead of a state-independent parameter."""
    init_log_std: float = 0.0
    """Initial log-std (with gSDE, of the action for features of unit root-mean-square)."""
    gsde: bool = False
    """gSDE: one log-std per (feature, action) pair, the noise matrix's."""


class SquashedGaussianActor(nn.Module):
    """State-dependent squashed Gaussian policy: a trunk and one head for mean and log-std.

    ``forward(obs: [B, obs_dim]) -> (mean, log_std)``, each ``[B, A]``; the log-std is clamped
    by the distribution to ``[log_std_min, log_std_max]``. ``net`` (or bare widths) builds the
    trunk, ReLU layers by default; ``head`` shapes the distribution.
    """

    action_loc: torch.Tensor  # register_action_bounds's buffers, for the type checker
    action_scale: torch.Tensor
    action_low: torch.Tensor
    action_high: torch.Tensor
    obs_norm: nn.Module  # add_obs_norm's

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 net: NetSpec | Sequence[int] = NetSpec(),
                 head: SquashedGaussianHead = SquashedGaussianHead()) -> None:
        super().__init__()
        net = as_spec(net, NetSpec())
        self.trunk = net.body(obs_dim)
        self.gsde = head.gsde
        # With gSDE the head gives the mean alone; the stds are a [H, A] parameter over the
        # trunk's features (SB3's SAC starts them at log-std -3).
        self.head = nn.Linear(self.trunk.out_dim, action_dim if head.gsde else 2 * action_dim)
        if head.gsde:
            features = self.trunk.out_dim
            self.log_std = nn.Parameter(torch.full((features, action_dim), GSDE_INIT_LOG_STD))
        self.action_dim = action_dim
        self.jacobian: Jacobian = head.jacobian
        self.log_std_min, self.log_std_max = head.log_std_min, head.log_std_max
        register_action_bounds(self, low, high)
        add_obs_norm(self, obs_dim, net.norm_obs)
        net.init_(self.trunk)
        net.init_(self.head, HEAD_GAIN)

    def forward(self, obs: Observations) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(obs)
        if self.gsde:  # the Gaussian of gSDE's noise z @ theta: variance z^2 @ sigma^2 (z detached)
            return self.head(h).float(), gsde_log_std(h, self.log_std)
        mean, log_std = self.head(h).float().chunk(2, dim=-1)  # float32 under bf16 autocast
        return mean, log_std

    def dist(self, obs: Observations) -> SquashedGaussian:
        """The policy at ``obs`` on the normalized action space ``[-1, 1]``."""
        mean, log_std = self(obs)
        return SquashedGaussian(
            mean, log_std, -1.0, 1.0, self.jacobian, self.log_std_min, self.log_std_max
        )

    def to_env(self, action_unit: torch.Tensor) -> torch.Tensor:
        """Map normalized actions ``[-1, 1]`` onto the environment's bounds."""
        return to_bounds(self, action_unit)

    def deterministic_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic policy ``c + s * tanh(mu(obs))`` in env units, ``[B, obs_dim] ->
        [B, A]``.

        Pure tensor code (no NumPy, no branches on values), so it traces for export. ``obs`` is
        raw: the observation normalizer, when the actor has one, is applied here.
        """
        mean, _ = self(self.obs_norm(obs))
        return self.to_env(torch.tanh(mean))

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """One action (or a batch) in the environment's units, from raw observations."""

        def action(obs_t: torch.Tensor) -> torch.Tensor:
            if deterministic:
                return self.deterministic_action(obs_t)
            return self.to_env(self.dist(self.obs_norm(obs_t)).sample()[0])

        return numpy_policy_call(obs, self.action_loc.device, action, frame_shape(self))


class DeterministicActor(nn.Module):
    """TD3's and DDPG's policy ``a = tanh(mu(obs))`` on ``[-1, 1]^A``, ``forward(obs: [B, obs_dim])
    -> [B, A]``; ``mu`` is the body ``net`` builds (ReLU layers by default) with a linear output
    layer."""

    action_loc: torch.Tensor  # register_action_bounds's buffers, for the type checker
    action_scale: torch.Tensor
    action_low: torch.Tensor
    action_high: torch.Tensor
    obs_norm: nn.Module  # add_obs_norm's

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 net: NetSpec | Sequence[int] = NetSpec()) -> None:
        super().__init__()
        net = as_spec(net, NetSpec())
        self.net = net.init_(net.body(obs_dim, action_dim), last_gain=HEAD_GAIN)
        self.action_dim = action_dim
        register_action_bounds(self, low, high)
        add_obs_norm(self, obs_dim, net.norm_obs)

    def forward(self, obs: Observations) -> torch.Tensor:
        return torch.tanh(self.net(obs).float())  # float32 under bf16 autocast

    def to_env(self, action_unit: torch.Tensor) -> torch.Tensor:
        """Map normalized actions ``[-1, 1]`` onto the environment's bounds."""
        return to_bounds(self, action_unit)

    def deterministic_action(self, obs: torch.Tensor) -> torch.Tensor:
        """``c + s * tanh(mu(obs))`` in env units: ``[B, obs_dim] -> [B, A]`` (traces for export);
        ``obs`` is raw (the normalizer, when the actor has one, is applied here)."""
        return self.to_env(self(self.obs_norm(obs)))

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """One action (or a batch) in the environment's units. The policy is deterministic: the
        flag is accepted for the common interface, and exploration noise belongs to training."""
        return numpy_policy_call(obs, self.action_loc.device, self.deterministic_action,
                                 frame_shape(self))


def _stacked_linear(n: int, fan_in: int, fan_out: int) -> tuple[nn.Parameter, nn.Parameter]:
    """``n`` members' ``[n, fan_in, fan_out]`` weights and ``[n, 1, fan_out]`` biases, each
    uniform in ``+-1/sqrt(fan_in)`` as an ``nn.Linear``'s."""
    bound = 1.0 / math.sqrt(fan_in)
    weight, bias = torch.empty(n, fan_in, fan_out), torch.empty(n, 1, fan_out)
    return nn.Parameter(weight.uniform_(-bound, bound)), nn.Parameter(bias.uniform_(-bound, bound))


Take = Callable[[torch.Tensor], torch.Tensor]
"""How an ensemble's forward reads a stacked parameter: the first members, detached or not."""


def _stacked_norm(x: torch.Tensor, g: torch.Tensor, s: torch.Tensor, take: Take) -> torch.Tensor:
    """LayerNorm over the features with each member's affine ``[n, 1, F]`` parameters."""
    return torch.addcmul(take(s), F.layer_norm(x, x.shape[-1:]), take(g))


class EnsembleResidualBlock(nn.Module):
    """:class:`ResidualBlock` for ``n`` ensemble members at once: stacked ``[n, ...]`` parameters,
    the members' matmuls batched as :class:`CriticEnsemble`'s plain layers are."""

    def __init__(self, n: int, width: int, layer_norm: bool) -> None:
        super().__init__()
        inner = RESIDUAL_EXPANSION * width
        self.norm_weight = nn.Parameter(torch.ones(n, 1, width))
        self.norm_bias = nn.Parameter(torch.zeros(n, 1, width))
        self.inner_weight, self.inner_bias = _stacked_linear(n, width, inner)
        self.outer_weight, self.outer_bias = _stacked_linear(n, inner, width)
        self.inner_norm = nn.ParameterList(
            [nn.Parameter(torch.ones(n, 1, inner)), nn.Parameter(torch.zeros(n, 1, inner))]
            if layer_norm else [])

    def forward(self, x: torch.Tensor, activation: Take, take: Take) -> torch.Tensor:
        """``x + MLP(LayerNorm(x))`` for ``x: [n, B, w]``."""
        h = _stacked_norm(x, self.norm_weight, self.norm_bias, take)
        h = torch.baddbmm(take(self.inner_bias), h, take(self.inner_weight))
        if self.inner_norm:
            h = _stacked_norm(h, self.inner_norm[0], self.inner_norm[1], take)
        h = activation(h)
        return x + torch.baddbmm(take(self.outer_bias), h, take(self.outer_weight))


class CriticEnsemble(nn.Module):
    """``n`` independent Q networks evaluated together: ``forward(obs, action) -> [n, B]``
    (``[n, B, out_dim]`` when ``out_dim > 1``, a distributional critic's quantiles).

    The members' weights are stacked (``[n, in, out]`` per layer) so a forward pass is one
    batched matmul per layer instead of ``n`` modules called in turn. Each member is
    initialised like an ``nn.Linear`` stack (uniform in ``+-1/sqrt(fan_in)``), independently.
    An encoder in ``net`` is one module shared by the members (the features of ``obs``, which
    every member reads beside the action).

    Options of ``net``, all off by default (the parameters, their order and the outputs are then
    those of the plain ensemble):

    - ``dropout`` and ``layer_norm``: DroQ's Q-function (Hiraoka et al. 2021, arXiv 2110.02034,
      Fig. 1), ``Linear -> Dropout -> LayerNorm -> ReLU`` on every hidden layer, with each
      member's LayerNorm affine parameters stacked ``[n, 1, H]`` like the weights. Dropout acts
      in training mode only (``module.train()``, the default), with its own mask per member.
    - ``batch_renorm``: CrossQ's critic (Bhatt et al. 2024, arXiv 1902.05605), a
      :class:`BatchRenorm` before every linear layer (on the input, then after each hidden
      ReLU), per member. Training mode normalizes with the batch's statistics and updates the
      running ones; eval mode uses the running ones.
    - ``orthogonal``: each member's weights orthogonal, as ``nn.Linear`` layers' would be.
    """

    def __init__(self, obs_dim: int, action_dim: int, net: NetSpec | Sequence[int] = NetSpec(),
                 n: int = 2, out_dim: int = 1) -> None:
        super().__init__()
        net = as_spec(net, NetSpec())
        self.n, self.out_dim = n, out_dim
        self.dropout = net.dropout
        self.encoder = net.make_encoder(obs_dim)  # None for flat observations: no module
        features = obs_dim if self.encoder is None else cast(int, self.encoder.out_dim)
        # Residual: an embedding linear layer and the head here, SimBa's blocks in `blocks`.
        hidden = net.hidden[:1] if net.residual else net.hidden
        dims = [features + action_dim, *hidden, out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:], strict=True):
            weight, bias = _stacked_linear(n, fan_in, fan_out)
            self.weights.append(weight)
            self.biases.append(bias)
        # Created after the linear layers (and empty when off): the plain layout is unchanged.
        normed = net.hidden if net.layer_norm and not net.residual else ()
        if net.residual:  # the blocks, then the final LayerNorm's affine parameters
            w = hidden[0]
            self.blocks = nn.ModuleList(
                [EnsembleResidualBlock(n, w, net.layer_norm) for _ in net.hidden])
            self.final_norm = nn.ParameterList(
                [nn.Parameter(torch.ones(n, 1, w)), nn.Parameter(torch.zeros(n, 1, w))])
        self.norm_weights = nn.ParameterList([nn.Parameter(torch.ones(n, 1, h)) for h in normed])
        self.norm_biases = nn.ParameterList([nn.Parameter(torch.zeros(n, 1, h)) for h in normed])
        renormed = dims[:-1] if net.batch_renorm is not None else []
        settings = cast(RenormSettings, net.batch_renorm)  # read only where it is not None
        self.renorms = nn.ModuleList([BatchRenorm(d, n, settings) for d in renormed])
        self.activation = _FUNCTIONAL.get(net.activation) or net.activation()
        if net.orthogonal:
            self._orthogonal_()

    @torch.no_grad()
    def _orthogonal_(self) -> None:
        """Each member's ``[in, out]`` weights as an orthogonal ``nn.Linear`` weight ``[out, in]``
        (gain sqrt 2, the output layer's :data:`VALUE_GAIN`), zero biases."""
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            for member in w:
                nn.init.orthogonal_(member.T, VALUE_GAIN if i == last else math.sqrt(2.0))
            b.zero_()

    def forward(self, obs: Observations, action: torch.Tensor, detach: bool = False,
                members: int | None = None) -> torch.Tensor:
        """Q-values ``[n, B]`` (or ``[n, B, out_dim]``) for ``obs: [B, obs_dim]`` and
        ``action: [B, A]`` (normalized).

        With ``detach=True`` the parameters enter the graph detached: gradients reach the
        action (SAC's and TD3's actor losses need them) but never the critic's weights (nor its
        encoder's, whose features are detached).
        ``members=k`` evaluates only the first ``k`` members (TD3's actor reads ``Q_1`` alone:
        the other members' products would be wasted); not with batch renormalization.
        """
        if members is not None and self.renorms:
            raise ValueError("members= is not supported with batch renormalization")
        if isinstance(obs, Encoded):  # the encoder's features, computed already
            obs = obs.features
        elif self.encoder is not None:
            obs = self.encoder(obs).detach() if detach else self.encoder(obs)
        x = torch.cat([obs, action], dim=-1)  # [B, D], the same input for every member
        if hasattr(self, "blocks"):
            x = self._residual(x, detach, members)
            return x.squeeze(-1) if self.out_dim == 1 else x
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if members is not None:
                w, b = w[:members], b[:members]
            if detach:
                w, b = w.detach(), b.detach()
            if self.renorms:
                x = self.renorms[i](x, detach)  # a shared [B, D] input becomes [n, B, D] here
            # [B, D] @ [n, D, H] broadcasts to [n, B, H] on the first layer.
            x = torch.baddbmm(b, x, w) if x.ndim == 3 else torch.matmul(x, w) + b
            if i < last:
                if self.dropout > 0.0:
                    x = F.dropout(x, self.dropout, self.training)
                if self.norm_weights:
                    g, s = self.norm_weights[i], self.norm_biases[i]
                    if members is not None:
                        g, s = g[:members], s[:members]
                    if detach:
                        g, s = g.detach(), s.detach()
                    x = torch.addcmul(s, F.layer_norm(x, x.shape[-1:]), g)
                x = self.activation(x)
        x = x.float()  # float32 under bf16 autocast: targets and losses are float32
        return x.squeeze(-1) if self.out_dim == 1 else x


    def _residual(self, x: torch.Tensor, detach: bool, members: int | None) -> torch.Tensor:
        """SimBa's critic on ``x: [B, D]``: embedding, blocks, LayerNorm, head (float32)."""

        def take(p: torch.Tensor) -> torch.Tensor:
            p = p if members is None else p[:members]
            return p.detach() if detach else p

        x = torch.matmul(x, take(self.weights[0])) + take(self.biases[0])  # [n, B, w]
        for block in self.blocks:
            x = block(x, self.activation, take)
        x = _stacked_norm(x, self.final_norm[0], self.final_norm[1], take)
        return torch.baddbmm(take(self.biases[1]), x, take(self.weights[1])).float()


class GaussianActor(nn.Module):
    """The score-function family's Gaussian policy, on the normalized action space ``[-1, 1]^A``
    (:class:`BetaActor` is the bounded alternative).

    - ``squash=False`` (default): a :class:`DiagGaussian`. The env gets the sample *clipped* to
      ``[-1, 1]`` (then mapped onto its bounds); the rollout keeps the unclipped sample and its
      log-probability, so the likelihood ratio is that of the distribution actually sampled.
    - ``squash=True``: a :class:`SquashedGaussian` on ``[-1, 1]``; the rollout keeps the
      pre-tanh ``u`` and scores it with ``log_prob_latent`` (exact ratio, no atanh).

    The log-std is a state-independent parameter ``[A]`` (default) or, with
    ``state_dependent_std``, a second head (both are :class:`GaussianHead` fields; ``net``, by
    default :data:`ON_POLICY_NET`, builds the trunk). Observation normalization (an
    :class:`~helmsman.core.normalize.ObsNormalizer`, identity when disabled) is part of the module,
    so
    :meth:`act` takes raw observations and a saved ``state_dict`` carries the statistics.
    :meth:`dist` and :meth:`value`-style callers take *normalized* observations.
    """

    action_loc: torch.Tensor  # register_action_bounds's buffers, for the type checker
    action_scale: torch.Tensor
    action_low: torch.Tensor
    action_high: torch.Tensor

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        low: np.ndarray,
        high: np.ndarray,
        net: NetSpec | Sequence[int] = ON_POLICY_NET,
        head: GaussianHead = GaussianHead(),
    ) -> None:
        super().__init__()
        net = as_spec(net, ON_POLICY_NET)
        self.obs_norm = ObsNormalizer(obs_dim, net.norm_obs)
        self.trunk = net.body(obs_dim)
        width = self.trunk.out_dim
        self.mean_head = nn.Linear(width, action_dim)
        net.init_(self.trunk)
        net.init_(self.mean_head, HEAD_GAIN)
        self.squash, self.state_dependent_std = head.squash, head.state_dependent_std
        self.gsde = head.gsde
        if head.gsde:  # one log-std per (feature, action) pair: gSDE's noise matrix has these stds
            # sigma_a(s) = ||z(s) * sigma_a||: starting every sigma at exp(init_log_std) / sqrt(H)
            # makes it exp(init_log_std) * rms(z), the plain policy's std for unit-scale features.
            # At exp(init_log_std) itself (SB3's PPO) it is sqrt(H) rms(z) times that, most samples
            # then clipped at the bounds (benchmarks/RESULTS.md).
            start = float(head.init_log_std) - 0.5 * math.log(width)
            self.log_std = nn.Parameter(torch.full((width, action_dim), start))
        elif head.state_dependent_std:
            self.log_std_head = nn.Linear(width, action_dim)
            net.init_(self.log_std_head, HEAD_GAIN)
            nn.init.constant_(self.log_std_head.bias, head.init_log_std)
        else:
            self.log_std = nn.Parameter(torch.full((action_dim,), float(head.init_log_std)))
        register_action_bounds(self, low, high)

    def dist(self, obs: torch.Tensor) -> DiagGaussian | SquashedGaussian:
        """The policy at normalized ``obs: [B, obs_dim]``, on ``[-1, 1]`` (batch ``[B, A]``).

        With gSDE (Raffin et al. 2022, arXiv 2005.05719) the exploration noise is ``z(s) @ theta``,
        ``z`` the trunk's features (detached, as SB3's default) and ``theta ~ N(0, sigma^2)`` a
        ``[H, A]`` matrix held for several steps (:meth:`gsde_noise`); at a state the action is
        then Gaussian with variance ``sigma_a(s)^2 = sum_j z_j(s)^2 sigma_ja^2``, the distribution
        returned here, whose log-probability scores the stored sample."""
        h = self.trunk(obs)
        mean = self.mean_head(h)
        if self.gsde:
            log_std = gsde_log_std(h, self.log_std)  # [B, A]
        else:
            log_std = self.log_std_head(h) if self.state_dependent_std else self.log_std
        if self.squash:
            return SquashedGaussian(mean, log_std, -1.0, 1.0)
        return DiagGaussian(mean, log_std)

    def gsde_matrix(self, n: int) -> torch.Tensor:
        """``n`` fresh gSDE noise matrices ``theta ~ N(0, sigma^2)``, ``[n, H, A]`` (torch's
        generator)."""
        std = self.log_std.detach().exp()
        return std * torch.randn((n, *std.shape), device=std.device, dtype=std.dtype)

    def gsde_sample(
        self, obs: torch.Tensor, dist: DiagGaussian | SquashedGaussian, theta: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(stored sample, log_prob)`` with gSDE: env ``i``'s sample is ``mu(s_i) + z(s_i) @
        theta_i`` (``obs: [N, obs_dim]`` normalized, ``theta: [N, H, A]``), scored by ``dist``; the
        noise rescaled where ``dist`` clamps its std (:func:`gsde_rescaled`), so the sample is
        drawn from the distribution that scores it."""
        z = self.trunk(obs).detach()  # [N, H]
        base = self.base_dist(dist)
        noise = torch.bmm(z.unsqueeze(1), theta).squeeze(1)
        x = base.mean + gsde_rescaled(noise, z, self.log_std, base.log_std)
        return x, self.log_prob(dist, x)

    def log_prob(self, dist: DiagGaussian | SquashedGaussian, sample: torch.Tensor) -> torch.Tensor:
        """``log pi`` of a stored sample ``[B, A]`` (unclipped Gaussian sample or pre-tanh ``u``):
        ``[B]``."""
        if isinstance(dist, SquashedGaussian):
            return dist.log_prob_latent(sample)
        return dist.log_prob(sample)

    def sample(self, dist: DiagGaussian | SquashedGaussian) -> tuple[torch.Tensor, torch.Tensor]:
        """``(stored sample, log_prob)``: what the rollout buffer keeps."""
        base = dist.base if isinstance(dist, SquashedGaussian) else dist
        x = base.sample()
        return x, self.log_prob(dist, x)

    def to_unit(self, sample: torch.Tensor) -> torch.Tensor:
        """The action on ``[-1, 1]`` a stored sample stands for: clipped, or squashed."""
        return torch.tanh(sample) if self.squash else torch.clamp(sample, -1.0, 1.0)

    def to_env(self, sample: torch.Tensor) -> torch.Tensor:
        """The env action for a stored sample ``[..., A]``: inside the env's bounds."""
        return to_bounds(self, self.to_unit(sample))

    def base_dist(self, dist: DiagGaussian | SquashedGaussian) -> DiagGaussian:
        """The Gaussian under ``dist``: its analytic KL and entropy are the policy's (tanh is a
        bijection, so KL is unchanged by it)."""
        return dist.base if isinstance(dist, SquashedGaussian) else dist

    def deterministic_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic policy in env units from *raw* ``obs: [B, obs_dim]``: normalization,
        the Gaussian's mean, then clip or tanh onto the bounds. Pure tensor code: it traces for
        export."""
        return self.to_env(self.base_dist(self.dist(self.obs_norm(obs))).mean)

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """One action (or a batch) in the environment's units, from *raw* observations."""

        def action(obs_t: torch.Tensor) -> torch.Tensor:
            if deterministic:
                return self.deterministic_action(obs_t)
            return self.to_env(self.base_dist(self.dist(self.obs_norm(obs_t))).sample())

        return numpy_policy_call(obs, self.action_loc.device, action, frame_shape(self))


class BetaActor(nn.Module):
    """The score-function family's Beta policy (Chou et al. 2017), on the normalized action space
    ``[-1, 1]^A``: a :class:`~helmsman.core.distributions.Beta` per dimension with ``alpha, beta = 1
    + softplus(head(trunk(obs)))``, unimodal and finite at the bounds.

    Both concentrations come from one state-dependent head ``[B, 2A]``, initialised near zero
    (orthogonal, gain 0.01), so the initial policy is ``Beta(1 + log 2, 1 + log 2)`` in every state:
    centred, with a standard deviation of 0.48 on ``[-1, 1]``. The rollout keeps the latent ``x`` in
    ``(0, 1)`` (precise near the lower bound, where ``2x - 1`` would round to -1 in float32) and
    scores it with ``log_prob_latent``; every action it stands for lies inside the bounds, so none
    is clipped. The deterministic action is the mean, ``(alpha - beta) / (alpha + beta)`` on
    ``[-1, 1]``: always inside the bounds and smooth in the weights (the mode
    ``(alpha - 1) / (alpha + beta - 2)`` is 0/0 where both concentrations reach 1). The
    :class:`GaussianActor` interface otherwise: :meth:`act` takes raw observations, :meth:`dist`
    normalized ones, and the observation statistics travel in the ``state_dict``. SAC's Beta actor
    is the same module built from SAC's spec: a ReLU trunk in PyTorch's default initialization
    (``NetSpec()``, as its squashed-Gaussian actor).
    """

    action_loc: torch.Tensor  # register_action_bounds's buffers, for the type checker
    action_scale: torch.Tensor
    action_low: torch.Tensor
    action_high: torch.Tensor

    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 net: NetSpec | Sequence[int] = ON_POLICY_NET) -> None:
        super().__init__()
        net = as_spec(net, ON_POLICY_NET)
        self.obs_norm = ObsNormalizer(obs_dim, net.norm_obs)
        self.trunk = net.body(obs_dim)
        self.head = nn.Linear(self.trunk.out_dim, 2 * action_dim)
        self.action_dim = action_dim
        net.init_(self.trunk)
        net.init_(self.head, HEAD_GAIN)
        register_action_bounds(self, low, high)

    def dist(self, obs: Observations) -> Beta:
        """The policy at normalized ``obs: [B, obs_dim]``, on ``[-1, 1]`` (batch ``[B, A]``)."""
        raw = self.head(self.trunk(obs)).float()  # float32 under bf16 autocast
        raw_alpha, raw_beta = raw.chunk(2, dim=-1)
        return Beta.unimodal(raw_alpha, raw_beta, -1.0, 1.0)

    def log_prob(self, dist: Beta, sample: torch.Tensor) -> torch.Tensor:
        """``log pi`` of a stored latent ``x: [B, A]`` in ``(0, 1)``: ``[B]`` (with the affine
        ``log 2`` per dimension)."""
        return dist.log_prob_latent(sample)

    def sample(self, dist: Beta) -> tuple[torch.Tensor, torch.Tensor]:
        """``(stored x, log_prob)``: what the rollout buffer keeps."""
        x = dist.sample_latent()
        return x, dist.log_prob_latent(x)

    def to_unit(self, sample: torch.Tensor) -> torch.Tensor:
        """The action on ``[-1, 1]`` a stored ``x`` stands for, ``2x - 1`` (inside the bounds)."""
        return (2.0 * sample - 1.0).clamp(-1.0, 1.0)

    def to_env(self, sample: torch.Tensor) -> torch.Tensor:
        """The env action for a stored ``x: [..., A]``: inside the env's bounds."""
        return to_bounds(self, self.to_unit(sample))

    def base_dist(self, dist: Beta) -> Beta:
        """The distribution whose analytic entropy and KL are the policy's: the Beta itself."""
        return dist

    def deterministic_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The mean action in env units from *raw* ``obs: [B, obs_dim]``: normalization, the
        concentrations, ``(alpha - beta) / (alpha + beta)``, then the bounds. Pure tensor code: it
        traces for export."""
        return to_bounds(self, self.dist(self.obs_norm(obs)).mean)

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """One action (or a batch) in the environment's units, from *raw* observations."""

        def action(obs_t: torch.Tensor) -> torch.Tensor:
            if deterministic:
                return self.deterministic_action(obs_t)
            return self.to_env(self.dist(self.obs_norm(obs_t)).sample_latent())

        return numpy_policy_call(obs, self.action_loc.device, action, frame_shape(self))


OnPolicyActor = GaussianActor | BetaActor
"""What :mod:`helmsman.training.onpolicy` trains: ``dist``, ``sample``, ``log_prob``, ``to_env``,
``base_dist``, ``deterministic_action``, ``act`` and an ``obs_norm``."""


# -- image encoders -------------------------------------------------------------------------------
ImageLayout = Literal["hwc", "chw"]


def image_layout(space: Any) -> ImageLayout | None:
    """``"hwc"`` or ``"chw"`` for an image observation space, ``None`` for any other.

    An image is a 3-D ``uint8`` Box on ``[0, 255]`` (what Gymnasium's renderers, its pixel
    wrappers and the DeepMind Control Suite's pixel envs give). The channels are the axis of the
    smallest size, as Stable-Baselines3 reads them: ``(84, 84, 3)`` is HWC, ``(9, 84, 84)`` (three
    stacked RGB frames) CHW; a tie (a cube) reads as CHW."""
    shape = getattr(space, "shape", None)
    if getattr(space, "dtype", None) != np.uint8 or shape is None or len(shape) != 3:
        return None
    low, high = np.asarray(space.low), np.asarray(space.high)
    if not (np.all(low == 0) and np.all(high == 255)):
        return None
    return "chw" if int(np.argmin(shape)) == 0 else "hwc"


class PixelEncoder(nn.Module):
    """The shared front of the image encoders: raw frames ``[B, *shape]`` (``uint8``, or floats
    on ``[0, 255]``) scaled to ``[0, 1]`` and put channels-first, then the subclass's ``conv``
    stack and ``head``. Scaling inside the network means an exported policy takes the camera's
    ``uint8`` frames as they come; the convolutions see the same numbers in training and on the
    robot."""

    conv: nn.Module
    head: nn.Module

    def __init__(self, shape: Sequence[int], layout: ImageLayout | None = None) -> None:
        super().__init__()
        shape = tuple(int(s) for s in shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"an image encoder takes a 3-D frame shape (H, W, C or C, H, W), "
                             f"got {shape}")
        self.layout: ImageLayout = layout or ("chw" if int(np.argmin(shape)) == 0 else "hwc")
        self.shape = shape
        self.channels = shape[0] if self.layout == "chw" else shape[2]

    def scaled(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs: [B, *shape]`` (or flattened, ``[B, H * W * C]``) as float32 ``[B, C, H, W]`` on
        ``[0, 1]``."""
        if obs.ndim == 2:
            obs = obs.reshape(-1, *self.shape)
        x = obs.to(torch.float32) / 255.0
        return x.permute(0, 3, 1, 2) if self.layout == "hwc" else x

    def _flat_size(self, conv: nn.Module) -> int:
        """Features out of ``conv`` for one frame (a forward of zeros: no random draws)."""
        with torch.no_grad():
            frame = torch.zeros(1, *self.shape, dtype=torch.uint8)
            try:
                return int(conv(self.scaled(frame)).flatten(1).shape[1])
            except RuntimeError:  # a kernel larger than what is left of the frame
                raise ValueError(f"frames of shape {self.shape} are too small for the "
                                 f"{type(self).__name__} encoder's convolutions") from None

    def convolved(self, obs: torch.Tensor) -> torch.Tensor:
        """``[B, flat]``: the ``conv`` stack's output at ``obs``, before the ``head``."""
        return self.conv(self.scaled(obs)).flatten(1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.convolved(obs))


class DrQEncoder(PixelEncoder):
    """The convolutional encoder of SAC-AE (Yarats et al. 2019, arXiv 1910.01741) and DrQ
    (Kostrikov, Yarats and Fergus 2020, arXiv 2004.13649): four 3x3 convolutions of 32 channels
    (the first of stride 2, the rest 1), each followed by a ReLU, then a linear layer to
    ``features`` (50), a LayerNorm and a tanh. The bounded, normalized features keep the critic's
    input on one scale while the encoder learns; ``[B, *shape] -> [B, features]``."""

    def __init__(self, shape: Sequence[int], layout: ImageLayout | None = None,
                 features: int = 50, channels: int = 32, layers: int = 4) -> None:
        super().__init__(shape, layout)
        convs: list[nn.Module] = []
        last = self.channels
        for i in range(layers):
            convs += [nn.Conv2d(last, channels, 3, stride=2 if i == 0 else 1), nn.ReLU()]
            last = channels
        self.conv = nn.Sequential(*convs)
        self.head = nn.Sequential(nn.Linear(self._flat_size(self.conv), features),
                                  nn.LayerNorm(features), nn.Tanh())
        self.out_dim = features


class NatureCNN(PixelEncoder):
    """The DQN encoder of Mnih et al. 2015 ("Human-level control through deep reinforcement
    learning", Nature): 8x8 stride 4 (32), 4x4 stride 2 (64) and 3x3 stride 1 (64) convolutions
    with ReLUs, then a linear layer to ``features`` (512) and a ReLU; Stable-Baselines3's
    ``CnnPolicy`` default. ``[B, *shape] -> [B, features]``."""

    def __init__(self, shape: Sequence[int], layout: ImageLayout | None = None,
                 features: int = 512) -> None:
        super().__init__(shape, layout)
        self.conv = nn.Sequential(
            nn.Conv2d(self.channels, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
        )
        self.head = nn.Sequential(nn.Linear(self._flat_size(self.conv), features), nn.ReLU())
        self.out_dim = features


IMAGE_ENCODERS: dict[str, type[PixelEncoder]] = {"drq": DrQEncoder, "nature": NatureCNN}
"""The image encoders by name (``drq``, the default, and ``nature``)."""


def image_encoder(space: Any, kind: str = "drq") -> EncoderFactory:
    """The :data:`EncoderFactory` of an image observation space: each network it is called for
    gets its own ``kind`` encoder for the space's frames (the ``obs_dim`` it is called with is the
    flat size, which the frame shape fixes already)."""
    layout = image_layout(space)
    if layout is None:
        raise ValueError(f"not an image observation space (a 3-D uint8 Box on [0, 255]): {space}")
    if kind not in IMAGE_ENCODERS:
        raise ValueError(f"unknown image encoder {kind!r}; choose one of "
                         f"{', '.join(IMAGE_ENCODERS)}")
    return functools.partial(_image_encoder, IMAGE_ENCODERS[kind], tuple(space.shape), layout)


def _image_encoder(cls: type[PixelEncoder], shape: tuple[int, ...], layout: ImageLayout,
                   obs_dim: int) -> PixelEncoder:
    if obs_dim != math.prod(shape):
        raise ValueError(f"the image encoder of frames {shape} was called for {obs_dim} inputs")
    return cls(shape, layout)
