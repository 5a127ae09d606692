"""The type checker on src/ (issue 46): mypy, configured in pyproject.toml, finds no error.

The configuration checks the bodies of unannotated functions too (``check_untyped_defs``), refuses
implicit Optionals and unused ``# type: ignore`` comments, and holds the public API (``helmsman``,
``helmsman.api``, the registry, the distributions, the session's callbacks) to full annotations.
mypy's cache (``.mypy_cache`` in the checkout) makes a rerun quick; the first run reads torch's
stubs and takes longer (benchmarks/RESULTS.md).
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("mypy") is None, reason="mypy is not installed (the dev extra has it)"
)


def test_mypy_finds_no_error_in_src():
    env = {k: v for k, v in os.environ.items() if k != "MYPYPATH"}
    done = subprocess.run([sys.executable, "-m", "mypy"], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=600)
    report = done.stdout + done.stderr
    assert done.returncode == 0, f"mypy found errors in src/:\n{report}"
    assert "Success: no issues found" in report


def test_the_configuration_checks_what_the_issue_asks():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mypy"]
    assert config["files"] == ["src/helmsman"]
    for flag in ("check_untyped_defs", "no_implicit_optional", "warn_unused_ignores"):
        assert config[flag] is True, flag
    strict = [o for o in config["overrides"] if o.get("disallow_untyped_defs")]
    public = {"helmsman", "helmsman.api", "helmsman.training.registry",
              "helmsman.core.distributions", "helmsman.training.lifecycle"}
    assert public <= {m for o in strict for m in o["module"]}
    # missing imports are ignored per module, never globally
    assert "ignore_missing_imports" not in config
    for override in config["overrides"]:
        if override.get("ignore_missing_imports"):
            assert not any(m.startswith("helmsman") for m in override["module"])


def test_the_package_is_typed():
    assert (ROOT / "src" / "helmsman" / "py.typed").is_file()
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "py.typed" in package_data["package-data"]["helmsman"]
