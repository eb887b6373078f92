"""Initial guesses for the shooting unknowns from constant controls."""

import diffrax
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._game import AbstractGame
from ._integrate import RK4, pack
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
    ts = jnp.linspace(t0, game.horizon, num_segments + 1)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, x, args: game.dynamics(x, u)),
        RK4(),
        t0=t0,
        t1=game.horizon,
        dt0=(game.horizon - t0) / (num_segments * steps_per_segment),
        y0=x0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.ConstantStepSize(),
        max_steps=num_segments * steps_per_segment,
        throw=False,
    )
    xs, x_end = sol.ys[:-1], sol.ys[-1]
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
