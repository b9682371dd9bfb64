"""The world: integrates the agents' motion, owns the truth, records the run."""
