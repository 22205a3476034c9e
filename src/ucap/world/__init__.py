"""The world the agents act in: the minigrid levels, layouts and their splits, the expert, frames and their true
dynamics, procedural embodiments."""
