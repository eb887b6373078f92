"""Derivatives through equilibria: differentiable equilibria with implicit derivatives
(`_differentiable`) and inverse games, parameters fitted to observed trajectories
(`_inverse`). The public names are re-exported from `nash_jax`."""
