"""Deployment: the launcher and its supervisor, routers, bundles for many hosts, the restarter and
``inject``."""

if __name__ != "driftswarm.deploy":  # the folder imported by its own name
    raise ImportError(f"import driftswarm.deploy.<module>, not {__name__}.<module>: the folder "
                      "deploy/ is the package driftswarm.deploy (pip install -e .)")
