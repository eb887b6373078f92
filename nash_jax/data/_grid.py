"""Equilibrium trajectories sampled on a time grid (SPEC.md: Data and evaluation).

`nash_jax.solve` returns every RK4 step of each equilibrium on a uniform grid over
`[t0, T]` (301 points by default, spacing 0.01 s for `t0 = 0`), which contains the paper's
sample times `T0 = {0, 0.1, ..., 3.0}` exactly. The samples are taken at those grid points
(no interpolation); the cost-to-go along the trajectory comes from the same RK4 quadrature
of the running losses that `solve` uses for `values`, so at `t0` it equals `eq.values`.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._equilibria import Equilibria
from .._game import AbstractCollisionGame, AbstractGame
from .._pmp import equilibrium_controls, pmp_vector_field
from .._solver._integrate import pack, unpack
from .._x64 import enable_x64, float64_game

GRID_ATOL = 1e-9
"""A requested time counts as a grid point when it is within this many seconds of one."""


def default_times(game: AbstractGame, step: float = 0.1) -> np.ndarray:
    """The paper's sample times `T0 = {0, step, 2 step, ..., T}` (`k * step` computed as
    `k / (1 / step)` where that is an integer, so `0.3` is the float nearest 0.3).

    **Arguments:**
    - `game`: the game (its horizon `T`).
    - `step`: the spacing, `> 0`, with `T / step` an integer (to 1e-9).

    **Returns:** a float64 array `(T / step + 1,)`.

    **Raises:** `ValueError` if `T / step` is not an integer.
    """
    T = float(game.horizon)
    if not step > 0:
        raise ValueError(f"default_times: `step` must be > 0, got {step!r}")
    count = T / step
    if abs(count - round(count)) > 1e-9:
        raise ValueError(f"default_times: T / step = {T} / {step} is not an integer")
    count = int(round(count))
    inv = 1.0 / step
    if abs(inv - round(inv)) < 1e-9:
        return np.arange(count + 1) / round(inv)
    return np.arange(count + 1) * step


@eqx.filter_jit
def _step_costs(game, z, dt):
    """The running losses integrated over every RK4 step of each trajectory: the same
    four-stage quadrature `solve` uses (losses as quadrature states), from each stored
    grid point. `z (N, K, n + P n)`, `dt (N,)` -> `(N, K - 1, P)`."""

    def field(zk):
        x, lam = unpack(game, zk)
        dx, dlam = pmp_vector_field(game, x, lam)
        loss = game.running_loss(x, equilibrium_controls(game, x, lam))
        return pack(dx, dlam), loss

    def step(zk, h):
        k1, l1 = field(zk)
        k2, l2 = field(zk + 0.5 * h * k1)
        k3, l3 = field(zk + 0.5 * h * k2)
        _, l4 = field(zk + h * k3)
        return h * (l1 + 2 * l2 + 2 * l3 + l4) / 6

    def lane(zs, h):
        return jax.vmap(lambda zk: step(zk, h))(zs[:-1])

    return jax.vmap(lane)(z, dt)


@eqx.filter_jit
def _terminal(game, x):
    return jax.vmap(game.terminal_loss)(x)


def cost_to_go(eq: Equilibria, game: AbstractGame) -> np.ndarray:
    """Each player's cost-to-go `V_i(t_k) = int_{t_k}^T l_i dt + g_i(x(T))` at every grid
    point of every returned trajectory.

    The integral over each RK4 step is the step's own four-stage quadrature of the running
    losses (as `solve` integrates them for `values`), summed from `T` backwards, so
    `cost_to_go(eq, game)[:, 0]` equals `eq.values` to roundoff (for converged states) and
    `cost_to_go(...)[:, -1]` is the terminal loss. Not-converged states are computed too
    (from the trajectory kept for diagnosis); `equilibria_on_grid` masks them.

    **Arguments:**
    - `eq`: the `Equilibria` returned by `nash_jax.solve` for `game`.
    - `game`: the game solved.

    **Returns:** a float64 array `(N, K, P)`.
    """
    enable_x64()
    game = float64_game(game)
    ts = np.asarray(eq.ts, dtype=float)
    N, K = ts.shape
    states = np.asarray(eq.states, dtype=float)
    costates = np.asarray(eq.costates, dtype=float)
    z = np.concatenate([states, costates.reshape(N, K, -1)], axis=-1)
    T = float(game.horizon)
    dt = (T - np.asarray(eq.t0, dtype=float)) / (K - 1)
    steps = np.asarray(_step_costs(game, jnp.asarray(z), jnp.asarray(dt)))
    terminal = np.asarray(_terminal(game, jnp.asarray(states[:, -1])))
    # suffix sums: V(t_k) = g + sum_{j >= k} c_j
    tail = np.cumsum(steps[:, ::-1], axis=1)[:, ::-1]
    out = np.empty((N, K, game.n_players))
    out[:, :-1] = tail + terminal[:, None]
    out[:, -1] = terminal
    return out


@dataclasses.dataclass(frozen=True)
class GridSamples:
    """Equilibria sampled at the grid times `times` (`N` states, `S` times, `P` players,
    `n` state entries). Entry `[i, s]` is the sample `(x*(t_s), t_s, V*(t_s), lambda*(t_s),
    u*(t_s))` of state `i`; it exists where `valid[i, s]` (`t_s >= eq.t0[i]`) and is NaN
    elsewhere.

    - `times (S,)`: the requested times.
    - `valid (N, S)`: whether `times[s]` lies in state `i`'s horizon `[t0_i, T]`.
    - `index (N, S)`: the grid index `k` with `eq.ts[i, k] == times[s]` (to 1e-9 s);
      -1 where not valid.
    - `states (N, S, n)`, `values (N, S, P)` (cost-to-go), `costates (N, S, P, n)`,
      `controls (N, S, P)`.
    - `converged (N,)`: `eq.converged`; `values` are NaN for states that did not converge
      (as in `Equilibria`); their trajectories are kept for diagnosis.
    """

    times: np.ndarray
    valid: np.ndarray
    index: np.ndarray
    states: np.ndarray
    values: np.ndarray
    costates: np.ndarray
    controls: np.ndarray
    converged: np.ndarray


def grid_indices(eq: Equilibria, game: AbstractGame, times) -> tuple[np.ndarray, np.ndarray]:
    """`(index (N, S), valid (N, S))`: the grid point of each requested time per state.

    **Raises:** `ValueError` if a time lies outside `[0, T]` or, inside a state's horizon,
    is not a grid point (more than `GRID_ATOL` from every `eq.ts[i, k]`).
    """
    times = np.atleast_1d(np.asarray(times, dtype=float))
    if times.ndim != 1 or times.size == 0:
        raise ValueError(f"equilibria_on_grid: `times` must be a non-empty vector, got {times.shape}")
    T = float(game.horizon)
    if not np.all(np.isfinite(times)) or np.any(times < -GRID_ATOL) or np.any(times > T + GRID_ATOL):
        raise ValueError(f"equilibria_on_grid: `times` must lie in [0, T] = [0, {T}], got {times}")
    ts = np.asarray(eq.ts, dtype=float)
    t0 = np.asarray(eq.t0, dtype=float)
    N, K = ts.shape
    dt = (T - t0) / (K - 1)
    valid = times[None, :] >= t0[:, None] - GRID_ATOL
    raw = (times[None, :] - t0[:, None]) / dt[:, None]
    index = np.where(valid, np.clip(np.rint(raw), 0, K - 1), -1).astype(np.int64)
    rows = np.broadcast_to(np.arange(N)[:, None], index.shape)
    got = ts[rows, np.maximum(index, 0)]
    off = valid & (np.abs(got - times[None, :]) > GRID_ATOL)
    if np.any(off):
        i, s = np.argwhere(off)[0]
        raise ValueError(
            f"equilibria_on_grid: time {times[s]!r} is not a grid point of state {i} "
            f"(grid over [{t0[i]}, {T}] with {K} points, spacing {dt[i]!r}; nearest "
            f"{got[i, s]!r}); {int(off.sum())} (state, time) pair(s) are off the grid"
        )
    return index, valid


def equilibria_on_grid(eq: Equilibria, game: AbstractGame, times) -> GridSamples:
    """Per state and per grid time `t >= t0`, the samples `(x*(t), t, V*(t), lambda*(t),
    u*(t))` of the returned equilibria (SPEC.md: "its trajectory ... on T0 gives samples
    at (x*(t), t)").

    The samples are the solver's own grid points (no interpolation): each time must be
    one of `eq.ts[i]` (to `GRID_ATOL`). `V*(t)` is `cost_to_go`.

    **Arguments:**
    - `eq`: the `Equilibria` returned by `nash_jax.solve` for `game`.
    - `game`: the game solved.
    - `times`: sample times `(S,)` in `[0, T]`, e.g. `default_times(game)`; times before a
      state's `t0` give `valid=False` and NaN samples.

    **Returns:** a `GridSamples` of numpy arrays.

    **Raises:** `ValueError` for a time outside `[0, T]` or off a state's grid.
    """
    return _samples(eq, game, times, None)


def _samples(eq, game, times, V):
    """`equilibria_on_grid` with the dense cost-to-go `V (N, K, P)` given (or `None`)."""
    index, valid = grid_indices(eq, game, times)
    times = np.atleast_1d(np.asarray(times, dtype=float))
    converged = np.asarray(eq.converged, dtype=bool)
    V = np.array(cost_to_go(eq, game) if V is None else V)
    V[~converged] = np.nan
    N = index.shape[0]
    rows = np.broadcast_to(np.arange(N)[:, None], index.shape)
    k = np.maximum(index, 0)

    def take(a):
        out = np.array(np.asarray(a, dtype=float)[rows, k])
        out[~valid] = np.nan
        return out

    return GridSamples(
        times=times,
        valid=valid,
        index=index,
        states=take(eq.states),
        values=take(V),
        costates=take(eq.costates),
        controls=take(eq.controls),
        converged=converged,
    )


def collisions(game: AbstractGame, states) -> np.ndarray:
    """Whether each trajectory collides: `game.in_collision(x)` at some grid instant. For
    the intersection game (SPEC.md): at some instant at least two players' positions lie
    in `game.collision_zone()` (closed box `[lo, hi]`); for two players, both `d_1` and
    `d_2` in the zone at the same instant.

    **Arguments:**
    - `game`: an `AbstractCollisionGame` (e.g. `nash_jax.intersection()`).
    - `states`: trajectories `(N, K, n)` (or one `(K, n)`), e.g. `Equilibria.states`.

    **Returns:** a bool array `(N,)` (or a bool for one trajectory).

    **Raises:** `ValueError` if the game is not an `AbstractCollisionGame`.
    """
    if not isinstance(game, AbstractCollisionGame):
        raise ValueError(
            f"collisions: {type(game).__name__} is not an AbstractCollisionGame (no `in_collision`)"
        )
    states = np.asarray(states, dtype=float)
    single = states.ndim == 2
    if single:
        states = states[None]
    N, K, n = states.shape
    if N * K == 0:
        out = np.zeros(N, dtype=bool)
    else:
        enable_x64()
        rows = states.reshape(N * K, n)
        size = 1 << max(10, (N * K - 1).bit_length())  # padded: one program per power of 2
        padded = np.concatenate([rows, np.repeat(rows[:1], size - N * K, axis=0)])
        flat = np.asarray(_in_collision(float64_game(game), jnp.asarray(padded)))[: N * K]
        out = np.any(flat.reshape(N, K), axis=-1)
    return bool(out[0]) if single else out


@eqx.filter_jit
def _in_collision(game, xs):
    return jax.vmap(game.in_collision)(xs)
