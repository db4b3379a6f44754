"""A tiny drone application under test: what an integrator's own code looks like."""
