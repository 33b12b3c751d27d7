"""The paper's four MLP cells (AugNet)."""
