"""Exploration noise: white, colored (pink), Ornstein-Uhlenbeck and gSDE, one process per env.

Off-policy exploration scales a unit-variance draw ``n_t``: TD3/DDPG act
``clip(mu(s) + sigma n_t)``, SAC, CrossQ and TQC ``tanh(mu(s) + sigma(s) n_t)``. White noise
draws ``n_t`` i.i.d.; temporally correlated noise explores further within an episode. Pink noise
(``1/f``) is the default recommendation of Eberhard et al., "Pink Noise Is All You Need" (ICLR
2023): between white (too little drift) and Ornstein-Uhlenbeck/red (too much). gSDE (Raffin et
al. 2022) makes the noise a function of the state, through a matrix held over several steps
(:class:`GsdeNoise` off-policy, :class:`GsdeMatrices` on-policy).

Noise attaches in one place each: :func:`noise_bank` makes a run's processes from its config,
one per env; the collector (:class:`~helmsman.training.collector.Collector`) calls
:meth:`NoiseBank.reset` at each env's episode start and checkpoints :meth:`NoiseBank.state_dict`, so
resume is exact; the algorithm's ``explore`` scales the draws.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, cast

import numpy as np
import torch

from helmsman.errors import HelmsmanError
from helmsman.training.config import RunSettings

KINDS = ("white", "pink", "ou")
DEFAULT_CHUNK = 1000
"""Length of a colored sequence when the env has no time limit (and ``noise_chunk`` is 0)."""
OU_THETA, OU_DT = 0.15, 1e-2
"""Ornstein-Uhlenbeck mean reversion and time step, as in DDPG (Lillicrap et al. 2015)."""
_STREAM = 0x6E6F697365  # "noise": keeps the noise's stream apart from all else the run seed seeds


@dataclass(frozen=True)
class NoiseSettings(RunSettings):
    """The exploration-noise fields of the algorithms that take them (TD3/DDPG, SAC, CrossQ,
    TQC)."""

    noise: str = "white"
    """Exploration noise during collection: white (i.i.d. Gaussian), pink (1/f, Eberhard et al.
    2023) or ou (Ornstein-Uhlenbeck, theta 0.15, dt 0.01), unit variance; scaled by
    exploration_noise (TD3/DDPG) or the policy's std before tanh (SAC, CrossQ, TQC)."""
    noise_beta: float = 1.0
    """Exponent of --noise pink's 1/f^beta power spectrum (1: pink; 0: white; 2: red/Brownian)."""
    noise_chunk: int = 0
    """Length of a pink sequence drawn at each episode start, and again when used up (0: the env's
    time limit, else 1000)."""

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (self.noise in KINDS, f"noise must be one of {', '.join(KINDS)}, not {self.noise!r}"),
            (math.isfinite(self.noise_beta), "noise_beta must be a finite number"),
            (self.noise_chunk >= 0, "noise_chunk must be 0 (the env's time limit) or more"),
        ]

    def warnings(self) -> list[str]:
        found = super().warnings()
        if self.noise != "pink" and (self.noise_beta != 1.0 or self.noise_chunk):
            found.append(
                f"noise_beta and noise_chunk shape --noise pink only; "
                f"with --noise {self.noise} they do nothing."
            )
        return found

    def make_noise(self, action_dim: int, time_limit: int | None, index: int = 0) -> NoiseProcess:
        """The process of env ``index``: seeded from ``(seed, index)``; a pink sequence is
        ``noise_chunk`` long, else ``time_limit`` (the env's ``max_episode_steps``), else 1000."""
        seed = noise_seed(self.seed, index)
        if self.noise == "pink":
            length = self.noise_chunk or time_limit or DEFAULT_CHUNK
            return ColoredNoise(action_dim, length, self.noise_beta, seed)
        if self.noise == "ou":
            return OrnsteinUhlenbeckNoise(action_dim, seed)
        return WhiteNoise()


class NoiseProcess(Protocol):
    """One env's exploration noise: a unit-variance ``[A]`` draw per step."""

    kind: str

    def sample(self, like: torch.Tensor) -> torch.Tensor:
        """The next draw ``n_t``, with ``like``'s shape ``[A]``, dtype and device."""
        ...

    def reset(self) -> None:
        """An episode starts: the next draw begins a fresh sequence."""
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def noise_seed(seed: int, index: int = 0) -> int:
    """A 64-bit seed for env ``index``'s noise, derived from the run ``seed`` by NumPy's
    ``SeedSequence`` (independent of torch's global stream, which the run seeds with ``seed``
    itself)."""
    return int(np.random.SeedSequence([seed, index, _STREAM]).generate_state(1, np.uint64)[0])


def _check_kind(state: dict[str, Any], kind: str) -> None:
    if state.get("kind") != kind:
        raise HelmsmanError(
            f"the checkpoint's exploration noise is {state.get('kind')!r}, "
            f"not {kind!r}; resume with the run's own --noise."
        )


class WhiteNoise:
    """I.i.d. ``N(0, 1)`` from torch's global generator, as ``torch.randn_like(like)``: exactly the
    draws helmsman made before noise processes existed. That generator is seeded by the run and
    restored from the checkpoint with the other RNG states, so this process has no state of its
    own."""

    kind = "white"

    def sample(self, like: torch.Tensor) -> torch.Tensor:
        return torch.randn_like(like)

    def reset(self) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {"kind": self.kind}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        _check_kind(state, self.kind)


def colored_sequence(
    length: int, dims: int, beta: float, generator: torch.Generator
) -> torch.Tensor:
    """``dims`` independent Gaussian sequences with power spectrum ``∝ 1/f^beta``:
    ``[length, dims]``, float64, stationary with variance exactly 1 at every step (Timmer & Koenig
    1995).

    Each frequency ``f_k = k / length`` of the real FFT gets ``s_k (a_k + i b_k)`` with ``a, b ~
    N(0, 1)`` and amplitude ``s_k = f_k^(-beta/2)``; the DC term takes the lowest frequency's
    amplitude (``f_0 = 1 / length``). DC and (even length) Nyquist terms are real with ``sqrt(2) s_k
    a_k``, which makes ``beta = 0`` exactly i.i.d. white noise. The inverse FFT ``y_t = (X_0 + 2
    sum_k Re(X_k e^{2 pi i k t / length}) + X_N (-1)^t) / length`` has variance ``sum_k w_k s_k^2 /
    length^2`` (``w = 2`` for DC and Nyquist, 4 otherwise), which divides it out. """
    f = torch.fft.rfftfreq(length, dtype=torch.float64)  # [K]
    f[0] = 1.0 / length
    amplitude = f.pow(-beta / 2.0)
    draws = torch.randn((2, len(f), dims), dtype=torch.float64, generator=generator)
    draws = draws * amplitude[:, None]
    real, imag = draws[0], draws[1]
    weight = torch.full_like(f, 4.0)
    real_only = [0, len(f) - 1] if length % 2 == 0 else [0]  # DC, and Nyquist for an even length
    real[real_only] *= math.sqrt(2.0)
    imag[real_only] = 0.0
    weight[real_only] = 2.0
    y = torch.fft.irfft(torch.complex(real, imag), n=length, dim=0)  # [length, dims]
    return y / (weight * amplitude.square()).sum().sqrt() * length


class ColoredNoise:
    """Colored (``1/f^beta``, pink for ``beta = 1``) noise, as Eberhard et al. (ICLR 2023) use it: a
    whole sequence of ``length`` steps per action dimension (:func:`colored_sequence`) drawn at an
    episode's start and consumed step by step; an episode longer than ``length`` draws the next
    one. Its own torch generator, seeded with ``seed``, draws the sequences."""

    kind = "pink"

    def __init__(self, action_dim: int, length: int, beta: float = 1.0, seed: int = 0) -> None:
        self.action_dim, self.length, self.beta = action_dim, length, beta
        self.generator = torch.Generator().manual_seed(seed)
        # [L, A]; used up: the next step draws a sequence
        self.sequence = torch.zeros(0, action_dim, dtype=torch.float64)
        self.position = 0

    def sample(self, like: torch.Tensor) -> torch.Tensor:
        if self.position >= len(self.sequence):
            self.sequence = colored_sequence(
                self.length, self.action_dim, self.beta, self.generator
            )
            self.position = 0
        row = self.sequence[self.position]
        self.position += 1
        return row.to(like.device, like.dtype)

    def reset(self) -> None:
        self.position = len(self.sequence)

    def state_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "generator": self.generator.get_state(),
            "sequence": self.sequence.clone(),
            "position": self.position,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        _check_kind(state, self.kind)
        self.generator.set_state(state["generator"])
        self.sequence, self.position = state["sequence"].clone(), int(state["position"])


class OrnsteinUhlenbeckNoise:
    """Ornstein-Uhlenbeck noise ``dx = -theta x dt + sigma dW`` (theta 0.15, dt 0.01, as DDPG's),
    discretized as ``x_{t+1} = a x_t + sqrt(1 - a^2) n_t`` with ``a = 1 - theta dt`` and
    ``n_t ~ N(0, 1)``: the ``sigma`` that makes the stationary variance 1, so the algorithm's scale
    means what it means for white noise; the autocorrelation at lag ``k`` is ``a^k``. An episode
    starts from a stationary draw ``x_0 ~ N(0, 1)`` (DDPG's ``x_0 = 0`` would leave the variance at
    ``1 - a^(2t)``: 0.45 after 200 steps). Its own torch generator, seeded with ``seed``, draws
    ``x_0`` and ``n_t``."""

    kind = "ou"

    def __init__(
        self, action_dim: int, seed: int = 0, theta: float = OU_THETA, dt: float = OU_DT
    ) -> None:
        self.action_dim = action_dim
        self.decay = 1.0 - theta * dt
        self.generator = torch.Generator().manual_seed(seed)
        self.x = torch.zeros(0, dtype=torch.float64)  # [A]; empty: the episode has not drawn yet

    def sample(self, like: torch.Tensor) -> torch.Tensor:
        n = torch.randn(self.action_dim, dtype=torch.float64, generator=self.generator)
        self.x = n if len(self.x) == 0 else self.decay * self.x + math.sqrt(1.0 - self.decay**2) * n
        return self.x.to(like.device, like.dtype)

    def reset(self) -> None:
        self.x = torch.zeros(0, dtype=torch.float64)

    def state_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "generator": self.generator.get_state(), "x": self.x.clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        _check_kind(state, self.kind)
        self.generator.set_state(state["generator"])
        self.x = state["x"].clone()


def gsde_warnings(cfg: Any) -> list[str]:
    """The warning of a config (SAC's, the on-policy algorithms') whose ``gsde_sample_freq`` is
    set away from its default while ``gsde`` is off."""
    default = type(cfg).__dataclass_fields__["gsde_sample_freq"].default
    if not cfg.gsde and cfg.gsde_sample_freq != default:
        return [
            "gsde_sample_freq is how often gSDE draws its noise matrix; "
            "without --gsde it does nothing."
        ]
    return []


class GsdeNoise:
    """gSDE's exploration noise for one env (Raffin et al. 2022, arXiv 2005.05719):
    ``z(s) @ theta``, ``z`` the actor's features at the state and ``theta ~ N(0, sigma^2)`` an
    ``[H, A]`` matrix of the actor's current stds, drawn afresh every ``freq`` env steps
    (``freq = -1``: at each episode start) by its own generator, seeded with ``seed``. The policy
    it explores with is the Gaussian of variance ``z(s)^2 @ sigma^2`` at each state; the matrix
    makes the noise a smooth function of the state, held over steps."""

    kind = "gsde"

    def __init__(self, freq: int = -1, seed: int = 0) -> None:
        self.freq = freq
        self.generator = torch.Generator().manual_seed(seed)
        self.theta = torch.zeros(0)  # [H, A]; empty: the next draw makes one
        self.age = 0  # draws made with the current matrix

    def draw(self, z: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        """``z(s) @ theta``: ``z: [H]``, ``std: [H, A]`` -> ``[A]``."""
        if self.theta.numel() == 0 or (self.freq > 0 and self.age >= self.freq):
            eps = torch.randn(std.shape, generator=self.generator, dtype=torch.float64)
            self.theta, self.age = eps.to(std.device, std.dtype) * std, 0
        self.age += 1
        return z @ self.theta

    def sample(self, like: torch.Tensor) -> torch.Tensor:
        raise HelmsmanError(
            "gSDE's noise depends on the state's features; "
            "the algorithm draws it with NoiseBank.gsde."
        )

    def reset(self) -> None:
        if self.freq < 0:
            self.theta = torch.zeros(0)

    def state_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "generator": self.generator.get_state(),
            "theta": self.theta.cpu().clone(),
            "age": self.age,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        _check_kind(state, self.kind)
        self.generator.set_state(state["generator"])
        self.theta, self.age = state["theta"].clone(), int(state["age"])


def noise_bank(cfg: Any, action_dim: int, time_limit: int | None) -> NoiseBank:
    """The exploration noise of a run's ``cfg.num_envs`` envs, env ``i``'s seeded for ``i``: gSDE's
    matrices with ``cfg.gsde``, else ``cfg.noise`` for an algorithm with :class:`NoiseSettings` (a
    pink sequence as long as the env's ``time_limit``), else white. The collector resets each at
    its env's episode start and checkpoints the bank; the algorithm's ``explore`` scales it."""

    def process(index: int) -> NoiseProcess:
        if getattr(cfg, "gsde", False):
            return GsdeNoise(cfg.gsde_sample_freq, noise_seed(cfg.seed, index))
        if not isinstance(cfg, NoiseSettings):
            return WhiteNoise()
        return cfg.make_noise(action_dim, time_limit, index)

    return NoiseBank([process(i) for i in range(cfg.num_envs)])


class GsdeMatrices:
    """On-policy gSDE's noise matrices ``theta: [N, H, A]``, one per env, drawn by ``draw(n)``
    (the actor's :meth:`~helmsman.core.nets.GaussianActor.gsde_matrix`, from torch's generator)
    every ``freq`` steps of the envs, or with ``freq = -1`` once per rollout, at its first row. The
    checkpoint holds them in its loop entries (``gsde_theta``), so a resumed rollout goes on with
    the matrices it had."""

    def __init__(self, freq: int, draw: Callable[[int], torch.Tensor]) -> None:
        self.freq, self.draw = freq, draw
        self.theta: torch.Tensor | None = None

    def matrices(self, num_envs: int, env_steps: int, row: int) -> torch.Tensor:
        """The matrices of the step ``env_steps`` (steps of each env so far), at row ``row`` of
        the rollout."""
        fresh = row == 0 if self.freq < 0 else env_steps % self.freq == 0
        if fresh or self.theta is None:
            self.theta = self.draw(num_envs)
        return self.theta

    def state(self) -> torch.Tensor | None:
        return None if self.theta is None else self.theta.cpu()

    def load(self, theta: torch.Tensor | None, device: torch.device) -> None:
        self.theta = None if theta is None else theta.to(device)


class NoiseBank:
    """The exploration noise of ``N`` parallel envs, one process each (env ``i``'s seeded for
    ``i``): ``sample(like: [N, A]) -> [N, A]``, a row per env. White noise is one draw of the whole
    ``[N, A]`` from torch's generator (for one env, the numbers a single process draws)."""

    def __init__(self, processes: list[NoiseProcess]) -> None:
        self.processes = list(processes)
        self.kind = self.processes[0].kind

    def sample(self, like: torch.Tensor) -> torch.Tensor:
        if self.kind == "white":
            return torch.randn_like(like)
        return torch.stack([p.sample(row) for p, row in zip(self.processes, like, strict=True)])

    def gsde(self, z: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        """gSDE's noise of every env, ``z: [N, H]`` (each env's features), ``std: [H, A]``:
        ``[N, A]``."""
        processes = cast(list[GsdeNoise], self.processes)  # a gSDE bank's are GsdeNoise
        return torch.stack([p.draw(row, std) for p, row in zip(processes, z, strict=True)])

    def reset(self, index: int | None = None) -> None:
        """Env ``index``'s episode starts (every env's when ``None``)."""
        for i, p in enumerate(self.processes):
            if index is None or i == index:
                p.reset()

    def state_dict(self) -> dict[str, Any]:
        if len(self.processes) == 1:  # the layout of one env's checkpoints
            return self.processes[0].state_dict()
        return {"kind": self.kind, "processes": [p.state_dict() for p in self.processes]}

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        """``None``: a checkpoint from before noise processes, whose only noise was white."""
        states = [{"kind": "white"}] if state is None else state.get("processes", [state])
        if len(states) != len(self.processes):
            raise HelmsmanError(
                f"the checkpoint holds the noise of {len(states)} env(s), "
                f"this run has {len(self.processes)}; "
                f"resume with the run's own --num-envs."
            )
        for p, s in zip(self.processes, states, strict=True):
            p.load_state_dict(s)
