"""The networks users choose: the config fields every algorithm shares for them (widths of the
actor and of the critics, activation, LayerNorm, SimBa's residual blocks, an encoder named by
import path), how a config becomes each network's :class:`~helmsman.core.nets.NetSpec`, and when
an encoder a config names may be imported.

One place for every algorithm: each ``make_actor`` and ``make_critic`` calls :func:`network` with
its own base spec (orthogonal tanh layers on-policy, CrossQ's batch renormalization, DroQ's
dropout), and the fields here fill in the rest. Defaults give each algorithm's networks of
before: the same modules, ``state_dict`` keys, initialization and random draws.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from helmsman.core.nets import ACTIVATIONS, EncoderFactory, NetSpec
from helmsman.errors import HelmsmanError
from helmsman.training.config import RunSettings

Activation = Literal["relu", "tanh", "elu", "silu", "gelu"]
Role = Literal["actor", "critic"]

_PATH = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")


@dataclass(frozen=True)
class NetworkSettings(RunSettings):
    """The network fields of every algorithm's config (``hidden`` itself is the loop's: it sets
    the actor's and the critics' widths unless these are given)."""

    has_actor: ClassVar[bool] = True
    """Whether the algorithm has an actor network (dqn-grid's policy is its Q network's argmax)."""
    residual_conflict: ClassVar[str] = ""
    """Why this algorithm's networks cannot take residual blocks, if they cannot."""

    actor_hidden: tuple[int, ...] = ()
    """Hidden layer widths of the actor: --actor-hidden 256,256 (default: --hidden)."""
    critic_hidden: tuple[int, ...] = ()
    """Hidden layer widths of the critics (the value network on-policy, the Q network of
    dqn-grid): --critic-hidden 512,512 (default: --hidden)."""
    activation: Activation = "relu"
    """Nonlinearity of the hidden layers: relu, tanh, elu, silu or gelu."""
    layer_norm: bool = False
    """LayerNorm after every hidden linear layer of the actor and the critics."""
    residual: bool = False
    """SimBa's residual blocks (Lee et al. 2024) instead of plain layers: one block per hidden
    width (pre-LayerNorm, an MLP 4x as wide, a skip connection), then a LayerNorm; all widths of
    a network equal."""
    encoder: str = ""
    """package.module:function building each network's observation encoder from obs_dim (an
    nn.Module with an int out_dim); helmsman.train(..., encoder=fn) stores fn's path (default:
    none, flat observations as they come)."""

    def widths(self, role: Role) -> tuple[int, ...]:
        """The hidden widths of the actor or of the critics."""
        own = self.actor_hidden if role == "actor" else self.critic_hidden
        return own or getattr(self, "hidden", ())

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (all(w >= 1 for w in self.actor_hidden),
             f"actor_hidden widths must be positive, got {self.actor_hidden}; give e.g. "
             "--actor-hidden 256,256"),
            (all(w >= 1 for w in self.critic_hidden),
             f"critic_hidden widths must be positive, got {self.critic_hidden}; give e.g. "
             "--critic-hidden 256,256"),
            (self.has_actor or not self.actor_hidden,
             f"{self.label} has no actor network (its policy is the argmax of its Q network); "
             "set the Q network's widths with --critic-hidden or --hidden"),
            (not self.encoder or bool(_PATH.match(self.encoder)),
             f"encoder must be package.module:function, got {self.encoder!r}"),
            *self._residual_checks(),
        ]

    def _residual_checks(self) -> list[tuple[bool, str]]:
        if not self.residual:
            return []
        out = [(not self.residual_conflict, f"residual blocks {self.residual_conflict}; drop "
                                             "--residual")]
        for role in ("actor", "critic") if self.has_actor else ("critic",):
            widths = self.widths(role)
            text = ",".join(map(str, widths))
            out.append((len(widths) >= 1, f"residual needs at least one {role} width (one block "
                                          "each); give e.g. --hidden 256,256"))
            out.append((len(set(widths)) <= 1,
                        f"residual blocks need one width throughout (a skip adds a block's input "
                        f"to its output), got {role} widths {text}; give e.g. --{role}-hidden "
                        f"{widths[0]},{widths[0]}" if widths else ""))
        if getattr(self, "critic_dropout", 0.0) > 0.0:
            out.append((False, "residual blocks take no dropout; drop --critic-dropout or "
                               "--residual"))
        return out


PLAIN = NetSpec()
"""The off-policy networks' base spec: ReLU layers in PyTorch's default initialization."""


def network(cfg: NetworkSettings, role: Role, encoder: EncoderFactory | None = None,
            base: NetSpec = PLAIN, **changes: Any) -> NetSpec:
    """The spec of ``cfg``'s actor or critics: ``base`` (the algorithm's own: orthogonal tanh
    layers on-policy, CrossQ's renormalization, ...) with ``changes``, then the widths, the
    activation, LayerNorm (either the algorithm's or ``--layer-norm``), the residual layout and
    the encoder (``encoder``, else the one ``cfg.encoder`` names) the config chooses."""
    spec = base.replace(**changes)
    return spec.replace(
        hidden=cfg.widths(role), activation=ACTIVATIONS[cfg.activation],
        layer_norm=spec.layer_norm or cfg.layer_norm, residual=cfg.residual,
        encoder=encoder if encoder is not None else resolve_encoder(cfg.encoder),
    )


# -- encoders named by import path ------------------------------------------------------------
_TRUSTED: dict[str, EncoderFactory | None] = {}
"""Encoder paths this process may import (the user named them), with the factory where known."""


def encoder_path(factory: Any) -> str:
    """``module:qualname`` of an encoder factory (a class or a module-level function), trusted in
    this process; a clear error for a lambda, a local function or an instance."""
    module, name = getattr(factory, "__module__", None), getattr(factory, "__qualname__", "")
    if not callable(factory) or not module or not name or "<" in name or module == "__main__":
        raise HelmsmanError(
            f"the encoder {factory!r} cannot be found again by load, export or resume; pass a "
            "class or function defined at the top level of an importable module (called with "
            "obs_dim, returning an nn.Module with an int out_dim)."
        )
    path = f"{module}:{name}"
    _TRUSTED[path] = factory
    return path


def trust_encoder(path: str) -> None:
    """Let this process import the encoder ``path`` (fresh runs: the user named it)."""
    if path:
        _TRUSTED.setdefault(path, None)


def require_trusted_encoder(values: Mapping[str, Any] | Any, source: str, trust: Any) -> None:
    """Refuse, in one sentence naming the opt-in, a run whose config (``values``) names an encoder
    unless ``trust is True`` (``--trust-env-code``), which trusts it: importing it runs its code,
    and a run folder may come from anyone."""
    get = values.get if isinstance(values, Mapping) else (lambda k, d: getattr(values, k, d))
    path = get("encoder", "") or ""
    if not path or path in _TRUSTED:
        return
    if trust is not True:
        raise HelmsmanError(
            f"{source} names the encoder {path!r}, code that helmsman does not import unasked "
            "from a run folder; if you trust it, pass --trust-env-code (Python: "
            "trust_env_code=True)."
        )
    trust_encoder(path)


def resolve_encoder(path: str) -> EncoderFactory | None:
    """The factory ``path`` names (None for ``""``), imported only when trusted."""
    if not path:
        return None
    if path not in _TRUSTED:
        require_trusted_encoder({"encoder": path}, "the config", False)
    if _TRUSTED[path] is None:
        module, _, name = path.partition(":")
        try:
            obj: Any = importlib.import_module(module)
            for part in name.split("."):
                obj = getattr(obj, part)
        except (ImportError, AttributeError) as exc:
            raise HelmsmanError(f"cannot import the encoder {path!r} ({exc}); install its "
                                "module or fix --encoder.") from None
        _TRUSTED[path] = obj
    return _TRUSTED[path]
