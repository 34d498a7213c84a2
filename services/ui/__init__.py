"""ui service: the viser dashboard."""
