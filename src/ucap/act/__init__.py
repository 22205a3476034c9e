"""Acting: inference settings (methods), the planner's sampling, snapping plans, ``load_agent``."""
