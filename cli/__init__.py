"""The ``driftswarm`` command line: the dispatcher and the roles' thin entry points."""

if __name__ != "driftswarm.cli":  # the folder imported by its own name
    raise ImportError(f"import driftswarm.cli.<module>, not {__name__}.<module>: the folder "
                      "cli/ is the package driftswarm.cli (pip install -e .)")
