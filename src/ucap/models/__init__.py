"""The learned models: the planner's networks and EDM, the IVDs, the IL policies, the instruction encoders, grounding,
the learned dynamics."""
