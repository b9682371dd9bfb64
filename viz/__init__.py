"""Seeing a swarm: the Rerun sink (the only importer of rerun), the live view and replay."""

if __name__ != "driftswarm.viz":  # the folder imported by its own name
    raise ImportError(f"import driftswarm.viz.<module>, not {__name__}.<module>: the folder "
                      "viz/ is the package driftswarm.viz (pip install -e .)")
