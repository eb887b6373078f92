"""The solver core: integration of the Pontryagin BVP (`_integrate`), multiple shooting
(`_shooting`), Newton's method with step control on one lane and on blocks of lanes
(`_newton`), initial guesses (`_guesses`), the batched multi-start search (`_solve`), and the
CPU devices and compilation cache it runs with (`_devices`, `_cpu_backend`,
`_compilation_cache`). The public names are re-exported from `nash_jax`."""
