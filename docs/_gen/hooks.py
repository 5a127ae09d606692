"""MkDocs hooks: the generated pages (:mod:`pages`) added to the site and the nav, at build time.

``on_config`` fills the nav's ``Algorithms`` section from the registry, so a new algorithm gets a
page without an edit here, and drops the nav entries of the pages other branches bring
(:data:`PENDING`) while their files are absent, so that ``mkdocs build --strict`` passes before
and after those branches are merged. ``on_files`` adds the generated pages as virtual files;
``on_page_markdown`` fills the ``<!-- claims: ID -->`` tables of the concepts page.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
try:
    import helmsman  # noqa: F401
except ImportError:  # a checkout that is not installed: the source tree
    sys.path.insert(0, str(HERE.parents[1] / "src"))

import pages  # noqa: E402

log = logging.getLogger("mkdocs.hooks.helmsman")

PENDING = {
    "howto/checkpoints.md", "howto/callbacks.md", "howto/schedules-and-nstep.md",
    "howto/check-env.md", "howto/video.md", "howto/compare-runs.md", "howto/networks.md",
    "releases.md",
}
"""Pages written in other branches of this release: in the nav, skipped while absent. Once all
are merged, empty this set so that a missing page fails the strict build again."""


def _prune(nav: list, docs_dir: Path) -> list:
    out = []
    for entry in nav:
        title, target = next(iter(entry.items())) if isinstance(entry, dict) else (None, entry)
        if isinstance(target, list):
            target = _prune(target, docs_dir)
        elif target in PENDING and not (docs_dir / target).exists():
            log.info("nav: %s is not here yet (another branch writes it); skipped", target)
            continue
        out.append({title: target} if title is not None else target)
    return out


def _algorithms_nav() -> list:
    from helmsman.algos import ALGORITHMS

    return ["algorithms/index.md", *({name: f"algorithms/{name}.md"} for name in ALGORITHMS)]


def on_config(config, **kwargs):
    nav = _prune(config["nav"], Path(config["docs_dir"]))
    for entry in nav:
        if isinstance(entry, dict) and "Algorithms" in entry:
            entry["Algorithms"] = _algorithms_nav()
    config["nav"] = nav
    return config


def on_files(files, config, **kwargs):
    from mkdocs.structure.files import File

    for path, content in pages.generated_pages().items():
        files.append(File.generated(config, path, content=content))
    return files


def on_page_markdown(markdown, page, **kwargs):
    return pages.fill_claims(markdown)
