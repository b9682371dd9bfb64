"""Whether this process can open a native window, and free TCP ports for the web viewer.

Nothing here imports rerun: the launcher decides which viewer to start before any
viewer module loads.
"""

from __future__ import annotations

import errno
import os
import socket

NO_DISPLAY = "no display (DISPLAY and WAYLAND_DISPLAY unset)"
"""How a command says that the native viewer cannot open a window here."""


def has_display() -> bool:
    """Whether a native window can be opened: ``DISPLAY`` (X11) or ``WAYLAND_DISPLAY``
    is set and non-empty."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def port_taken(bind: str, port: int) -> bool:
    """Whether TCP ``port`` on address ``bind`` is in use (another program listens there).

    Binding is tried, not connecting: a port that a server holds on the wildcard address
    is taken for every address.
    """
    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers bind
        try:
            s.bind((bind, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return True
            raise
    return False


def free_port(bind: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``bind`` now (the kernel's pick)."""
    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((bind, 0))
        return int(s.getsockname()[1])
