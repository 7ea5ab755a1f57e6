"""Occupancy mapping from depth maps with poses (OctoMap semantics on a dense grid), and planning on the maps."""
