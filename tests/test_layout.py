"""The package layout (issue 41): layers by folder, and what was saved under the former flat one."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

from helmsman.core.filters import ActionFilter
from helmsman.training import envs

SRC = Path(__file__).resolve().parent.parent / "src" / "helmsman"
# a layer may import the layers before it, never one after it
LAYERS = ["core", "training", "algos", "tools"]


def imported(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("helmsman."):
            names.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            names |= {a.name.split(".")[1] for a in node.names if a.name.startswith("helmsman.")}
    return names


def test_each_layer_imports_only_the_layers_before_it():
    for layer in LAYERS:
        later = set(LAYERS[LAYERS.index(layer) + 1 :]) | {"studies"}
        for path in (SRC / layer).glob("*.py"):
            assert not imported(path) & later, (
                f"{path.name} in {layer}/ imports {imported(path) & later}"
            )


def test_every_module_opens_with_a_line_that_says_what_it_owns():
    for path in SRC.rglob("*.py"):
        doc = ast.get_docstring(ast.parse(path.read_text()))
        assert path.name == "__init__.py" or (doc and doc.splitlines()[0].strip()), path


def test_an_env_snapshot_pickled_under_the_former_module_paths_restores():
    env = ActionFilter(gym.make("Pendulum-v1"), "lowpass:0.5")
    env.reset(seed=3)
    env.step(np.array([1.0], dtype=np.float32))
    # pickle the wrapper as the flat layout named it: helmsman.filters.ActionFilter
    ActionFilter.__module__ = "helmsman.filters"
    sys.modules["helmsman.filters"] = sys.modules["helmsman.core.filters"]
    try:
        blob = envs.snapshot_env(env)
    finally:
        ActionFilter.__module__ = "helmsman.core.filters"
        del sys.modules["helmsman.filters"]
    assert b"helmsman.filters" in blob and b"helmsman.core.filters" not in blob
    restored = envs.restore_env(blob)
    assert isinstance(restored, ActionFilter)
    action = np.array([-0.5], dtype=np.float32)
    assert np.array_equal(restored.step(action)[0], env.step(action)[0])


def test_the_documented_distributions_module_still_imports_by_its_former_name():
    from helmsman.core import distributions
    from helmsman.distributions import SquashedGaussian

    assert SquashedGaussian is distributions.SquashedGaussian
