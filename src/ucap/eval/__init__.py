"""Evaluation: the harness, rendering, inspecting what a run or a dataset holds."""
