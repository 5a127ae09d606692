"""A griffe extension: the reST of helmsman's docstrings read as the Markdown mkdocstrings renders.

The docstrings cross-reference with Sphinx roles (``:class:`~helmsman.Run```) and open literal
blocks with ``::``. Each role becomes inline code (``~`` keeps the last name, as Sphinx shows it)
and a closing ``::`` a single colon, so the indented block after it renders as code.
"""

from __future__ import annotations

import re

import griffe

ROLE = re.compile(r":(?:py:)?[a-z]+:`(~?)([^`]+)`")


def _code(match: re.Match) -> str:
    target = match.group(2)
    return f"`{target.rsplit('.', 1)[-1] if match.group(1) else target}`"


def markdown_of(text: str) -> str:
    text = ROLE.sub(_code, text)
    return re.sub(r"(\S)::$", r"\1:", text, flags=re.MULTILINE)


class RestRoles(griffe.Extension):
    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = markdown_of(obj.docstring.value)
