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
    assert printed[:2] == [b.strip() for b in blocks[:2]]  # the Quick start's two, in order
    main_cmd, test_cmd, wheel_step = printed
    # then the wheel step: the main command's training, after its install (issue 46)
    assert wheel_step == "wheel: " + main_cmd.split("&&", 1)[1].strip()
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


def test_the_wheel_step_trains_with_the_built_wheel_outside_the_tree():
    run = (ROOT / ".ci" / "run").read_text()
    # after the tests pass, .ci/wheel on the scratch copy (the tree as committed)
    assert run.index('bash -euo pipefail -c "$test_cmd"') < run.index("bash .ci/wheel")
    assert 'if [ "$rc" -ne 0 ]; then exit "$rc"; fi' in run
    wheel = (ROOT / ".ci" / "wheel").read_text()
    code = [line.strip() for line in wheel.splitlines() if not line.lstrip().startswith("#")]
    assert 'train_cmd=$(python3 "$src/.ci/readme_commands.py" train)' in code  # not restated
    assert any(c.startswith("python3 -m build --outdir") for c in code)
    assert any(c.startswith("python3 -m twine check --strict") for c in code)
    # the one install: the built wheel, into a venv made for it, then the training from outside
    installs = [c for c in code if "pip install" in c]
    assert installs == ['"$work/wheel-venv/bin/python" -m pip install --quiet '
                        '"$work/dist/helmsman-$version-py3-none-any.whl"']
    assert 'python3 -m venv "$work/wheel-venv"' in code
    order = [code.index(c) for c in ('python3 -m venv "$work/wheel-venv"', installs[0],
                                     'cd "$work/outside"  # outside the source tree: only the '
                                     'installed wheel can be imported',
                                     'bash -euo pipefail -c "$train_cmd"')]
    assert order == sorted(order)
    assert "unset PYTHONPATH PYTHONHOME" in code


def test_the_training_command_is_the_main_commands_second_half():
    module = readme_commands()
    main = "pip install -e . && helmsman train sac --env Pendulum-v1 --steps 10"
    text = f"## Quick start\n\n```bash\n{main}\n```\n\n```bash\npytest\n```\n"
    assert module.commands(text)["train"] == "helmsman train sac --env Pendulum-v1 --steps 10"
    with pytest.raises(ValueError, match=re.escape("must be 'pip install ... && <the training>'")):
        module.commands("## Quick start\n\n```bash\nhelmsman train sac\n```\n\n```bash\nx\n```\n")
