"""Geometry: rotations (ZYX), quaternions, the paper's metrics."""
