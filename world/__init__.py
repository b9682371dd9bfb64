"""The world: the pure tick policy and integrators, and the node that owns the truth on the
bus and records the run."""

if __name__ != "driftswarm.world":  # the folder imported by its own name
    raise ImportError(f"import driftswarm.world.<module>, not {__name__}.<module>: the folder "
                      "world/ is the package driftswarm.world (pip install -e .)")
