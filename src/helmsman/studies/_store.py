"""The one results file of a study that stores each training's result: ``OUT/results.json``.

A long study (the smoothness study trains for days) stores each training's result as it ends, so
that a cut study resumes where it stopped, and its report regenerates from the file alone. The file
holds flat sections of ``{name: result}``: ``trainings`` (what the report reads), ``superseded``
(results set aside when what their name trains changed: kept, not deleted) and ``earlier`` (results
of earlier code versions kept for comparison, ``FOLDER/NAME``). One line per result keeps the file
compact and its diffs readable. Every change is written at once and atomically (a temporary file
replaced into place), so a study killed mid-write leaves the previous file whole.

Study folders of earlier helmsman versions hold one JSON file per training in ``OUT/results/``
(and ``OUT/results/superseded/``); opening such a folder moves those files into the one file.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

FILE = "results.json"
SECTIONS = ("trainings", "superseded", "earlier")
Result = dict[str, Any]


class ResultStore:
    """A study's results, read from and written to ``out/results.json``."""

    def __init__(self, out: str | os.PathLike) -> None:
        self.out = Path(out)
        self.path = self.out / FILE
        data = json.loads(self.path.read_text()) if self.path.exists() else {}
        self.sections: dict[str, dict[str, Result]] = {s: dict(data.get(s, {})) for s in SECTIONS}
        self.migrated = self._migrate()

    # -- the trainings' results ------------------------------------------------------------------
    def get(self, name: str) -> Result | None:
        """The stored result of training ``name``, else None."""
        return self.sections["trainings"].get(name)

    def __contains__(self, name: object) -> bool:
        return name in self.sections["trainings"]

    def __iter__(self) -> Iterator[str]:
        return iter(self.sections["trainings"])

    def put(self, name: str, result: Result) -> None:
        """Store (or replace) the result of training ``name`` and write the file."""
        self.sections["trainings"][name] = result
        self.save()

    def pop(self, name: str) -> Result | None:
        """Remove the result of ``name`` (writing the file if there was one) and return it."""
        result = self.sections["trainings"].pop(name, None)
        if result is not None:
            self.save()
        return result

    def set_aside(self, name: str, aside: str, result: Result | None = None) -> None:
        """Move the result of ``name`` (or ``result``) to ``superseded`` as ``aside``."""
        kept = self.sections["trainings"].pop(name, None)
        moved = kept if result is None else result  # None where neither exists (stored so)
        self.sections["superseded"][aside] = moved  # type: ignore[assignment]
        self.save()

    def superseded(self, aside: str) -> Result | None:
        """A result set aside as ``aside``, else None."""
        return self.sections["superseded"].get(aside)

    # -- the file --------------------------------------------------------------------------------
    def save(self) -> None:
        """Write the file atomically: a reader, or a cut, sees the old file or the new, whole."""
        self.out.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{FILE}.{os.getpid()}.tmp")
        try:
            tmp.write_text(dumps(self.sections))
            os.replace(tmp, self.path)
        finally:
            tmp.unlink(missing_ok=True)

    def _migrate(self) -> list[Path]:
        """Move the per-training files of the old layout (``out/results/*.json``, and
        ``superseded/``) into the file; a file present in both is the newer (the old layout
        is only written by an older helmsman, after the last migration). Returns the files moved."""
        old = self.out / "results"
        found = [(p, "trainings") for p in sorted(old.glob("*.json"))]
        found += [(p, "superseded") for p in sorted((old / "superseded").glob("*.json"))]
        if not found:
            return []
        for path, section in found:
            self.sections[section][path.stem] = json.loads(path.read_text())
        self.save()
        for path, _ in found:  # only once the one file holds them
            path.unlink()
        for folder in (old / "superseded", old):
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
        return [p for p, _ in found]


def dumps(sections: dict[str, dict[str, Result]]) -> str:
    """The file's text: one section after the other, one result a line, names sorted."""
    parts = []
    for section, entries in sections.items():
        lines = ",\n".join(f"  {json.dumps(k)}: {json.dumps(v)}"
                           for k, v in sorted(entries.items()))
        parts.append(f" {json.dumps(section)}: " + ("{\n" + lines + "\n }" if entries else "{}"))
    return "{\n" + ",\n".join(parts) + "\n}\n"
