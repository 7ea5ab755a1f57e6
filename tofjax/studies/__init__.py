"""Studies built on sweeps: the statistics that decide what a sweep's table may claim."""
