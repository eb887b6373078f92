"""Initial guesses for the shooting unknowns from constant controls."""

import diffrax
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._game import AbstractGame
from ._integrate import RK4, integrate_fixed, pack
from ._pmp import terminal_costates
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
    each player, the component along its control direction `b_i = df/du_i` that makes
    `dH_i/du_i = 0` at that control (`lambda_i . b_i = dl_i/du_i`), plus the rest of the
    terminal co-state `-grad_x g_i(x(T))` orthogonal to `b_i`. For the intersection game this
    is the classic guess `lambda_i[v_i] = 2 a_i`, `lambda_i[d_i] = alpha`.

    **Arguments:**
    - `game`: the game.
    - `x0`: initial state `(n,)`; `t0`: initial time.
    - `controls`: constant controls `(P,)`, clipped to the box.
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

    def costates_at(x):
        b = jax.jacfwd(game.dynamics, argnums=1)(x, u).T  # (P, n): row i = df/du_i
        dl = jnp.diagonal(jax.jacfwd(game.running_loss, argnums=1)(x, u))  # dl_i/du_i
        bb = jnp.sum(b * b, axis=1)
        along = jnp.sum(lam_end * b, axis=1) / bb
        return lam_end + ((dl - along) / bb)[:, None] * b

    lams = jax.vmap(costates_at)(xs)
    nodes = jax.vmap(pack)(xs[1:], lams[1:])
    return ShootingUnknowns(costates0=lams[0].reshape(-1), nodes=nodes)
