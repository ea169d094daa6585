"""A griffe extension for the API pages: bpp3d's docstrings use reST roles
(``:class:`~bpp3d.core.bin.Bin```) inside Markdown-style prose. The Markdown renderer would
show the role's name; this turns each role into inline code of its target (the last dotted
part when the target starts with ``~``, as Sphinx shows it)."""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:class|meth|func|mod|data|attr|exc|obj|const|term):`(~?)([^`]+)`")


def _code(m: re.Match) -> str:
    target = m.group(2).strip()
    if target.endswith(">") and "<" in target:  # :role:`title <target>`
        target = target[:target.index("<")].strip()
    elif m.group(1):
        target = target.rsplit(".", 1)[-1]
    return f"`{target}`"


class RstRoles(griffe.Extension):
    """Rewrite reST roles in every docstring to inline code."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = ROLE.sub(_code, obj.docstring.value)
