"""Training: settings and presets, the loop, evaluation."""
