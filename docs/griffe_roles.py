"""griffe extension: Sphinx cross-reference roles in docstrings, shown as code.

The docstrings are numpydoc with reST roles (``:func:`~driftswarm.x.f```), which the
Markdown renderer would print as they are; this writes each as inline code of the name
(the last part of it for ``~``), before mkdocstrings renders the docstring.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|data|attr|exc|obj|const):`(~?)([^`]+)`")
LITERAL = re.compile(r"``([^`]+)``")


def markdown_roles(text: str) -> str:
    """``:role:`~a.b.c``` → ```c```, ``:role:`a.b``` → ```a.b```, ````x```` → ```x```."""
    text = ROLE.sub(lambda m: f"`{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}`",
                    text)
    return LITERAL.sub(r"`\1`", text)


class SphinxRoles(griffe.Extension):
    """Rewrites every loaded object's docstring (:func:`markdown_roles`)."""

    def on_instance(self, *, node: Any, obj: griffe.Object, agent: Any, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = markdown_roles(obj.docstring.value)
