"""What the four roles (agents, world, analysis, deploy) share: the scenario model and the wire schema."""
