"""The problem: plant families, specs, step targets, the design."""
