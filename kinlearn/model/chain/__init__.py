"""The chain model: a learned product of per-control matrices."""
