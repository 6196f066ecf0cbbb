"""Embedded data: default pair maps (each with the exact command that made it) and measured tables."""
