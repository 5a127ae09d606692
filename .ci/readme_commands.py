"""The README's two commands, read from its Quick start section, for CI to run as they stand.

The section's first ```bash block installs and runs the main job, its second installs and runs
the tests; each is one line. ``python3 .ci/readme_commands.py main|tests|train`` prints one of
them (``train``: the main command's part after its ``&&``, what CI runs with the installed wheel)
and exits 1 with one sentence when the README no longer has it, so CI cannot run a command the
README does not show.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"
KINDS = ("main", "tests", "train")


def commands(text: str) -> dict[str, str]:
    """``{"main": ..., "tests": ...}`` from the Quick start section of the README ``text``."""
    section = re.search(r"^## Quick start\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    if section is None:
        raise ValueError(
            "README.md has no '## Quick start' section; CI reads its two commands from there."
        )
    blocks = re.findall(r"^```bash\n(.*?)^```", section.group(1), re.S | re.M)
    if len(blocks) < 2:
        raise ValueError(
            "README.md's Quick start needs two ```bash blocks (install and run; install and test)."
        )
    found = {}
    for kind, block in zip(KINDS[:2], blocks, strict=False):
        lines = [line for line in block.splitlines() if line.strip()]
        if len(lines) != 1:
            raise ValueError(
                f"README.md's Quick start {kind} block must be one command line, not {len(lines)}."
            )
        found[kind] = lines[0].strip()
    install, _, train = found["main"].partition("&&")
    if not (install.strip().startswith("pip install") and train.strip()):
        raise ValueError(
            "README.md's Quick start main command must be 'pip install ... && <the training>'; "
            "CI runs the part after '&&' with the built wheel."
        )
    found["train"] = train.strip()
    return found


def main(argv: list[str]) -> int:
    if len(argv) != 1 or argv[0] not in KINDS:
        print(f"usage: python3 .ci/readme_commands.py {'|'.join(KINDS)}", file=sys.stderr)
        return 2
    try:
        print(commands(README.read_text())[argv[0]])
    except ValueError as e:
        print(e, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
