"""Visualisation: headless renders (PNG/GIF) and a self-contained offline HTML viewer."""
