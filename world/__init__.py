"""The world: the pure tick policy and integrators, and the node that owns the truth on the
bus and records the run."""
