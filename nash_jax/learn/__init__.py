"""Learning equilibrium policies (SPEC.md: Data and evaluation; docs/LEARNING.md)."""
