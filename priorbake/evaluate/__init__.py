"""Priors against ground truth: metrics, ground-truth readers, the per-cache evaluation."""
