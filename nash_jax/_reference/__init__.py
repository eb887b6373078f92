"""Independent reference solvers for tests and benchmarks (users never need them): scipy's
`solve_bvp` on the intersection game's BVP written out in NumPy (`_intersection`, which
imports nothing from the JAX side of nash_jax) and on any game's autodiff-derived BVP
(`_generic`)."""
