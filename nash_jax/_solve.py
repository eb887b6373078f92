"""`nash_jax.solve`: batched multi-start multiple shooting for open-loop Nash equilibria."""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from ._equilibria import Equilibria
from ._game import AbstractGame
from ._guesses import constant_control_guess
from ._integrate import segment_trajectory, unpack
from ._pmp import equilibrium_controls
from ._shooting import MultipleShooting, ShootingNewton, ShootingUnknowns, solve_shooting
from ._x64 import enable_x64


class SolverOptions(eqx.Module):
    """Numerical settings of `solve` (all static: changing one recompiles).

    - `num_segments`: shooting segments `M` on `[t0, T]`.
    - `steps_per_segment`: fixed RK4 steps per segment.
    - `max_iterations`: Newton iterations per guess.
    - `max_step`: largest change of any unknown in one Newton step (step-length control).
    - `tol`: a guess has converged when its max-abs shooting residual is below `tol`.
    """

    num_segments: int = eqx.field(static=True, default=30)
    steps_per_segment: int = eqx.field(static=True, default=20)
    max_iterations: int = eqx.field(static=True, default=40)
    max_step: float = eqx.field(static=True, default=20.0)
    tol: float = eqx.field(static=True, default=1e-6)


def _lane(game, options: SolverOptions, x0, t0, controls):
    """Solve one (state, guess) lane; returns unknowns, values, residual, iterations, ok."""
    shooting = MultipleShooting(game, options.num_segments, options.steps_per_segment)
    y0 = constant_control_guess(game, x0, t0, controls, options.num_segments)
    # The residual test inside Newton is `atol`; rtol is unused by ShootingNewton.
    solver = ShootingNewton(rtol=0.0, atol=options.tol, max_step=options.max_step)
    sol = solve_shooting(shooting, y0, x0, t0, solver, options.max_iterations)
    y = sol.value
    zs, costs, residual = _trajectory(shooting, y, x0, t0, save_steps=False)
    x_end = unpack(game, zs[-1, -1])[0]
    values = jnp.sum(costs, axis=0) + game.terminal_loss(x_end)
    ok = (sol.result == optx.RESULTS.successful) & (residual < options.tol)
    ok = ok & jnp.all(jnp.isfinite(values))
    return y, values, residual, sol.stats["num_steps"], ok


def _trajectory(shooting: MultipleShooting, y: ShootingUnknowns, x0, t0, save_steps):
    zs0 = shooting.node_states(y, x0)
    h = shooting.segment_duration(t0)
    zs, costs = jax.vmap(
        lambda z: segment_trajectory(
            shooting.game, z, h, shooting.steps_per_segment, save_steps
        )
    )(zs0)
    defects = zs[:-1, -1] - zs0[1:]
    terminal = shooting.terminal_residual(zs[-1, -1])
    residual = jnp.maximum(jnp.max(jnp.abs(defects)), jnp.max(jnp.abs(terminal)))
    residual = jnp.where(jnp.isfinite(residual), residual, jnp.inf)
    return zs, costs, residual


@eqx.filter_jit
def _solve_batch(game, options: SolverOptions, x0, t0, controls):
    """All states x all guesses in one program; keeps the best converged guess per state."""
    lanes = jax.vmap(  # over states
        jax.vmap(_lane, in_axes=(None, None, None, None, 0)),  # over guesses
        in_axes=(None, None, 0, 0, None),
    )
    y, values, residual, iterations, ok = lanes(game, options, x0, t0, controls)
    total = jnp.where(ok, jnp.sum(values, axis=-1), jnp.inf)
    converged = jnp.any(ok, axis=1)
    best = jnp.where(converged, jnp.argmin(total, axis=1), jnp.argmin(residual, axis=1))
    y_best = jax.tree.map(lambda a: jax.vmap(lambda ai, bi: ai[bi])(a, best), y)

    shooting = MultipleShooting(game, options.num_segments, options.steps_per_segment)

    def dense(yb, x0b, t0b):
        zs, _, res = _trajectory(shooting, yb, x0b, t0b, save_steps=True)
        # drop each segment's last point (it duplicates the next segment's first) but the
        # final one
        z = jnp.concatenate([zs[:, :-1].reshape(-1, zs.shape[-1]), zs[-1, -1:]])
        x, lam = unpack(game, z)
        u = jax.vmap(lambda xi, li: equilibrium_controls(game, xi, li))(x, lam)
        ts = jnp.linspace(t0b, game.horizon, z.shape[0])
        return ts, x, lam, u, res

    ts, states, costates, controls_out, res = jax.vmap(dense)(y_best, x0, t0)
    take = jax.vmap(lambda a, i: a[i])
    best_values = jnp.where(converged[:, None], take(values, best), jnp.nan)
    guess_values = jnp.where(ok[..., None], values, jnp.nan)
    return Equilibria(
        x0=x0,
        t0=t0,
        values=best_values,
        converged=converged,
        residual=res,
        guess=best,
        ts=ts,
        states=states,
        costates=costates,
        controls=controls_out,
        guess_values=guess_values,
        guess_converged=ok,
        guess_residual=residual,
        guess_iterations=iterations,
    )


def _check_inputs(game: AbstractGame, x0, t0, guesses):
    n = game.state_dim
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim == 1:
        x0 = x0[None]
    if x0.ndim != 2 or x0.shape[1] != n:
        raise ValueError(f"solve: `x0` must have shape ({n},) or (N, {n}), got {x0.shape}")
    if x0.shape[0] == 0:
        raise ValueError("solve: `x0` holds no state (N = 0)")
    if not np.all(np.isfinite(x0)):
        raise ValueError("solve: `x0` must be finite (no NaN or inf)")
    T = float(game.horizon)
    t0 = np.asarray(t0, dtype=float)
    if t0.ndim == 0:
        t0 = np.full(x0.shape[0], float(t0))
    if t0.shape != (x0.shape[0],):
        raise ValueError(
            f"solve: `t0` must be a scalar or have shape ({x0.shape[0]},), got {t0.shape}"
        )
    if not np.all(np.isfinite(t0)) or np.any(t0 < 0) or np.any(t0 >= T):
        raise ValueError(f"solve: `t0` must lie in [0, T) = [0, {T}), got {t0}")
    if guesses is None:
        guesses = game.guess_controls()
    guesses = np.asarray(guesses, dtype=float)
    if guesses.ndim != 2 or guesses.shape[1] != game.n_players or guesses.shape[0] == 0:
        raise ValueError(
            f"solve: `guesses` must have shape (G, {game.n_players}) with G >= 1, "
            f"got {guesses.shape}"
        )
    if not np.all(np.isfinite(guesses)):
        raise ValueError("solve: `guesses` must be finite")
    return x0, t0, guesses


def solve(
    game: AbstractGame,
    x0: Float[ArrayLike, "N n"] | Float[ArrayLike, " n"],
    t0: Float[ArrayLike, ""] | Float[ArrayLike, " N"] = 0.0,
    *,
    guesses: Float[ArrayLike, "G P"] | None = None,
    options: SolverOptions = SolverOptions(),
    batch_size: int | None = 512,
    progress: Callable[[int, int], None] | None = None,
) -> Equilibria:
    """Open-loop Nash equilibria of `game` from each initial state, by batched multi-start
    multiple shooting.

    Every (state, guess) pair is one lane of a single compiled program: diffrax integrates
    the Pontryagin BVP on each segment (RK4, fixed steps, forward-mode Jacobians), a
    step-limited Newton (`ShootingNewton`, run by `optimistix.root_find`) solves the
    condensed shooting system, and per state the converged guess with the lowest
    `sum_i V_i` is kept. Enables float64 (`jax_enable_x64`).

    **Arguments:**
    - `game`: the game, e.g. `nash_jax.intersection()`.
    - `x0`: initial states `(N, n)` or one state `(n,)`.
    - `t0`: initial time(s) in `[0, T)`, a scalar or `(N,)`; the game is played on `[t0, T]`.
    - `guesses`: constant controls `(G, P)` to start Newton from; default
      `game.guess_controls()`.
    - `options`: `SolverOptions` (segments, RK4 steps, iterations, step limit, tolerance).
    - `batch_size`: states per compiled call (the last batch is padded, so every batch
      reuses one program); `None` for all at once.
    - `progress`: optional callback `progress(done, total)` after each batch.

    **Returns:** an `Equilibria` with a leading axis of `N` (also for one state).

    **Raises:** `ValueError` for a wrong shape, a non-finite entry, or `t0` outside `[0, T)`.
    """
    enable_x64()
    x0, t0, guesses = _check_inputs(game, x0, t0, guesses)
    game = jax.tree.map(lambda a: jnp.asarray(a, dtype=jnp.float64) if eqx.is_inexact_array(a) else a, game)
    guesses = jnp.asarray(guesses)
    N = x0.shape[0]
    size = N if batch_size is None else min(batch_size, N)
    parts = []
    for start in range(0, N, size):
        xb, tb = x0[start : start + size], t0[start : start + size]
        pad = size - xb.shape[0]
        if pad:
            xb = np.concatenate([xb, np.repeat(xb[-1:], pad, axis=0)])
            tb = np.concatenate([tb, np.repeat(tb[-1:], pad)])
        out = _solve_batch(game, options, jnp.asarray(xb), jnp.asarray(tb), guesses)
        out = jax.tree.map(lambda a: np.asarray(a)[: size - pad], out)
        parts.append(out)
        if progress is not None:
            progress(min(start + size, N), N)
    if len(parts) == 1:
        return jax.tree.map(jnp.asarray, parts[0])
    return jax.tree.map(lambda *a: jnp.asarray(np.concatenate(a)), *parts)
