"""Releases (issue 46): one version, read from the package metadata, shown by ``helmsman
--version``, and a CHANGELOG entry for it. The wheel itself is built, checked and trained with by
.ci/wheel (part of .ci/run), not here: it installs torch into a fresh venv."""

from __future__ import annotations

import importlib.metadata
import re
import subprocess
import sys
from pathlib import Path

import pytest

import helmsman

ROOT = Path(__file__).resolve().parent.parent
CHANGELOG = ROOT / "CHANGELOG.md"


def pyproject_version() -> str:
    return re.search(r'^version = "([^"]+)"', (ROOT / "pyproject.toml").read_text(), re.M).group(1)


def installed_version() -> str:
    try:
        return importlib.metadata.version("helmsman")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("helmsman is not installed (pip install -e . gives it its metadata)")


def test_version_is_the_package_metadata():
    assert helmsman.__version__ == installed_version()
    assert re.fullmatch(r"\d+\.\d+\.\d+", helmsman.__version__)


def test_the_command_prints_the_version():
    for flag in ("--version", "-V"):
        done = subprocess.run([sys.executable, "-m", "helmsman.tools.cli", flag],
                              capture_output=True, text=True, timeout=120, check=True)
        assert done.stdout.strip() == f"helmsman {helmsman.__version__}"


def test_the_changelog_has_an_entry_for_the_version():
    text = CHANGELOG.read_text()
    assert text.startswith("# Changelog\n")
    versions = re.findall(r"^## \[(\d+\.\d+\.\d+)\] - (\d{4}-\d{2}-\d{2})$", text, re.M)
    names = [v for v, _ in versions]
    # the version being released (pyproject.toml's) and the one installed here both have one
    assert pyproject_version() in names and helmsman.__version__ in names
    assert names[-1] == "0.1.0"  # the history goes back to the first release
    assert names == sorted(names, key=lambda v: tuple(map(int, v.split("."))), reverse=True)
    dates = [d for _, d in versions]
    assert dates == sorted(dates, reverse=True)
    # Keep a Changelog: an Unreleased section on top, each entry's changes grouped by kind
    assert text.index("## [Unreleased]") < text.index(f"## [{names[0]}]")
    kinds = set(re.findall(r"^### (\w+)$", text, re.M))
    assert kinds and kinds <= {"Added", "Changed", "Deprecated", "Removed", "Fixed", "Security"}


def test_an_uninstalled_checkout_reads_its_pyproject(tmp_path):
    # no site-packages (-S): an installed helmsman's metadata is out of reach; the checkout's
    # version (its pyproject.toml, or the egg-info an editable install left in src/) is reported
    code = "import sys; sys.path.insert(0, sys.argv[1]); import helmsman as h; print(h.__version__)"
    done = subprocess.run([sys.executable, "-S", "-c", code, str(ROOT / "src")], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60, check=True)
    assert done.stdout.strip() == pyproject_version()
