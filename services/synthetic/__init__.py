"""Synthetic workspace and object captures with ground truth (the demo's and the tests' input)."""
