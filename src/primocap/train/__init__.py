"""Training loops: stage 1 (motion prior) and stage 2 (point-cloud mapping)."""
