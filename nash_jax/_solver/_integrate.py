"""Fixed-step integration of the Pontryagin BVP's vector field with diffrax."""

import functools
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PyTree

from .._game import AbstractGame
from .._pmp import equilibrium_controls, pmp_vector_field


class RK4(diffrax.AbstractSolver):
    """The classical fourth-order Runge--Kutta method as a diffrax solver, for fixed steps.

    Multiple shooting differentiates every segment's flow in forward mode, so cost scales
    with the number of stages: four stages of fourth order is the sweet spot (SPEC.md:
    Tsit5 and Dopri5, with more stages, cost more per step). The stages are unrolled rather
    than looped as in diffrax's `AbstractERK`, which is cheaper under `jax.jacfwd`
    (docs/SOLVER.md, 'Multiple shooting'). No embedded error estimate: use fixed steps
    (`integrate_fixed`, or `diffrax.ConstantStepSize`).
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def order(self, terms):
        del terms
        return 4

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        control = terms.contr(t0, t1)
        half = 0.5 * (t1 - t0)

        def stage(t, y):
            return terms.vf_prod(t, y, args, control)

        def axpy(a, x, y):
            return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)

        k1 = stage(t0, y0)
        k2 = stage(t0 + half, axpy(0.5, k1, y0))
        k3 = stage(t0 + half, axpy(0.5, k2, y0))
        k4 = stage(t1, axpy(1.0, k3, y0))
        y1 = jax.tree.map(
            lambda y, a, b, c, d: y + (a + 2 * b + 2 * c + d) / 6, y0, k1, k2, k3, k4
        )
        dense_info = dict(y0=y0, y1=y1)
        return y1, None, dense_info, None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


def integrate_fixed(
    term: diffrax.AbstractTerm,
    solver: diffrax.AbstractSolver,
    y0: PyTree,
    t0: Float[Array, ""],
    t1: Float[Array, ""],
    steps: int | Int[Array, ""],
    args: PyTree = None,
    save_steps: bool = False,
) -> PyTree:
    """`steps` equal steps of a diffrax `solver` from `t0` to `t1`, as a `lax.scan`.

    The fixed-step special case of `diffrax.diffeqsolve(..., ConstantStepSize())`
    without its adaptive loop, so forward-mode differentiation needs no special adjoint
    and costs a third less. `steps` may be a traced integer (then a `lax.fori_loop` with
    that trip count: the same steps, one compiled program for every count; forward-mode
    differentiation only, and not with `save_steps`, whose output shape it sets).

    **Returns:** the solution at `t1` or, with `save_steps`, at all `steps + 1` times
    (leading axis).
    """
    dt = (t1 - t0) / steps
    state = solver.init(term, t0, t0 + dt, y0, args)

    def body(carry, i):
        y, state = carry
        ta = t0 + i * dt
        y1, _, _, state, _ = solver.step(term, ta, ta + dt, y, args, state, False)
        return (y1, state), (y1 if save_steps else None)

    if not isinstance(steps, (int, np.integer)):
        if save_steps:
            raise ValueError("integrate_fixed: `save_steps` needs a static (Python int) `steps`")
        y_end, _ = jax.lax.fori_loop(0, steps, lambda i, c: body(c, i)[0], (y0, state))
        return y_end
    (y_end, _), ys = jax.lax.scan(body, (y0, state), jnp.arange(steps))
    if not save_steps:
        return y_end
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), y0, ys)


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
        return _field_value(self, y, game)


@eqx.filter_jit
def _field_value(field: _Field, y, game: AbstractGame):
    """`_Field`'s value, as a nested jitted function: every RK4 stage of every program
    reuses one trace of the autodiff-derived field (and JAX caches one of each of its
    derivatives and batchings) instead of tracing it afresh per stage and per program;
    XLA inlines the call, so the compiled programs compute the same."""
    w = y[0] if field.with_losses else y
    x, lam = unpack(game, _expand(game, w, field.active))
    dx, dlam = pmp_vector_field(game, x, lam)
    dz = pack(dx, dlam)
    dw = dz if field.active is None else dz[np.asarray(field.active)]
    if not field.with_losses:
        return dw
    return dw, game.running_loss(x, equilibrium_controls(game, x, lam))


def segment_flow(
    game: AbstractGame,
    z0: Float[Array, " bvp"],
    duration: Float[Array, ""],
    steps: int | Int[Array, ""],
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
    term = diffrax.ODETerm(_Field(active))
    return integrate_fixed(term, RK4(), z0, 0.0, duration, steps, args=game)


def rows_times(a, B):
    """`a @ B` over the last axis of `a` as an elementwise product and sum (tiny batched
    matmuls are slow on CPU under vmap)."""
    return jnp.sum(a[..., :, None] * B, axis=-2)


def _column_colouring(sparsity: tuple[tuple[int, ...], ...]) -> np.ndarray:
    """A colour per column such that no two columns of one colour share a row (greedy,
    columns in order): one forward-mode tangent per colour gives every nonzero entry."""
    colour = np.full(len(sparsity), -1)
    for c in range(len(sparsity)):
        taken = {colour[b] for row in sparsity if c in row for b in row if b != c}
        colour[c] = min(set(range(len(sparsity))) - taken)
    return colour


@functools.cache
def _compressed_layout(sparsity: tuple[tuple[int, ...], ...]):
    """For a Jacobian pattern: the column colouring, one unit seed per colour `(a, k)`,
    and each row's nonzero columns padded to the widest row `(a, w)` with a mask."""
    colour = _column_colouring(sparsity)
    seeds = np.eye(colour.max() + 1)[colour]
    width = max(1, max(len(row) for row in sparsity))
    cols = np.zeros((len(sparsity), width), int)
    nonzero = np.zeros(cols.shape, bool)
    for r, row in enumerate(sparsity):
        cols[r, : len(row)], nonzero[r, : len(row)] = row, True
    return colour, seeds, cols, nonzero


class _VariationalField(eqx.Module):
    """The BVP vector field on `active` components together with its variational
    equation: on `(w, J)`, `(F(w), dF/dw(w) J)`. RK4 on this augmented system gives the
    exact Jacobian of the RK4 flow of `F` (explicit Runge--Kutta methods commute with
    linearisation), with the field's Jacobian taken once per stage by forward mode and
    applied to `J` as a small product. Against `jax.jacfwd` through the whole flow (dense
    tangents) it is faster or slower depending on how XLA fuses the field (measured by
    `benchmarks/newton_round.py`; docs/SOLVER.md, 'Multiple shooting').

    `sparsity` (`nash_jax.jacobian_sparsity`: per row of `dF/dw`, its nonzero columns),
    if given: one tangent per colour of `_column_colouring` instead of one per column
    (for the intersection game's 8 active components, 2 instead of 8), and the product
    with `J` over the nonzero entries only. Without it, unit tangents and a dense
    product."""

    field: _Field
    sparsity: tuple[tuple[int, ...], ...] | None = eqx.field(static=True, default=None)

    def __call__(self, t, y, game):
        w, J = y
        if self.sparsity is None:
            A, dw = jax.jacfwd(lambda v: (self.field(t, v, game),) * 2, has_aux=True)(w)
            return dw, rows_times(A, J)
        colour, seeds, cols, nonzero = _compressed_layout(self.sparsity)
        dw, compressed = jax.vmap(
            lambda s: jax.jvp(lambda v: self.field(t, v, game), (w,), (s,)),
            in_axes=1, out_axes=(None, 1),
        )(jnp.asarray(seeds, w.dtype))
        # entry (r, cols[r, k]) of dF/dw is in the column of its colour
        entries = compressed[np.arange(cols.shape[0])[:, None], colour[cols]]
        entries = jnp.where(nonzero, entries, 0.0)
        return dw, jnp.sum(entries[:, :, None] * J[cols], axis=1)


def segment_flow_and_jacobian(
    game: AbstractGame,
    z0: Float[Array, " bvp"],
    duration: Float[Array, ""],
    steps: int | Int[Array, ""],
    active: tuple[int, ...] | None = None,
    sparsity: tuple[tuple[int, ...], ...] | None = None,
) -> tuple[Float[Array, " bvp"], Float[Array, "bvp bvp"]]:
    """`segment_flow` and its Jacobian in `z0`, by RK4 on the variational equation (the
    same steps, so the Jacobian is the RK4 flow's own, to roundoff).

    **Arguments:** as `segment_flow`, plus `sparsity`: the vector field's Jacobian
    pattern on the integrated components (`nash_jax.jacobian_sparsity`), to take it with
    fewer tangents; `None` takes it densely.

    **Returns:** `(z_end, d z_end / d z0)`, shapes `(a,)` and `(a, a)` (`a`: the number of
    components integrated).
    """
    term = diffrax.ODETerm(_VariationalField(_Field(active), sparsity))
    y0 = (z0, jnp.eye(z0.shape[0], dtype=z0.dtype))
    return integrate_fixed(term, RK4(), y0, 0.0, duration, steps, args=game)


def segment_trajectory(
    game: AbstractGame,
    z0: Float[Array, " bvp"],
    duration: Float[Array, ""],
    steps: int | Int[Array, ""],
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
    term = diffrax.ODETerm(_Field(active, with_losses=True))
    y0 = (z0, jnp.zeros(game.n_players, dtype=z0.dtype))
    zs, costs = integrate_fixed(term, RK4(), y0, 0.0, duration, steps, game, save_steps)
    if not save_steps:
        zs, costs = zs[None], costs[None]
    return zs, costs[-1]
