"""Float64 for the BVP machinery."""

import jax


def enable_x64() -> None:
    """Switch JAX to float64 (`jax_enable_x64`), as the shooting solver needs.

    Called by the entry points that build games and solve them (`intersection`, `solve`).
    Arrays created before the switch keep their dtype.
    """
    if not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)
