"""Sweep configs for `tofjax sweep` (loaded by path, like the run configs one folder up)."""
