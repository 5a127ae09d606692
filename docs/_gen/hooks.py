"""MkDocs hooks: the generated pages (:mod:`pages`) added to the site and the nav, at build time.

``on_config`` fills the nav's ``Algorithms`` section from the registry, so a new algorithm gets a
page without an edit here. ``on_files`` adds the generated pages as virtual files;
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

def _algorithms_nav() -> list:
    from helmsman.algos import ALGORITHMS

    return ["algorithms/index.md", *({name: f"algorithms/{name}.md"} for name in ALGORITHMS)]


def on_config(config, **kwargs):
    nav = config["nav"]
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
