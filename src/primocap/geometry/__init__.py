"""Pure tensor geometry: rotation representations, surface sampling."""
