"""Evaluation: point-splat renderer, metrics (CD, NML, normal-map MSE, FID), the protocol and its exports."""
