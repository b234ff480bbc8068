"""Capture: fit the motion prior's latent primitives and body shape to untracked point clouds."""
