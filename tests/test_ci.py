"""CI runs the README's own two commands (issue 48): read from the README, never restated."""

from __future__ import annotations

import importlib.util
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def readme_commands():
    spec = importlib.util.spec_from_file_location(
        "readme_commands", ROOT / ".ci" / "readme_commands.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_ci_runs_the_readmes_two_commands():
    printed = subprocess.run(["bash", str(ROOT / ".ci" / "run"), "--print"], capture_output=True,
                             text=True, check=True, timeout=60).stdout.splitlines()
    quick_start = (
        (ROOT / "README.md").read_text().split("## Quick start", 1)[1].split("\n## ", 1)[0]
    )
    blocks = re.findall(r"```bash\n(.*?)\n```", quick_start, re.S)
    assert printed == [b.strip() for b in blocks[:2]]  # the Quick start's two commands, in order
    main_cmd, test_cmd = printed
    assert main_cmd.startswith("pip install -e . && helmsman train ")
    assert test_cmd.startswith('pip install -e ".[dev]" && ') and "pytest" in test_cmd
    script = (ROOT / ".ci" / "run").read_text()
    # .ci/run installs and tests only through those commands, in a virtual environment it makes
    assert "python3 -m venv" in script and 'bash -euo pipefail -c "$main_cmd"' in script
    assert 'bash -euo pipefail -c "$test_cmd"' in script
    code = [line for line in script.splitlines() if not line.lstrip().startswith("#")]
    assert not any("pip install" in line or "-m pytest" in line for line in code)


@pytest.mark.parametrize(
    "text, problem",
    [
        ("# helmsman\n\nno quick start here\n", "no '## Quick start' section"),
        (
            "## Quick start\n\n```bash\npip install -e .\n```\n\n## Next\n\n```bash\nx\n```\n",
            "needs two ```bash blocks",
        ),
        (
            "## Quick start\n\n```bash\na\nb\n```\n\n```bash\nc\n```\n",
            "main block must be one command line, not 2",
        ),
    ],
)
def test_a_readme_without_its_commands_is_named(text, problem):
    with pytest.raises(ValueError, match=re.escape(problem)):
        readme_commands().commands(text)
