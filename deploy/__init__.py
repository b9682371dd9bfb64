"""Deployment: the ``driftswarm`` command line, the launcher and the Zenoh configurations."""
