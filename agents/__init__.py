"""Agents: the pure controller of one agent (its sensor, law and faults) and the node that
runs it on the bus."""

if __name__ != "driftswarm.agents":  # the folder imported by its own name
    raise ImportError(f"import driftswarm.agents.<module>, not {__name__}.<module>: the folder "
                      "agents/ is the package driftswarm.agents (pip install -e .)")
