"""Scene generation: the built-in synthetic dataset with exact ground truth."""
