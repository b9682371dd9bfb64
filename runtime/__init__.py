"""What every process of a run stands on: the bus (Zenoh sessions), the process
lifecycle (signals, identity, logging, a shared role entry), and the recording format
(its writer and its reader)."""

if __name__ != "driftswarm.runtime":  # the folder imported by its own name
    raise ImportError(f"import driftswarm.runtime.<module>, not {__name__}.<module>: the folder "
                      "runtime/ is the package driftswarm.runtime (pip install -e .)")
