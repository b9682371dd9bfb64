"""How every command's ``--help`` reads: plain text, every default shown.

:class:`HelpFormatter` is the ``formatter_class`` of every ``driftswarm`` parser: it
turns the reStructuredText of docstrings (````code````, ``:func:`~a.b```) into plain
text and appends ``(default: X)`` to an option's help unless the help already says its
default or there is none to say (None, False, an empty list).
"""

from __future__ import annotations

import argparse
import re

_ROLE = re.compile(r":[a-z]+:`(~?)([^`]+)`")
_LITERAL = re.compile(r"``([^`]+)``")


def plain(text: str) -> str:
    """``text`` without reStructuredText markup: ````x```` → ``x``, ``:func:`~a.b``` → ``b``
    (``:func:`a.b``` → ``a.b``)."""
    text = _ROLE.sub(lambda m: m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2),
                     text)
    return _LITERAL.sub(lambda m: m.group(1), text)


def description(doc: str | None) -> str:
    """The first paragraph of a docstring, as one plain line (a whole sentence, not its
    first line)."""
    para = (doc or "").strip().split("\n\n", 1)[0]
    return plain(" ".join(para.split()))


class HelpFormatter(argparse.HelpFormatter):
    """Plain text, defaults shown (see the module docstring)."""

    def _format_text(self, text: str) -> str:
        return super()._format_text(plain(text))

    def _get_help_string(self, action: argparse.Action) -> str:
        text = plain(action.help or "")
        default = action.default
        if ("default" in text or not action.option_strings or default is None
                or default is False or default == [] or default is argparse.SUPPRESS):
            return text
        return f"{text} (default: %(default)s)"
