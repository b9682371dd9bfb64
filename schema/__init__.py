"""The ground floor: the scenario model (files, validation, fault kinds) and the wire (the
only module that knows the bytes on the bus). It imports nothing else of the project."""

if __name__ != "driftswarm.schema":  # the folder imported by its own name
    raise ImportError(f"import driftswarm.schema.<module>, not {__name__}.<module>: the folder "
                      "schema/ is the package driftswarm.schema (pip install -e .)")
