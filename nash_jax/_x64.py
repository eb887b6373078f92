"""Float64 for the BVP machinery."""

import equinox as eqx
import jax
import jax.numpy as jnp


def enable_x64() -> None:
    """Switch JAX to float64 (`jax_enable_x64`), as the shooting solver needs.

    Called by the entry points that build games and solve them (`intersection`, `solve`).
    Arrays created before the switch keep their dtype.
    """
    if not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)


def float64_game(game):
    """`game` with every floating-point leaf as a float64 array (call `enable_x64` first):
    what the compiled solver programs take, so their dtypes do not depend on how the game
    was built."""
    return jax.tree.map(
        lambda a: jnp.asarray(a, dtype=jnp.float64) if eqx.is_inexact_array(a) else a, game
    )
