"""Receding-horizon Nash control: the solver in the loop.

Every control period each state's game is solved again from its current state and time
(`solve(game, x_k, t_k, warm_start=...)`, on the shrinking horizon `[t_k, T]`), every
player applies its equilibrium control at `t_k` for one period (zero-order hold), and the
true dynamics carry the state to the next period. The previous period's equilibrium is the
warm start (shifted in time by `solve`'s interpolation at the new segment starts), so each
re-solve follows the equilibrium the players are on; `solve` falls back to its cold search
for a state whose warm start does not converge.
"""

import dataclasses
import time
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._game import AbstractCollisionGame, AbstractGame, check_game
from ._solver._integrate import RK4, integrate_fixed
from ._solver._solve import SolverOptions, interpolate_rows, solve
from ._x64 import enable_x64, float64_game


class MPCResult(eqx.Module):
    """Receding-horizon closed loops of `N` initial states over `K` instants.

    - `times (K,)`: `t0, t0 + dt, ..., T`.
    - `states (N, K, n)`: the true state at each instant.
    - `controls (N, K - 1, m)`: the control held over each period.
    - `values (N, P)`: each player's realised cost over `[t0, T]` (running loss along the
      closed loop, integrated with the plant's RK4 steps, plus the terminal loss).
    - `converged (N, K - 1)`: whether that period's re-solve converged. Where it did not,
      the players hold the control of the last converged plan at that time (or, where no
      period has converged yet, of the re-solve's lowest-residual start).
    - `followed (N, K - 1)`: the re-solve's equilibrium is the one followed from the
      previous period's (its warm start converged), not a cold start's.
    - `iterations (N, K - 1)`: Newton iterations of each re-solve, over all its starts.
    - `collided (N,)`: `game.in_collision` at some instant (always `False` for a game that
      is not an `AbstractCollisionGame`).
    - `collision_percent`: `100 * mean(collided)`.
    """

    times: Float[Array, " K"]
    states: Float[Array, "N K n"]
    controls: Float[Array, "N K1 m"]
    values: Float[Array, "N P"]
    converged: Bool[Array, "N K1"]
    followed: Bool[Array, "N K1"]
    iterations: Int[Array, "N K1"]
    collided: Bool[Array, " N"]
    collision_percent: Float[Array, ""]

    def summary(self) -> dict:
        """The loop's counts as plain numbers (for JSON): collision %, re-solves, those
        converged and followed, states with an unconverged re-solve, Newton iterations per
        re-solve."""
        converged = np.asarray(self.converged)
        return {
            "collision_percent": float(self.collision_percent),
            "re_solves": int(converged.size),
            "re_solves_converged": int(converged.sum()),
            "re_solves_followed": int(np.asarray(self.followed).sum()),
            "states_with_an_unconverged_re_solve": int(np.sum(~converged.all(axis=1))),
            "newton_iterations_per_re_solve": float(np.asarray(self.iterations).mean()),
        }


def progress_log(log: Callable[[str], None], every: int = 20) -> Callable[[int, int], None]:
    """A `progress` callback for `mpc_closed_loop` that logs periods done, rate and ETA
    every `every` periods (and after the last) through `log`."""
    start = time.perf_counter()

    def progress(done: int, total: int) -> None:
        if done % every == 0 or done == total:
            rate = done / (time.perf_counter() - start)
            log(f"solver in the loop: period {done}/{total} ({rate:.2f} periods/s, ETA {(total - done) / rate:.0f} s)")

    return progress


@eqx.filter_jit
def _plant(game, x, u, dt, steps: int):
    """Each state carried over one period under its held control by `steps` RK4 steps,
    with the players' running losses integrated alongside: `(x_next, cost)`."""

    def field(t, z, u):
        x = z[: game.state_dim]
        return jnp.concatenate([game.dynamics(x, u), game.running_loss(x, u)])

    def one(x, u):
        z0 = jnp.concatenate([x, jnp.zeros(game.n_players, x.dtype)])
        z = integrate_fixed(diffrax.ODETerm(field), RK4(), z0, jnp.zeros_like(dt), dt, steps, u)
        return z[: game.state_dim], z[game.state_dim :]

    return jax.vmap(one)(x, u)


@eqx.filter_jit
def _terminal(game, x):
    return jax.vmap(game.terminal_loss)(x)


@eqx.filter_jit
def _collided(game, states):
    return jnp.any(jax.vmap(jax.vmap(game.in_collision))(states), axis=1)


def _control_at(plan, t: float) -> np.ndarray:
    """Each state's planned control at time `t` (linear interpolation on its own grid)."""
    ts = np.asarray(plan.ts)
    return interpolate_rows(ts, np.asarray(plan.controls), np.full((ts.shape[0], 1), t))[:, 0]


@dataclasses.dataclass
class _Plan:
    """The last converged equilibrium of each state (NaN rows where none has converged
    yet: `solve` then gives that state no warm start), the next period's warm start."""

    ts: np.ndarray
    states: np.ndarray
    costates: np.ndarray
    controls: np.ndarray

    @classmethod
    def empty(cls, eq) -> "_Plan":
        return cls(*(np.full(np.shape(getattr(eq, f)), np.nan) for f in _PLAN_FIELDS))

    def update(self, eq, rows):
        for name in _PLAN_FIELDS:
            getattr(self, name)[rows] = np.asarray(getattr(eq, name))[rows]


_PLAN_FIELDS = ("ts", "states", "costates", "controls")


def mpc_closed_loop(
    game: AbstractGame,
    x0: Float[Array, "N n"],
    dt: float,
    *,
    t0: float = 0.0,
    options: SolverOptions = SolverOptions(),
    plant_steps: int = 10,
    batch_size: int | None = 512,
    progress: Callable[[int, int], None] | None = None,
) -> MPCResult:
    """Receding-horizon Nash control of every initial state (module docstring): the game
    solved again from the current state and time every period `dt`, batched over the
    states, the first control of each equilibrium held for one period. Enables float64.

    **Arguments:**
    - `game`: any game (`nash_jax.games`); collisions are counted for an
      `AbstractCollisionGame`.
    - `x0`: initial states `(N, n)`.
    - `dt`: the control period (s), `> 0`, dividing `T - t0` (to 1e-6).
    - `t0`: start time in `[0, T)`.
    - `options`, `batch_size`: `solve`'s, for every re-solve.
    - `plant_steps`: RK4 steps of the true dynamics per period (`>= 1`).
    - `progress`: optional callback `progress(periods_done, periods)` after each period.

    **Returns:** an `MPCResult`.

    **Raises:** `ValueError` for a bad `x0`, `dt`, `t0` or `plant_steps` (and whatever
    `solve` raises for the game).
    """
    enable_x64()
    check_game(game, "mpc_closed_loop")
    game = float64_game(game)
    T = float(np.asarray(game.horizon))
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 2 or x0.shape[1] != game.state_dim or x0.shape[0] < 1 or not np.all(np.isfinite(x0)):
        raise ValueError(
            f"mpc_closed_loop: `x0` must be finite with shape (N, {game.state_dim}), N >= 1, got {x0.shape}"
        )
    if not 0.0 <= t0 < T:
        raise ValueError(f"mpc_closed_loop: `t0` must lie in [0, T) = [0, {T:g}), got {t0!r}")
    periods = (T - t0) / dt if dt > 0 else np.nan
    if not (dt > 0 and abs(periods - round(periods)) < 1e-6):
        raise ValueError(f"mpc_closed_loop: `dt` must be > 0 and divide T - t0 = {T - t0:g}, got {dt!r}")
    if isinstance(plant_steps, bool) or not isinstance(plant_steps, int) or plant_steps < 1:
        raise ValueError(f"mpc_closed_loop: `plant_steps` must be an integer >= 1, got {plant_steps!r}")
    periods = int(round(periods))
    N, P = x0.shape[0], game.n_players
    times = t0 + dt * np.arange(periods + 1)
    times[-1] = T
    states = np.zeros((N, periods + 1, game.state_dim))
    states[:, 0] = x0
    controls = np.zeros((N, periods, game.control_dim))
    converged = np.zeros((N, periods), bool)
    followed = np.zeros((N, periods), bool)
    iterations = np.zeros((N, periods), np.int64)
    cost = np.zeros((N, P))
    warm_column = sum(len(t) for t in game.guess_controls())  # `solve`'s warm-start column
    plan, solved = None, np.zeros(N, bool)
    for k in range(periods):
        x, t = states[:, k], float(times[k])
        eq = solve(game, x, t, warm_start=plan, options=options, batch_size=batch_size)
        ok = np.asarray(eq.converged)
        converged[:, k], iterations[:, k] = ok, np.asarray(eq.guess_iterations).sum(axis=1)
        if plan is not None:
            followed[:, k] = ok & (np.asarray(eq.guess) == warm_column)
        u = np.asarray(eq.controls)[:, 0]
        if plan is None:
            plan = _Plan.empty(eq)
        else:  # an unconverged re-solve: the last converged plan's control, where one exists
            hold = ~ok & solved
            u = np.where(hold[:, None], _control_at(plan, t), u)
        plan.update(eq, np.flatnonzero(ok))
        solved |= ok
        controls[:, k] = u
        x_next, c = _plant(game, jnp.asarray(x), jnp.asarray(u), jnp.asarray(times[k + 1] - t), plant_steps)
        states[:, k + 1], cost = np.asarray(x_next), cost + np.asarray(c)
        if progress is not None:
            progress(k + 1, periods)
    values = cost + np.asarray(_terminal(game, jnp.asarray(states[:, -1])))
    if isinstance(game, AbstractCollisionGame):
        collided = np.asarray(_collided(game, jnp.asarray(states)))
    else:
        collided = np.zeros(N, bool)
    return MPCResult(
        times=jnp.asarray(times),
        states=jnp.asarray(states),
        controls=jnp.asarray(controls),
        values=jnp.asarray(values),
        converged=jnp.asarray(converged),
        followed=jnp.asarray(followed),
        iterations=jnp.asarray(iterations),
        collided=jnp.asarray(collided),
        collision_percent=jnp.asarray(100.0 * np.mean(collided)),
    )
