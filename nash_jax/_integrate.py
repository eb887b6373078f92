"""Fixed-step integration of the Pontryagin BVP's vector field with diffrax."""

from typing import ClassVar

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._game import AbstractGame
from ._pmp import equilibrium_controls, pmp_vector_field

_rk4_tableau = diffrax.ButcherTableau(
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    b_error=np.zeros(4),
    c=np.array([0.5, 0.5, 1.0]),
)


class RK4(diffrax.AbstractERK):
    """The classical fourth-order Runge--Kutta method, for fixed steps.

    Multiple shooting differentiates every segment's flow in forward mode, so cost scales
    with the number of stages; four stages of fourth order is the sweet spot (SPEC.md:
    Tsit5 and Dopri5 cost 4-5x more per step). No embedded error estimate: use it with
    `diffrax.ConstantStepSize`.
    """

    tableau: ClassVar[diffrax.ButcherTableau] = _rk4_tableau
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        del terms
        return 4


def pack(x, costates):
    """Joint BVP state `z = (x, lambda_1, ..., lambda_P)` as one flat vector."""
    return jnp.concatenate([x, costates.reshape(-1)])


def unpack(game: AbstractGame, z):
    n = game.state_dim
    return z[..., :n], z[..., n:].reshape(*z.shape[:-1], game.n_players, n)


def _expand(game, w, active):
    """Full BVP state from its `active` components, the others zero."""
    if active is None:
        return w
    d = game.state_dim * (1 + game.n_players)
    return jnp.zeros(d, w.dtype).at[np.asarray(active)].set(w)


class _Field(eqx.Module):
    """The BVP vector field on the components `active` of `z` (all when `None`), the
    others held at zero: exact when nothing active depends on them (see
    `nash_jax.active_components`). With `with_losses`, the players' running losses are
    appended as quadrature states."""

    active: tuple[int, ...] | None = eqx.field(static=True)
    with_losses: bool = eqx.field(static=True, default=False)

    def __call__(self, t, y, game):
        del t
        w = y[0] if self.with_losses else y
        x, lam = unpack(game, _expand(game, w, self.active))
        dx, dlam = pmp_vector_field(game, x, lam)
        dz = pack(dx, dlam)
        dw = dz if self.active is None else dz[np.asarray(self.active)]
        if not self.with_losses:
            return dw
        return dw, game.running_loss(x, equilibrium_controls(game, x, lam))


def segment_flow(
    game: AbstractGame,
    z0: Float[Array, " bvp"],
    duration: Float[Array, ""],
    steps: int,
    active: tuple[int, ...] | None = None,
) -> Float[Array, " bvp"]:
    """`z(t + duration)` from `z(t) = z0` with `steps` RK4 steps.

    **Arguments:**
    - `game`: the game whose Pontryagin BVP is integrated.
    - `z0`: joint BVP state `(n + P n,)`, or its `active` components.
    - `duration`: segment length (> 0).
    - `steps`: number of fixed RK4 steps.
    - `active`: integrate only these components of `z` (the others held at zero).

    **Returns:** the BVP state (or its active components) at the end of the segment.
    """
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_Field(active)),
        RK4(),
        t0=0.0,
        t1=duration,
        dt0=duration / steps,
        y0=z0,
        args=game,
        saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=diffrax.ConstantStepSize(),
        adjoint=diffrax.ForwardMode(),
        max_steps=steps,
        throw=False,
    )
    return sol.ys[-1]


def segment_trajectory(
    game: AbstractGame,
    z0: Float[Array, " bvp"],
    duration: Float[Array, ""],
    steps: int,
    save_steps: bool = True,
    active: tuple[int, ...] | None = None,
) -> tuple[Float[Array, "saved bvp"], Float[Array, " players"]]:
    """The BVP state along a segment, and the running losses integrated over it (the same
    RK4 steps, with the losses as quadrature states).

    **Arguments:** as `segment_flow`, plus `save_steps`: save every step (`steps + 1`
    points starting at `z0`) or only the end point.

    **Returns:** `(zs, costs)`: `zs` of shape `(steps + 1, n + P n)` or `(1, n + P n)`, and
    `costs` `(P,)`, the integral of each player's running loss over the segment.
    """
    saveat = (
        diffrax.SaveAt(ts=jnp.linspace(0.0, duration, steps + 1))
        if save_steps
        else diffrax.SaveAt(t1=True)
    )
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_Field(active, with_losses=True)),
        RK4(),
        t0=0.0,
        t1=duration,
        dt0=duration / steps,
        y0=(z0, jnp.zeros(game.n_players, dtype=z0.dtype)),
        args=game,
        saveat=saveat,
        stepsize_controller=diffrax.ConstantStepSize(),
        max_steps=steps,
        throw=False,
    )
    zs, costs = sol.ys
    return zs, costs[-1]
