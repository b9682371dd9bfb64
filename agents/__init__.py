"""Agents: the pure controller of one agent (its sensor, law and faults) and the node that
runs it on the bus."""
