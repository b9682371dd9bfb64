"""Seeing a swarm: the Rerun sink (the only importer of rerun), the live view and replay."""
