"""Short summaries of results for the interactive prompt and notebooks.

A result's ``__repr__`` is :func:`text` of a few (label, value) rows and its
``_repr_html_`` :func:`html` of the same rows: a few lines, never every array.
Pure Python (numpy for number formatting only).
"""

from __future__ import annotations

import html as _html
from collections.abc import Sequence
from typing import Any

import numpy as np

Rows = Sequence[tuple[str, str]]


def num(x: Any, digits: int = 4) -> str:
    """A number, or a short vector, in ``digits`` significant figures (None: ``n/a``)."""
    if x is None:
        return "n/a"
    arr = np.asarray(x)
    if arr.ndim == 0:
        v = arr.item()
        return str(v) if isinstance(v, bool | int) else f"{float(v):.{digits}g}"
    if arr.size > 6:
        return f"array of shape {arr.shape}"
    return "[" + ", ".join(f"{float(v):.{digits}g}" for v in arr.ravel()) + "]"


def text(title: str, rows: Rows) -> str:
    """``title`` and one indented ``label: value`` line per row."""
    return "\n".join([title, *(f"  {label}: {value}" for label, value in rows)])


def html(title: str, rows: Rows) -> str:
    """The same as :func:`text`, as a small HTML table (every string escaped)."""
    body = "".join(f"<tr><th style='text-align:left'>{_html.escape(label)}</th>"
                   f"<td style='text-align:left'>{_html.escape(value)}</td></tr>"
                   for label, value in rows)
    return f"<div><strong>{_html.escape(title)}</strong><table>{body}</table></div>"
