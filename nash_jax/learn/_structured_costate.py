"""The intersection game's co-states rebuilt from structure parameters, in JAX.

The JAX twin of `nash_jax.data.reconstruct_costate` (see `nash_jax/data/_structure.py` for
the model): `y_i = (lambda_i[v_i](T), t_in_i, t_out_i, q_i)` gives

    lambda_i[d_i](t) = alpha - q_i 1(t_in_i <= t < t_out_i),
    lambda_i[v_i](t) = lambda_i[v_i](T) + alpha (T - t) - q_i max(0, t_out_i - max(t, t_in_i)).

Pure, `jit`- and `vmap`-able; used by the co-state network (current co-state and
predicted trajectory) and by the PMP-compliance acquisition.
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float


def structured_costate(
    y: Float[Array, "players 4"],
    t: Float[ArrayLike, ""],
    alpha: Float[ArrayLike, ""],
    horizon: Float[ArrayLike, ""],
) -> tuple[Float[Array, " players"], Float[Array, " players"]]:
    """`(lambda_i[d_i](t), lambda_i[v_i](t))` of every player from the structure `y`.

    **Arguments:**
    - `y`: `(P, 4)` rows `(lambda_i[v_i](T), t_in_i, t_out_i, q_i)`.
    - `t`: a time (scalar; `vmap` for several).
    - `alpha`, `horizon`: the game's `alpha` and `T`.

    **Returns:** `(lambda_d, lambda_v)`, each `(P,)`.
    """
    lam_T, t_in, t_out, q = y[:, 0], y[:, 1], y[:, 2], y[:, 3]
    inside = (t >= t_in) & (t < t_out)
    lam_d = alpha - jnp.where(inside, q, 0.0)
    lam_v = lam_T + alpha * (horizon - t) - q * jnp.maximum(0.0, t_out - jnp.maximum(t, t_in))
    return lam_d, lam_v
