"""Influence models: pair maps psi_pair(d, alpha), the product and neighbourhood rules, critical
distances and the square-grid density model (numpy and scipy only)."""
