"""The documentation runs: the site builds with ``--strict``, and every code block of the pages,
the README and ``examples/`` runs, at small budgets.

The convention every page follows:

- ```bash and ```python blocks run, a page's blocks in order in one scratch folder, so a block may
  use what an earlier one made; ```text blocks are output and do not run.
- ``--steps N`` and ``steps=N`` are rewritten to :data:`STEPS`, ``--episodes N`` to 2, so that a
  page's realistic command runs in seconds; ``helmsman`` is this checkout's CLI.
- ``<!-- docs: skip -->`` on the line before a block skips it (a GPU, a cluster, a placeholder).
- ``pip install ...`` is not run (the test environment is the dev extra), nor is the test suite
  itself (the README's second Quick start command): both are dropped from the block, with the
  reason in the test's output.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from math import log10
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
STEPS = 300
EXAMPLE_STEPS = 300
SKIP = "<!-- docs: skip -->"
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)


def pages() -> list[Path]:
    found = [p for p in sorted(DOCS.rglob("*.md")) if "_gen" not in p.parts]
    return [ROOT / "README.md", *found]


def blocks(text: str) -> list[tuple[str, str]]:
    """``(language, code)`` of each ```bash/```python block of ``text`` not marked to skip."""
    out = []
    for match in FENCE.finditer(text):
        before = text[:match.start()].rstrip().rsplit("\n", 1)[-1].strip()
        if match.group(1) in ("bash", "python") and before != SKIP:
            out.append((match.group(1), match.group(2)))
    return out


def budget(steps: int) -> int:
    """A small budget for ``steps``, increasing with it (so an extended run stays longer than
    the run it extends): :data:`STEPS` at 10,000, about 100 more per factor of 10."""
    return steps if steps <= 100 else max(100, min(steps, round(STEPS + 100 * log10(steps / 1e4))))


def small(code: str) -> str:
    """``code`` with its budgets cut: ``--steps N``, ``steps=N``, ``--episodes N``."""
    code = re.sub(r"--steps([ =])([0-9_,]+)",
                  lambda m: f"--steps{m.group(1)}{budget(int(re.sub('[_,]', '', m.group(2))))}",
                  code)
    code = re.sub(r"\bsteps=([0-9_]+)", lambda m: f"steps={budget(int(m.group(1)))}", code)
    return re.sub(r"--episodes[ =][0-9]+", "--episodes 2", code)


def runnable(code: str) -> tuple[str, list[str]]:
    """A bash block without what the test does not run, and the reasons."""
    kept, dropped = [], []
    for line in code.splitlines():
        if re.match(r"\s*pip install [^&]*&&\s*", line):
            dropped.append(f"pip install (the dev extra is installed): {line.strip()}")
            line = re.sub(r"\s*pip install [^&]*&&\s*", "", line)
        if re.match(r"\s*pip install ", line):
            dropped.append(f"pip install (the dev extra is installed): {line.strip()}")
            continue
        if re.search(r"-m pytest", line):
            dropped.append(f"the test suite, which this test runs inside: {line.strip()}")
            continue
        kept.append(line)
    return "\n".join(kept), dropped


def environment(bin_dir: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    env["PATH"] = os.pathsep.join([str(bin_dir), str(Path(sys.executable).parent),
                                   env.get("PATH", "")])
    env.update(OMP_NUM_THREADS="1", MUJOCO_GL=env.get("MUJOCO_GL", "egl"), WANDB_MODE="offline",
               HELMSMAN_EXAMPLE_STEPS=str(EXAMPLE_STEPS), COLUMNS="100")
    return env


@pytest.fixture
def shims(tmp_path: Path) -> Path:
    """``helmsman`` and ``python``/``python3`` on PATH: this checkout's CLI and interpreter."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    # helmsman as the installed console script is: a script in a bin folder, so that the current
    # folder is not on sys.path (a page that imports a module of its own must say so)
    (bin_dir / "helmsman").write_text(f"#!{sys.executable}\nimport sys\n"
                                      "from helmsman.tools.cli import main\nsys.exit(main())\n")
    for name in ("python", "python3"):
        (bin_dir / name).write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    for path in bin_dir.iterdir():
        path.chmod(0o755)
    return bin_dir


def run_block(lang: str, code: str, cwd: Path, env: dict[str, str], where: str) -> None:
    if lang == "bash":
        code, dropped = runnable(code)
        for reason in dropped:
            print(f"{where}: not run: {reason}")
        argv = ["bash", "-e", "-o", "pipefail", "-c", small(code)]
    else:
        script = cwd / "_block.py"
        script.write_text(small(code))
        argv = [sys.executable, str(script)]
    proc = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, (
        f"{where} failed (exit {proc.returncode}):\n{small(code)}\n--- stdout\n"
        f"{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}")


def page_id(path: Path) -> str:
    return str(path.relative_to(ROOT))


def test_the_convention_is_read_as_documented():
    text = ("```bash\nhelmsman train sac --steps 10000 --episodes 10\n```\n\n" + SKIP +
            "\n```bash\nhelmsman train sac --device cuda\n```\n```python\n"
            "helmsman.train('sac', steps=10_000)\n```\n```text\noutput\n```\n")
    found = blocks(text)
    assert [lang for lang, _ in found] == ["bash", "python"]
    assert small(found[0][1]).strip() == f"helmsman train sac --steps {STEPS} --episodes 2"
    assert budget(20_000) > budget(12_000) > budget(10_000) == STEPS > budget(5_000)
    assert budget(1_000_000) <= 600 and budget(50) == 50
    assert f"steps={STEPS}" in small(found[1][1])
    code, dropped = runnable('pip install -e ".[dev]" && python3 -m pytest -q\npip install x\nls')
    assert code == "ls" and len(dropped) == 3


# a page's blocks run in order on one worker; the pages spread over the workers (their own xdist
# groups: the pages are independent, and the longest few set the module's wall time)
@pytest.mark.parametrize("page", [
    pytest.param(page, id=page_id(page), marks=pytest.mark.xdist_group(f"docs-{page_id(page)}"))
    for page in pages() if blocks(page.read_text())])  # the pages with a block to run
@pytest.mark.slow  # about 50 CLI processes: in CI's slow step (.ci/slow), `-m slow` here
def test_page_blocks_run(page: Path, tmp_path: Path, shims: Path):
    found = blocks(page.read_text())
    work = tmp_path / "work"
    work.mkdir()
    env = environment(shims)
    for i, (lang, code) in enumerate(found, 1):
        run_block(lang, code, work, env, f"{page_id(page)}, block {i} ({lang})")


EXAMPLES = sorted((ROOT / "examples").glob("*.py"))


@pytest.mark.parametrize("script", [
    pytest.param(path, id=path.name, marks=pytest.mark.xdist_group(f"docs-{path.name}"))
    for path in EXAMPLES])
@pytest.mark.slow
def test_example_runs(script: Path, tmp_path: Path, shims: Path):
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=environment(shims),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{script.name}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"


def test_mkdocs_build_strict(tmp_path: Path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings_handlers.python")
    pytest.importorskip("material")
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"), NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
         "-d", str(tmp_path / "site")],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-5000:]
    site = tmp_path / "site"
    from helmsman.algos import ALGORITHMS

    for name in ALGORITHMS:  # a page per algorithm of the registry, generated
        assert (site / "algorithms" / name / "index.html").is_file(), name
    cli = (site / "cli" / "index.html").read_text()
    assert "--learning-starts" in cli and "helmsman train ppo" in cli
    concepts = (site / "concepts" / "index.html").read_text()
    assert "<!-- claims:" not in concepts and "573x" in concepts
