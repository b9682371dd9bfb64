"""Agents: the local control law (pure) and the agent node that runs it on the bus."""
