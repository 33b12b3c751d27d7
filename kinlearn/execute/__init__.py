"""Execution: path tasks, IK, trajectory smoothing, the executor."""
