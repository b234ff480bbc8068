"""Evaluation metrics: Chamfer distance (defined once for the project), vertex error, MPJPE."""
