"""The algorithm protocol, written once: an :class:`AlgorithmSpec` per algorithm.

Each algorithm module defines its config, agent, losses and ``update()``, and one spec that says
what the rest of helmsman needs: the config class, its presets, how to build the agent (for its
training loop) and the policy (to load a checkpoint), and which loop trains it. The registry of
specs is :data:`helmsman.algos.ALGORITHMS`; the CLI, the Python API, sweeps and reports read it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from helmsman.errors import HelmsmanError
from helmsman.training.config import RunSettings, config_values, default_preset, env_family

Builder = Callable[[Any, int, int, np.ndarray, np.ndarray, torch.device], Any]
"""``(cfg, obs_dim, action_dim, low, high, device) ->`` what the algorithm's loop trains."""
PolicyMaker = Callable[[int, int, np.ndarray, np.ndarray, Any], nn.Module]
"""``(obs_dim, action_dim, low, high, cfg) ->`` the empty policy module a checkpoint loads into."""


@dataclass(frozen=True)
class AlgorithmSpec:
    """Everything helmsman knows about one algorithm, and the calls every algorithm answers."""

    name: str
    """The name on the command line and in run folders (``sac``, ``dqn-grid``)."""
    summary: str
    """One line for ``helmsman train --help``."""
    config: type[RunSettings]
    """The frozen config dataclass; its fields are the flags of ``helmsman train NAME``."""
    loop: Literal["off-policy", "on-policy"]
    """Which training loop runs it (:mod:`helmsman.training.offpolicy` or
    :mod:`helmsman.training.onpolicy`)."""
    build: Builder
    """Builds the agent, optimizers and update step that the loop drives."""
    make_policy: PolicyMaker
    """Builds the policy a checkpoint's ``actor`` weights load into."""
    presets: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Named presets: only the values that differ from the config's defaults."""
    env_presets: Mapping[str, Mapping[str, Mapping[str, Any]]] = field(default_factory=dict)
    """Per-env-family values on top of a preset: ``{preset: {"Hopper": {...}}}``."""

    # -- configs --------------------------------------------------------------------------------
    def default_preset(self, env: str) -> str | None:
        return default_preset(env, self.presets)

    def preset_name(self, env: str, preset: str | None = "auto") -> str | None:
        """The preset ``preset`` stands for on ``env`` (``"auto"``: the env's own; ``None``:
        none)."""
        if preset == "auto":
            return self.default_preset(env)
        return None if preset in (None, "none") else preset

    def make_config(
        self, env: str | None = None, preset: str | None = "auto", **overrides: Any
    ) -> Any:
        """A config for ``env``: the defaults, then the preset (``"auto"``: by env id; ``None`` or
        ``"none"``: no preset), then its per-env values, then ``overrides``."""
        env = env or self.config.env
        name = self.preset_name(env, preset)
        if name is not None and name not in self.presets:
            choices = ", ".join([*self.presets, "none"])
            raise HelmsmanError(
                f"unknown preset {name!r} for {self.config.label}; choose one of {choices}."
            )
        source = f"the settings given (see 'helmsman train {self.name} --help')"
        given = config_values(self.config, overrides, source)
        per_env = {} if name is None else self.env_presets.get(name, {}).get(env_family(env), {})
        values = {**({} if name is None else self.presets.get(name, {})), **per_env, **given}
        return self.config(**{**values, "env": env})

    def config_from_values(self, values: Mapping[str, Any], source: str = "a checkpoint") -> Any:
        """The config stored as ``values`` (a config.json's or a checkpoint's)."""
        return self.config(**config_values(self.config, values, source, stored=True))

    def config_from_run(self, run_dir: str | Path, **overrides: Any) -> Any:
        """The config a run folder was started with, with ``overrides`` (say, more ``steps``)."""
        from helmsman.training.runs import RunDir, read_config

        found, values = read_config(run_dir)
        if found != self.name:
            raise HelmsmanError(
                f"{str(run_dir)!r} is a {found!r} run, not a {self.config.label} one."
            )
        source = str(RunDir(run_dir).config)
        try:
            stored = self.config_from_values(values, source)
        except HelmsmanError as exc:
            raise HelmsmanError(
                f"{exc} ({source} was edited or is damaged; fix it or train afresh)"
            ) from None
        given = config_values(self.config, overrides, "the settings given")
        return replace(stored, run_dir=str(run_dir), **given)

    # -- training and loading -------------------------------------------------------------------
    def train(self, cfg: Any, resume: bool = False, stop_at: int | None = None,
              env_snapshot: bool = True, callbacks: Sequence[Any] = (),
              origin: dict[str, Any] | None = None) -> Any:
        """Train as ``cfg`` says, writing the run folder; ``resume`` continues from ``last.pt``.

        ``stop_at`` ends the session after that many env steps, as a Ctrl-C would (a checkpoint
        is written): it lets tests and schedulers split one run into several sessions.
        ``env_snapshot=False`` resumes without unpickling the env snapshot in ``last.pt`` (fresh
        episodes: not bit-exact, but no code from the file runs). ``callbacks`` are
        :class:`~helmsman.training.lifecycle.Callback` hooks; ``origin`` (the preset, a config file)
        is recorded in ``config.json`` beside the config.
        """
        if not isinstance(cfg, self.config):
            raise HelmsmanError(
                f"{self.config.label} trains on a {self.config.__name__}, not a "
                f"{type(cfg).__name__}."
            )
        train: Callable[..., Any]  # the loop's own train (each takes its own config class)
        if not resume:  # a fresh run's encoder is the user's own choice
            from helmsman.training.networks import trust_encoder

            trust_encoder(getattr(cfg, "encoder", ""))
        if self.loop == "off-policy":
            from helmsman.training.offpolicy import train
        else:
            from helmsman.training.onpolicy import train
        return train(cfg, self, resume, stop_at, env_snapshot=env_snapshot, callbacks=callbacks,
                     origin=origin)

    def policy_from_checkpoint(self, ckpt: dict, source: str | Path = "checkpoint") -> nn.Module:
        """The policy stored in a loaded checkpoint (best or last), in eval mode; no env is made:
        the checkpoint carries the sizes and the action bounds."""
        if ckpt.get("algo") != self.name:
            raise HelmsmanError(
                f"{str(source)!r} is a {ckpt.get('algo')!r} checkpoint, not a "
                f"{self.config.label} one."
            )
        cfg = self.config_from_values(ckpt["config"], str(source))
        low, high = action_bounds(ckpt)
        policy = self.make_policy(ckpt["obs_dim"], ckpt["action_dim"], low, high, cfg)
        try:
            policy.load_state_dict(ckpt["actor"])
        except RuntimeError as exc:
            raise HelmsmanError(
                f"checkpoint {str(source)!r} does not fit a {self.config.label} "
                f"policy for {cfg.env}: {exc}"
            ) from None
        return policy.eval()


def action_bounds(ckpt: dict) -> tuple[np.ndarray, np.ndarray]:
    """The env's action bounds ``(low, high)`` from a checkpoint; older ones, which did not store
    them, give them back from the actor's ``action_loc`` and ``action_scale`` buffers."""
    if "action_low" in ckpt:
        return ckpt["action_low"].double().numpy(), ckpt["action_high"].double().numpy()
    loc, scale = ckpt["actor"]["action_loc"].double(), ckpt["actor"]["action_scale"].double()
    return (loc - scale).numpy(), (loc + scale).numpy()
