"""Initial guesses for the shooting unknowns from constant controls."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._game import AbstractGame
from .._pmp import control_owners, terminal_costates
from ._integrate import RK4, integrate_fixed, pack
from ._linear import solve_lane
from ._shooting import ShootingUnknowns


def constant_control_guess(
    game: AbstractGame,
    x0: Float[Array, " state"],
    t0: Float[Array, ""],
    controls: Float[Array, " players"],
    num_segments: int,
    steps_per_segment: int = 4,
) -> ShootingUnknowns:
    """Shooting unknowns for the trajectory driven by constant `controls` from `x0`.

    States: the dynamics integrated under the (clipped) constant controls. Co-states: for
    each player, the terminal co-state `-grad_x g_i(x(T))` corrected within the span of its
    control directions `b_j = df/du_j` (its own entries `j`) so that `dH_i/du_j = 0` at that
    control (`lambda_i . b_j = dl_i/du_j`, the smallest such correction). For the
    intersection game this is the classic guess `lambda_i[v_i] = 2 a_i`,
    `lambda_i[d_i] = alpha`.

    **Arguments:**
    - `game`: the game.
    - `x0`: initial state `(n,)`; `t0`: initial time.
    - `controls`: constant controls `(m,)`, clipped to the box.
    - `num_segments`: `M`; the guess is evaluated at the `M` segment starts.
    - `steps_per_segment`: RK4 steps for the state rollout.

    **Returns:** `ShootingUnknowns` of the full system: `costates0 (P n,)` and
    `nodes (M-1, n + P n)`.
    """
    u = jnp.clip(controls, game.control_lower, game.control_upper)
    term = diffrax.ODETerm(lambda t, x, args: game.dynamics(x, u))
    steps = num_segments * steps_per_segment
    xs = integrate_fixed(term, RK4(), x0, t0, game.horizon, steps, save_steps=True)
    xs, x_end = xs[:-1:steps_per_segment], xs[-1]
    lam_end = terminal_costates(game, x_end)

    owner = control_owners(game)
    scalar = bool(np.array_equal(owner, np.arange(len(owner))))  # one control per player

    def costates_at(x):
        b = jax.jacfwd(game.dynamics, argnums=1)(x, u).T  # (m, n): row j = df/du_j
        if scalar:  # player i's row along its one direction b_i (no Gram solve)
            dl = jnp.diagonal(jax.jacfwd(game.running_loss, argnums=1)(x, u))  # dl_i/du_i
            bb = jnp.sum(b * b, axis=1)
            return lam_end + ((dl - jnp.sum(lam_end * b, axis=1)) / bb)[:, None] * b
        dl = jax.jacfwd(game.running_loss, argnums=1)(x, u)[owner, np.arange(len(owner))]
        rows = []
        for i, own in enumerate(game.player_controls):
            bi, lam = b[np.asarray(own)], lam_end[i]
            mismatch = dl[np.asarray(own)] - bi @ lam  # (m_i,)
            gram = bi @ bi.T
            scale = jnp.trace(gram) / len(own)
            coeff = solve_lane(gram + 1e-12 * scale * jnp.eye(len(own)), mismatch)
            rows.append(lam + coeff @ bi)
        return jnp.stack(rows)

    lams = jax.vmap(costates_at)(xs)
    nodes = jax.vmap(pack)(xs[1:], lams[1:])
    return ShootingUnknowns(costates0=lams[0].reshape(-1), nodes=nodes)
