"""File formats: point-cloud sequences, meshes, atomic writes."""
