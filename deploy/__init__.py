"""Deployment: the ``driftswarm`` command line, the thin entry points, the launcher and
``inject``."""
