"""Differentiable open-loop Nash equilibria: a Newton polish of a known equilibrium with
its derivative by the implicit function theorem.

`nash_jax.solve` makes discrete, host-side choices (guess tiers, continuous batching, the
lowest-cost equilibrium). Given its answer as a warm start, `differentiable_equilibrium`
re-converges the *full* shooting system (every co-state entry, so that the co-states on the
other players' states are differentiable too) by Newton's method, and attaches the
derivative of the root `y*(p)` of `F(y, p) = 0`, `p = (game, x0, t0)`:

    dy*/dp . dp = -F_y^{-1} (F_p . dp),

as a `custom_jvp`. `F_p . dp` is one forward-mode pass of the residual in the parameters;
the solve with `F_y` reuses the structure `ShootingNewton` exploits: per-segment Jacobians
and condensing to one `(m, m)` system in the initial co-states. The Newton iterations are
never differentiated. Reverse mode (`jax.grad`) transposes the same linear rule.

The outputs (states, co-states and controls at every RK4 step, and each player's value
with its running loss as an RK4 quadrature state) are then computed from `y*` by ordinary
autodiff, so they are the exact derivatives of the discrete solution functional.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PyTree

from .._game import AbstractGame
from .._pmp import hamiltonians
from .._solver._integrate import pack
from .._solver._newton import newton_polish
from .._solver._shooting import MultipleShooting, ShootingLinearisation, ShootingUnknowns
from .._solver._solve import SolverOptions
from .._x64 import enable_x64

_MAX_CONDITION = 1e12
"""Tangent systems with a larger condition number are flagged (`gradient_ok=False`)."""


class DifferentiableEquilibrium(eqx.Module):
    """One open-loop Nash equilibrium whose every field is differentiable in the game's
    float fields, the initial state and the initial time (leading batch axes under `vmap`).

    Fields (`K` grid points, `P` players, `n` state entries):
    - `x0 (n,)`, `t0 ()`: the game solved, on `[t0, T]`.
    - `ts (K,)`: the grid `linspace(t0, T, K)` (every RK4 step). It moves with `t0`, so a
      derivative in `t0` of a grid field is that of the solution at the moving grid point.
    - `states (K, n)`, `costates (K, P, n)` (SPEC.md's sign), `controls (K, m)` (`m` control entries).
    - `values (P,)`: each player's cost, the running losses integrated by the same RK4
      steps plus the terminal loss.
    - `residual ()`: max-abs shooting residual of the full system at Newton's last
      evaluation (the returned root is one Newton step beyond it, so more accurate).
    - `converged ()`: `residual < tol`.
    - `condition ()`: 2-norm condition number of the condensed `(m, m)` tangent system.
    - `gradient_ok ()`: converged, finite Jacobians and `condition <= max_condition`. Where
      it is False every field is held constant under differentiation (its derivatives are
      exactly zero, never NaN), so such a sample drops out of a batched gradient; its values
      are those of the last Newton iterate (or of the warm start, if Newton diverged) and
      are for diagnosis only.
    - `iterations ()`: Newton iterations of the polish.
    """

    x0: Float[Array, " n"]
    t0: Float[Array, ""]
    ts: Float[Array, " K"]
    states: Float[Array, "K n"]
    costates: Float[Array, "K P n"]
    controls: Float[Array, "K m"]
    values: Float[Array, " P"]
    residual: Float[Array, ""]
    converged: Bool[Array, ""]
    condition: Float[Array, ""]
    gradient_ok: Bool[Array, ""]
    iterations: Int[Array, ""]


# ---------------------------------------------------------------------------------------
# The root, with its implicit derivative
# ---------------------------------------------------------------------------------------


def _shooting(game, options: SolverOptions) -> MultipleShooting:
    return MultipleShooting(game, options.num_segments, options.steps_per_segment)


def _polish(game, x0, t0, y_warm, *, options, tol, max_iterations, max_condition):
    """Newton on the full shooting system from `y_warm`; the root, its diagnostics and
    the condensed Jacobian there (entries of a flagged sample replaced by harmless ones).

    Plain Newton with `options.max_step` as step limit, no backtracking: the warm start is
    an equilibrium (of nearby parameters), where Newton converges quadratically; choosing
    and reaching an equilibrium from afar is `nash_jax.solve`'s job. (Backtracking would
    also cost compile time in every differentiated program.)"""
    shooting = _shooting(game, options)
    y, lin, residual, iterations = newton_polish(
        shooting, y_warm, (x0, t0), tol=tol, max_iterations=max_iterations,
        max_step=options.max_step,
    )  # fmt: skip
    finite_y = jnp.all(jnp.array([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(y)]))
    # where Newton diverged, fall back to the warm start (its finite entries), so that the
    # outputs, and their (masked) derivatives, stay finite
    fallback = jax.tree.map(lambda b: jnp.where(jnp.isfinite(b), b, 0.0), y_warm)
    y = jax.tree.map(lambda a, b: jnp.where(finite_y, a, b), y, fallback)
    converged = finite_y & (residual < tol)
    finite = jnp.all(jnp.isfinite(lin.jacs)) & jnp.all(jnp.isfinite(lin.K))
    K = jnp.where(finite, lin.K, jnp.eye(lin.K.shape[0], dtype=lin.K.dtype))
    condition = jnp.linalg.cond(K)
    condition = jnp.where(finite & jnp.isfinite(condition), condition, jnp.inf)
    ok = converged & finite & (condition <= max_condition)
    # a flagged sample's tangent system: zero Jacobians and K = I keep every tangent and
    # cotangent finite (and they are masked to zero anyway)
    lin = ShootingLinearisation(
        jacs=jnp.where(ok, lin.jacs, 0.0),
        c_jac=jnp.where(ok, lin.c_jac, 0.0),
        S_rest=jnp.where(ok, lin.S_rest, 0.0),
        K=jnp.where(ok, K, jnp.eye(K.shape[0], dtype=K.dtype)),
    )
    diagnostics = (residual, converged, condition, ok, iterations)
    return y, diagnostics, lin


@eqx.filter_custom_jvp
def _root(game, x0, t0, y_warm, **settings):
    y, diagnostics, _ = _polish(game, x0, t0, y_warm, **settings)
    return y, diagnostics


def _tangent_or_zeros(primal, tangent):
    """`tangent` with symbolic zeros (`None`) materialised like `primal`."""
    if tangent is None:
        return jax.tree.map(jnp.zeros_like, primal)
    return jax.tree.map(
        lambda p, t: None if p is None else (jnp.zeros_like(p) if t is None else t),
        primal,
        tangent,
        is_leaf=lambda a: a is None,
    )


@_root.def_jvp
def _root_jvp(primals, tangents, **settings):
    game, x0, t0, y_warm = primals
    t_game, t_x0, t_t0, _ = tangents  # the warm start does not move the root
    y, diagnostics, lin = _polish(game, x0, t0, y_warm, **settings)
    ok = diagnostics[3]
    diff_game, static_game = eqx.partition(game, eqx.is_inexact_array)
    if t_game is not None:
        t_game = eqx.filter(t_game, eqx.is_inexact_array)
    t_diff_game = _tangent_or_zeros(diff_game, t_game)
    t_x0 = _tangent_or_zeros(x0, t_x0)
    t_t0 = _tangent_or_zeros(t0, t_t0)

    def residual(g, x, t):
        shooting = _shooting(eqx.combine(g, static_game), settings["options"])
        return shooting.residual(y, (x, t))

    _, (r_defects, r_terminal) = jax.jvp(residual, (diff_game, x0, t0), (t_diff_game, t_x0, t_t0))
    dy = lin.correction(r_defects, r_terminal)
    dy = jax.tree.map(lambda a: jnp.where(ok, a, 0.0), dy)
    return (y, diagnostics), (dy, jax.tree.map(lambda _: None, diagnostics))


# ---------------------------------------------------------------------------------------
# Warm start and outputs
# ---------------------------------------------------------------------------------------


def _interp_columns(t_new, ts, values):
    """Linear interpolation of every column of `values (K, ...)` at `t_new`."""
    flat = values.reshape(values.shape[0], -1)
    out = jax.vmap(lambda col: jnp.interp(t_new, ts, col), in_axes=1, out_axes=-1)(flat)
    return out.reshape(*jnp.shape(t_new), *values.shape[1:])


def _warm_unknowns(shooting: MultipleShooting, warm_start, t0) -> ShootingUnknowns:
    """Full-system shooting unknowns from a solution on a grid, at this `t0`'s nodes
    (linear interpolation; exact where the grids match). Never differentiated."""
    sg = jax.lax.stop_gradient
    ts, states, costates = sg(warm_start.ts), sg(warm_start.states), sg(warm_start.costates)
    t0 = sg(t0)
    h = sg(shooting.segment_duration(t0))
    t_nodes = t0 + h * jnp.arange(1, shooting.num_segments, dtype=ts.dtype)
    nodes = _interp_columns(t_nodes, ts, jax.vmap(pack)(states, costates))
    costates0 = _interp_columns(t0, ts, costates).reshape(-1)
    return ShootingUnknowns(costates0, nodes)


def _check(game: AbstractGame, x0, t0, warm_start, options, tol, max_iterations):
    n, P = game.state_dim, game.n_players
    if not isinstance(options, SolverOptions):
        raise ValueError(
            f"`options` must be a nash_jax.SolverOptions, got {type(options).__name__}"
        )
    if not (isinstance(tol, float) and tol > 0):
        raise ValueError(f"`tol` must be a float > 0, got {tol!r}")
    if (
        isinstance(max_iterations, bool)
        or not isinstance(max_iterations, int)
        or max_iterations < 1
    ):
        raise ValueError(f"`max_iterations` must be an integer >= 1, got {max_iterations!r}")
    if jnp.shape(x0) != (n,):
        raise ValueError(f"`x0` must have shape ({n},), got {jnp.shape(x0)}")
    if jnp.shape(t0) != ():
        raise ValueError(f"`t0` must be a scalar, got shape {jnp.shape(t0)}")
    for name in ("ts", "states", "costates"):
        if not hasattr(warm_start, name):
            raise ValueError(
                f"`warm_start` must have `ts`, `states` and `costates` (an Equilibria row or "
                f"a DifferentiableEquilibrium); it has no `{name}`"
            )
    K = jnp.shape(warm_start.ts)
    if len(K) != 1 or K[0] < 2:
        raise ValueError(f"`warm_start.ts` must have shape (K,) with K >= 2, got {K}")
    if jnp.shape(warm_start.states) != (K[0], n) or jnp.shape(warm_start.costates) != (K[0], P, n):
        raise ValueError(
            f"`warm_start.states` / `.costates` must have shapes ({K[0]}, {n}) / "
            f"({K[0]}, {P}, {n}), got {jnp.shape(warm_start.states)} / "
            f"{jnp.shape(warm_start.costates)}"
        )


def differentiable_equilibrium(
    game: AbstractGame,
    x0: Float[Array, " n"],
    t0: Float[Array, ""] | float,
    warm_start: PyTree,
    *,
    options: SolverOptions = SolverOptions(),
    tol: float = 1e-10,
    max_iterations: int = 10,
    max_condition: float = _MAX_CONDITION,
) -> DifferentiableEquilibrium:
    """The open-loop Nash equilibrium of `game` from `(x0, t0)` next to `warm_start`, as a
    differentiable function of the game's float fields, `x0` and `t0`.

    Pure JAX: `jit`, `vmap` (one state per lane), `jax.grad`, `jax.jacfwd` and
    `jax.jacrev` all apply. The equilibrium is the one Newton reaches from `warm_start`
    (for a batch from `nash_jax.solve`, its lowest-cost choice); derivatives are those of
    that equilibrium, by the implicit function theorem at the converged shooting system.

    **Arguments:**
    - `game`: the game; derivatives flow to every float field (e.g. an `IntersectionGame`'s
      `b, gamma, theta, alpha, vbar, R, L, W, control_lower, control_upper, horizon`).
    - `x0`: initial state `(n,)`.
    - `t0`: initial time in `[0, T)`.
    - `warm_start`: anything with `ts (K,)`, `states (K, n)` and `costates (K, P, n)`: one
      row of an `Equilibria` (`jax.tree.map(lambda a: a[i], eq)`), or a
      `DifferentiableEquilibrium`. It is interpolated at the segment nodes and never
      differentiated.
    - `options`: `SolverOptions` for the discretisation (`num_segments`,
      `steps_per_segment`) and Newton's step control; use those of the warm start's solve.
    - `tol`: convergence threshold on the max-abs shooting residual (tight: the derivative
      is that of the exact root).
    - `max_iterations`: Newton iterations of the polish.
    - `max_condition`: tangent systems with a larger condition number are flagged.

    **Returns:** a `DifferentiableEquilibrium`; check `gradient_ok`.

    **Raises:** `ValueError` for wrong shapes or settings (shapes are checked at trace time).
    """
    enable_x64()
    _check(game, x0, t0, warm_start, options, tol, max_iterations)
    dtype = jnp.float64
    x0 = jnp.asarray(x0, dtype)
    t0 = jnp.asarray(t0, dtype)
    shooting = _shooting(game, options)
    y_warm = _warm_unknowns(shooting, warm_start, t0)
    settings = dict(
        options=options, tol=tol, max_iterations=max_iterations, max_condition=max_condition
    )
    y, (residual, converged, condition, ok, iterations) = _root(
        game, x0, t0, y_warm, **settings
    )
    ts, x, lam, u, values = shooting.dense_output(y, x0, t0)[:5]

    def hold(a):  # a flagged sample does not move under differentiation
        return jnp.where(ok, a, jax.lax.stop_gradient(a))

    return DifferentiableEquilibrium(
        x0=x0,
        t0=t0,
        ts=hold(ts),
        states=hold(x),
        costates=hold(lam),
        controls=hold(u),
        values=hold(values),
        residual=residual,
        converged=converged,
        condition=condition,
        gradient_ok=ok,
        iterations=iterations,
    )


@eqx.filter_jit
def _batched(game, x0, t0, warm_start, settings):
    fn = lambda x, t, w: differentiable_equilibrium(game, x, t, w, **settings)  # noqa: E731
    return jax.vmap(fn)(x0, t0, warm_start)


def _broadcast_t0(t0, N):
    t0 = jnp.asarray(t0, jnp.float64)
    if t0.ndim == 0:
        return jnp.full((N,), t0)
    if t0.shape != (N,):
        raise ValueError(f"`t0` must be a scalar or have shape ({N},), got {t0.shape}")
    return t0


def _check_batch(game, x0, t0, warm_start):
    n = game.state_dim
    if jnp.ndim(x0) != 2 or jnp.shape(x0)[1] != n:
        raise ValueError(f"`x0` must have shape (N, {n}), got {jnp.shape(x0)}")
    N = jnp.shape(x0)[0]
    t0 = _broadcast_t0(t0, N)
    if not isinstance(t0, jax.core.Tracer):
        T = game.horizon
        if not isinstance(T, jax.core.Tracer):
            t = np.asarray(t0)
            if not np.all(np.isfinite(t)) or np.any(t < 0) or np.any(t >= float(T)):
                raise ValueError(f"`t0` must lie in [0, T) = [0, {float(T)}), got {t}")
    if jnp.shape(getattr(warm_start, "ts", None))[:1] != (N,):
        raise ValueError(f"`warm_start` must have a leading axis of N = {N} (`ts (N, K)`)")
    return t0


def differentiable_equilibria(
    game: AbstractGame,
    x0: Float[Array, "N n"],
    t0: Float[Array, ""] | Float[Array, " N"],
    warm_start: PyTree,
    *,
    options: SolverOptions = SolverOptions(),
    tol: float = 1e-10,
    max_iterations: int = 10,
    max_condition: float = _MAX_CONDITION,
) -> DifferentiableEquilibrium:
    """`differentiable_equilibrium` over a batch (`vmap`, compiled once per shape).

    **Arguments:** as `differentiable_equilibrium`, with a leading axis `N` on `x0 (N, n)`,
    `t0` (a scalar or `(N,)`) and `warm_start` (e.g. the whole `Equilibria` from
    `nash_jax.solve(game, x0, t0, options=options)`).

    **Returns:** a `DifferentiableEquilibrium` with a leading axis `N` on every field.
    """
    x0, t0, warm = _batch_inputs(game, x0, t0, warm_start)
    settings = dict(
        options=options, tol=tol, max_iterations=max_iterations, max_condition=max_condition
    )
    return _batched(game, x0, t0, warm, settings)


class _GridSolution(eqx.Module):
    ts: Array
    states: Array
    costates: Array


def _batch_inputs(game, x0, t0, warm_start):
    """The batch entry points' common start: float64 on, the inputs checked
    (`_check_batch`), `x0` as float64, `t0 (N,)` and the warm start's grid solution."""
    enable_x64()
    t0 = _check_batch(game, x0, t0, warm_start)
    warm = _GridSolution(warm_start.ts, warm_start.states, warm_start.costates)
    return jnp.asarray(x0, jnp.float64), t0, warm


# ---------------------------------------------------------------------------------------
# Value gradients and the envelope identity
# ---------------------------------------------------------------------------------------


class ValueGradients(eqx.Module):
    """Derivatives of each player's value, next to the equilibrium co-states (one state;
    leading batch axes from `value_gradients`).

    Fields (`P` players, `n` state entries):
    - `values (P,)`.
    - `x0 (P, n)`: `dV_i/dx0` (implicit differentiation through the equilibrium).
    - `t0 (P,)`: `dV_i/dt0`.
    - `game`: the game's pytree with, in every float field, `dV_i/dfield` with a leading
      axis `P` (non-float fields are `None`).
    - `costates0 (P, n)`: the equilibrium co-states `lambda_i(t0)` (SPEC.md's sign).
    - `costates0_x0 (P, n, n)`: their derivative `d lambda_i(t0) / d x0` (`[i, a, b]` is
      `d lambda_i[a] / d x0[b]`).
    - `hamiltonians0 (P,)`: `H_i` at `t0` on the equilibrium.
    - `gradient_ok ()`: as `DifferentiableEquilibrium.gradient_ok`.

    Where the players do not interact, each player's problem is an optimal control problem
    and the envelope identities `x0 == -costates0`, `t0 == hamiltonians0` hold. Where they
    interact they do not: player `i`'s open-loop value also moves through the other
    players' equilibrium controls, which `lambda_i` does not see (docs/GRADIENTS.md).
    """

    values: Float[Array, " P"]
    x0: Float[Array, "P n"]
    t0: Float[Array, " P"]
    game: PyTree
    costates0: Float[Array, "P n"]
    costates0_x0: Float[Array, "P n n"]
    hamiltonians0: Float[Array, " P"]
    gradient_ok: Bool[Array, ""]


def _value_gradients_one(game, x0, t0, warm_start, settings):
    diff_game, static_game = eqx.partition(game, eqx.is_inexact_array)

    def outputs(g, x, t):
        eq = differentiable_equilibrium(eqx.combine(g, static_game), x, t, warm_start, **settings)
        return (eq.values, eq.costates[0]), eq

    jac, eq = jax.jacfwd(outputs, argnums=(0, 1, 2), has_aux=True)(diff_game, x0, t0)
    (d_game, d_x0, d_t0), (_, dlam_x0, _) = jac
    lam0 = eq.costates[0]
    H0 = hamiltonians(game, eq.states[0], lam0, eq.controls[0])
    return ValueGradients(
        values=eq.values,
        x0=d_x0,
        t0=d_t0,
        game=d_game,
        costates0=lam0,
        costates0_x0=dlam_x0,
        hamiltonians0=H0,
        gradient_ok=eq.gradient_ok,
    )


@eqx.filter_jit
def _value_gradients_batched(game, x0, t0, warm_start, settings):
    return jax.vmap(lambda x, t, w: _value_gradients_one(game, x, t, w, settings))(
        x0, t0, warm_start
    )


def value_gradients(
    game: AbstractGame,
    x0: Float[Array, "N n"],
    t0: Float[Array, ""] | Float[Array, " N"],
    warm_start: PyTree,
    *,
    options: SolverOptions = SolverOptions(),
    tol: float = 1e-10,
    max_iterations: int = 10,
) -> ValueGradients:
    """Every player's value and its gradient in the initial state, the initial time and
    every float field of the game (forward mode, `jax.jacfwd`), with the
    equilibrium co-states and Hamiltonians at `t0` to compare against (envelope identity).

    **Arguments:** as `differentiable_equilibria` (a batch with leading axis `N`).

    **Returns:** a `ValueGradients` with a leading axis `N`.
    """
    x0, t0, warm = _batch_inputs(game, x0, t0, warm_start)
    settings = dict(options=options, tol=tol, max_iterations=max_iterations)
    return _value_gradients_batched(game, x0, t0, warm, settings)
