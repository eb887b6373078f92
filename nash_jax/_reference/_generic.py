"""A reference solver of the open-loop Nash BVP of any `AbstractGame`, by scipy's
`solve_bvp` (collocation with an adaptive mesh), independent of the shooting solver.

It shares with `nash_jax.solve` only the game and its Pontryagin conditions
(`nash_jax._pmp`: the Hamiltonians, the control law, the co-state dynamics and terminal
co-states, all derived by autodiff); the discretisation (4th-order Lobatto collocation on
a mesh `solve_bvp` refines until its residual is below `tol`), the Newton iteration and
the quadrature of the values are scipy's and this module's. So an agreement of the two is
evidence for the shooting, the RK4 grid and the search, not for the autodiff-derived
conditions themselves: those are checked against hand-derived ones elsewhere (the
intersection game's `nash_jax._reference._intersection`, the closed form of the linear-quadratic
game in `nash_jax.games._linear_quadratic`).

Conventions as `nash_jax._pmp` (the paper's): the BVP unknown is
`z = (x, lambda_1, ..., lambda_P)` of `n + P n` entries, `z' = (f(x, u*), -grad_x H_i)`
with the control law `u*(x, lambda)` substituted, `x(t0) = x0` and
`lambda_i(T) = -grad_x g_i(x(T))`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float
from scipy.integrate import solve_bvp

from .._game import AbstractGame, check_game, check_start
from .._pmp import equilibrium_controls, pmp_vector_field, terminal_costates
from .._solver._guesses import constant_control_guess
from .._solver._integrate import RK4, integrate_fixed, pack, unpack
from .._x64 import enable_x64, float64_game
from ._pool import map_jobs

__all__ = [
    "BVPBatchResult",
    "BVPGuessResult",
    "BVPStateResult",
    "collocation_residual",
    "initial_mesh",
    "solve_bvp_game",
    "solve_bvp_games",
    "values_along",
]

_MIN_BUCKET = 32


def _bucket(size: int) -> int:
    """The padded column count for `size` columns: the next power of two (at least
    `_MIN_BUCKET`), so that `solve_bvp`'s changing mesh sizes reuse a few compiled
    programs instead of compiling one per size."""
    return max(_MIN_BUCKET, 1 << max(size - 1, 0).bit_length())


def _padded(fn: Callable, y: np.ndarray, *args) -> np.ndarray:
    """`fn(*args, columns)` on `y (d, K)` padded with copies of its last column to a
    bucketed width, the padding's columns dropped again (last axis)."""
    y = np.asarray(y, dtype=float)
    K = y.shape[1]
    wide = np.pad(y, ((0, 0), (0, _bucket(K) - K)), mode="edge")
    return np.asarray(fn(*args, jnp.asarray(wide)))[..., :K]


def _field_at(game: AbstractGame, z: Float[Array, " bvp"]) -> Float[Array, " bvp"]:
    x, lam = unpack(game, z)
    dx, dlam = pmp_vector_field(game, x, lam)
    return pack(dx, dlam)


@eqx.filter_jit
def _field_columns(game: AbstractGame, y: Float[Array, "bvp K"]) -> Float[Array, "bvp K"]:
    """The BVP vector field on every column of `y`."""
    return jax.vmap(lambda z: _field_at(game, z), in_axes=1, out_axes=1)(y)


@eqx.filter_jit
def _field_jacobian_columns(
    game: AbstractGame, y: Float[Array, "bvp K"]
) -> Float[Array, "bvp bvp K"]:
    """`d F_a / d z_b` on every column of `y` (forward mode)."""
    return jax.vmap(jax.jacfwd(lambda z: _field_at(game, z)), in_axes=1, out_axes=2)(y)


@eqx.filter_jit
def _running_loss_columns(game: AbstractGame, y: Float[Array, "bvp K"]) -> Float[Array, "P K"]:
    """Every player's running loss at the equilibrium controls on every column of `y`."""

    def loss(z):
        x, lam = unpack(game, z)
        return game.running_loss(x, equilibrium_controls(game, x, lam))

    return jax.vmap(loss, in_axes=1, out_axes=1)(y)


@eqx.filter_jit
def _terminal_condition(game: AbstractGame, z_end: Float[Array, " bvp"]):
    """`lambda(T) + grad g(x(T))` (flat, `(P n,)`) and its Jacobian in `z(T)`."""

    def condition(z):
        x, lam = unpack(game, z)
        return (lam - terminal_costates(game, x)).reshape(-1)

    return condition(z_end), jax.jacfwd(condition)(z_end)


@eqx.filter_jit
def _initial_mesh(game: AbstractGame, x0, t0, controls, n_nodes: int):
    """`z` at `n_nodes` uniform times of `[t0, T]` under constant `controls`."""
    steps = 4
    y = constant_control_guess(game, x0, t0, controls, n_nodes - 1, steps)
    u = jnp.clip(controls, game.control_lower, game.control_upper)
    term = diffrax.ODETerm(lambda t, x, args: game.dynamics(x, u))
    x_end = integrate_fixed(term, RK4(), x0, t0, game.horizon, (n_nodes - 1) * steps)
    z_end = pack(x_end, terminal_costates(game, x_end))
    first = pack(x0, y.costates0.reshape(game.n_players, game.state_dim))
    return jnp.concatenate([first[None], y.nodes, z_end[None]]).T


def initial_mesh(
    game: AbstractGame,
    x0: Float[Array, " state"],
    t0: float,
    controls: Float[Array, " controls"],
    n_nodes: int = 41,
) -> tuple[np.ndarray, np.ndarray]:
    """An initial mesh for `solve_bvp` from constant controls.

    States: the dynamics under the (clipped) constant `controls` (RK4, 4 steps per mesh
    interval); co-states as `nash_jax.constant_control_guess` (the terminal co-state
    corrected so that the constant controls satisfy the control law), at the last node the
    terminal co-state itself.

    **Arguments:**
    - `game`: the game; `x0`: initial state `(n,)`; `t0`: initial time.
    - `controls`: constant controls `(m,)`.
    - `n_nodes`: nodes of the uniform mesh on `[t0, T]` (>= 3).

    **Returns:** `(t, y)` of shapes `(n_nodes,)` and `(n + P n, n_nodes)`.
    """
    T = float(np.asarray(game.horizon))
    t = np.linspace(float(t0), T, n_nodes)
    y = _initial_mesh(
        game, jnp.asarray(x0, dtype=jnp.float64), jnp.asarray(t0, dtype=jnp.float64),
        jnp.asarray(controls, dtype=jnp.float64), int(n_nodes),
    )  # fmt: skip
    return t, np.asarray(y)


_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(5)


def _gl_points(edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """5-point Gauss-Legendre nodes and weights on every interval of `edges`."""
    a, b = edges[:-1], edges[1:]
    half, mid = 0.5 * (b - a), 0.5 * (a + b)
    t = (mid[:, None] + half[:, None] * _GL_NODES[None, :]).ravel()
    w = (half[:, None] * _GL_WEIGHTS[None, :]).ravel()
    return t, w


def values_along(game: AbstractGame, sol: Any, n_grid: int = 2001) -> np.ndarray:
    """Every player's value `V_i = int_{t0}^T l_i(x, u*(x, lambda)) dt + g_i(x(T))` along
    a `solve_bvp` solution.

    The interpolant `sol.sol` is a cubic on each mesh interval, so the integrand is smooth
    between mesh nodes: `[t0, T]` is cut at the nodes and at `n_grid` uniform points, and
    5-point Gauss-Legendre is applied on every piece (exact for the degree-6 polynomial a
    quadratic loss of a cubic is; for other losses the error is far below `solve_bvp`'s own).

    **Returns:** `(P,)` values.
    """
    mesh = np.asarray(sol.x, dtype=float)
    edges = np.union1d(mesh, np.linspace(mesh[0], mesh[-1], n_grid))
    tq, wq = _gl_points(edges)
    running = _padded(_running_loss_columns, sol.sol(tq), game) @ wq
    x_end = sol.sol(np.array([mesh[-1]]))[: game.state_dim, 0]
    return running + np.asarray(game.terminal_loss(jnp.asarray(x_end)))


def collocation_residual(game: AbstractGame, sol: Any) -> float:
    """An independent check of a `solve_bvp` solution: on every mesh interval
    `sqrt(mean ||(y' - F(y)) / (1 + |F(y)|)||^2)` by 5-point Gauss-Legendre (`solve_bvp`
    estimates it at Lobatto points), the largest over the intervals."""
    mesh = np.asarray(sol.x, dtype=float)
    tq, wq = _gl_points(mesh)
    f = _padded(_field_columns, sol.sol(tq), game)
    r = (sol.sol(tq, 1) - f) / (1.0 + np.abs(f))
    sq = (np.sum(r**2, axis=0) * wq).reshape(-1, _GL_NODES.size).sum(axis=1)
    return float(np.sqrt(np.max(sq / np.diff(mesh))))


@dataclass
class BVPGuessResult:
    """Outcome of `solve_bvp` from one constant-control guess.

    Fields:
    - `controls (m,)`: the guess.
    - `status`, `message`: `solve_bvp`'s (0: success).
    - `converged`: `status == 0`, a finite solution, boundary residual within `tol`, and
      the re-computed `collocation_residual` within `residual_factor * tol`.
    - `values (P,)`: each player's `V_i` where converged, else NaN; `total`: their sum.
    - `residual`: `collocation_residual` (NaN for a non-finite solution).
    - `n_nodes`: the final mesh size; `seconds`: wall time.
    - `sol`: the `solve_bvp` result (`None` when not kept).
    """

    controls: np.ndarray
    status: int
    message: str
    converged: bool
    values: np.ndarray
    total: float
    residual: float
    n_nodes: int
    seconds: float
    sol: Any = field(default=None, repr=False)


@dataclass
class BVPStateResult:
    """Every guess's outcome for one initial state, and the converged one with the lowest
    `V_1 + ... + V_P` (`best_index`, `None` when none converged)."""

    x0: np.ndarray
    t0: float
    guesses: list[BVPGuessResult]
    best_index: int | None
    seconds: float

    @property
    def best(self) -> BVPGuessResult | None:
        return None if self.best_index is None else self.guesses[self.best_index]

    @property
    def converged(self) -> bool:
        return self.best_index is not None

    @property
    def values(self) -> np.ndarray:
        """The selected equilibrium's values `(P,)`; NaN where none converged."""
        if self.best is None:
            return np.full(self.guesses[0].values.shape, np.nan)
        return self.best.values.copy()

    @property
    def total(self) -> float:
        return float(np.sum(self.values))

    def trajectory(self, t: np.ndarray) -> np.ndarray:
        """The selected solution's `z = (x, lambda_1, ..., lambda_P)` at the times `t`,
        `(n + P n, len(t))`.

        **Raises:** `ValueError` when none converged or the solutions were not kept.
        """
        b = self.best
        if b is None or b.sol is None:
            raise ValueError("no converged solution (or solutions were not kept)")
        return b.sol.sol(np.asarray(t, dtype=float))


def _solve_one(
    game, x0, t0, controls, tol, max_nodes, n_nodes, residual_factor, keep_sol
) -> BVPGuessResult:
    n = game.state_dim
    t_init, y_init = initial_mesh(game, x0, t0, controls, n_nodes)
    x0_j = np.asarray(x0, dtype=float)

    def fun(t, y):
        return _padded(_field_columns, y, game)

    def fun_jac(t, y):
        return _padded(_field_jacobian_columns, y, game)

    def bc(ya, yb):
        terminal, _ = _terminal_condition(game, jnp.asarray(yb))
        return np.concatenate([ya[:n] - x0_j, np.asarray(terminal)])

    def bc_jac(ya, yb):
        d = ya.shape[0]
        _, jac = _terminal_condition(game, jnp.asarray(yb))
        dya = np.zeros((d, d))
        dya[:n, :n] = np.eye(n)
        dyb = np.zeros((d, d))
        dyb[n:] = np.asarray(jac)
        return dya, dyb

    start = time.perf_counter()
    with np.errstate(over="ignore", invalid="ignore"):
        sol = solve_bvp(
            fun, bc, t_init, y_init, fun_jac=fun_jac, bc_jac=bc_jac, tol=tol,
            max_nodes=max_nodes,
        )  # fmt: skip
    finite = bool(np.all(np.isfinite(sol.y)))
    residual = collocation_residual(game, sol) if finite else float("nan")
    bc_ok = finite and float(np.max(np.abs(bc(sol.y[:, 0], sol.y[:, -1])))) <= tol
    converged = bool(sol.status == 0 and finite and bc_ok and residual <= residual_factor * tol)
    P = game.n_players
    v = values_along(game, sol) if converged else np.full(P, np.nan)
    converged = converged and bool(np.all(np.isfinite(v)))
    if not converged:
        v = np.full(P, np.nan)
    return BVPGuessResult(
        controls=np.asarray(controls, dtype=float), status=int(sol.status),
        message=str(sol.message), converged=converged, values=v, total=float(v.sum()),
        residual=residual, n_nodes=int(sol.x.size), seconds=time.perf_counter() - start,
        sol=sol if keep_sol else None,
    )  # fmt: skip


def _guess_rows(game: AbstractGame, guesses) -> np.ndarray:
    if guesses is None:
        guesses = np.concatenate([np.asarray(t, dtype=float) for t in game.guess_controls()])
    rows = np.atleast_2d(np.asarray(guesses, dtype=float))
    if rows.ndim != 2 or rows.shape[1] != game.control_dim or not np.all(np.isfinite(rows)):
        raise ValueError(
            f"solve_bvp_game: `guesses` must be finite constant controls of shape (G, "
            f"{game.control_dim}), got shape {rows.shape}"
        )
    return rows


def solve_bvp_game(
    game: AbstractGame,
    x0: Float[Array, " state"] | Sequence[float],
    t0: float = 0.0,
    guesses: np.ndarray | None = None,
    tol: float = 1e-6,
    max_nodes: int = 20000,
    n_nodes: int = 41,
    residual_factor: float = 10.0,
    keep_sol: bool = True,
) -> BVPStateResult:
    """The open-loop Nash BVP of `game` from one initial state, by `solve_bvp` from every
    constant-control guess; the converged one with the lowest `sum_i V_i` is selected.

    `solve_bvp` gets the vector field and its Jacobian (forward-mode autodiff, vmapped
    over the mesh, compiled once per bucket of mesh sizes) and the boundary conditions
    `x(t0) = x0`, `lambda_i(T) = -grad g_i(x(T))` with their Jacobians. Float64.

    **Arguments:**
    - `game`: any `AbstractGame`.
    - `x0`: initial state `(n,)`; `t0`: initial time in `[0, T)`.
    - `guesses`: constant controls `(G, m)`; default every tier of `game.guess_controls()`,
      concatenated.
    - `tol`: `solve_bvp`'s relative collocation-residual tolerance (also the boundary
      conditions' tolerance).
    - `max_nodes`: `solve_bvp`'s mesh-size cap.
    - `n_nodes`: size of the initial uniform mesh (>= 3).
    - `residual_factor`: a solution counts as converged only when its re-computed
      `collocation_residual` is at most `residual_factor * tol`.
    - `keep_sol`: keep the `solve_bvp` results (for `BVPStateResult.trajectory`).

    **Returns:** a `BVPStateResult`.

    **Raises:** `ValueError` for a wrong shape, a non-finite entry or `t0` outside
    `[0, T)`.
    """
    enable_x64()
    check_game(game, "solve_bvp_game")
    game = float64_game(game)
    x0, t0, T = check_start("solve_bvp_game", game, x0, t0)
    if not isinstance(n_nodes, int) or n_nodes < 3:
        raise ValueError(f"solve_bvp_game: `n_nodes` must be an integer >= 3, got {n_nodes!r}")
    rows = _guess_rows(game, guesses)
    start = time.perf_counter()
    results = [
        _solve_one(game, x0, t0, u, tol, max_nodes, n_nodes, residual_factor, keep_sol)
        for u in rows
    ]
    totals = np.array([r.total if r.converged else np.inf for r in results])
    best = int(np.argmin(totals)) if np.isfinite(totals).any() else None
    return BVPStateResult(
        x0=x0, t0=t0, guesses=results, best_index=best, seconds=time.perf_counter() - start
    )


@dataclass
class BVPBatchResult:
    """`solve_bvp_game` on `N` states with `G` guesses each.

    Fields: `values (N, P)` (NaN where none converged), `converged (N,)`,
    `best_guess (N,)` (-1 where none converged), `seconds (N,)`, and per guess
    `guess_values (N, G, P)`, `guess_converged (N, G)`, `guess_status (N, G)`
    (`solve_bvp`'s), `guess_residual (N, G)`, `guess_seconds (N, G)`; `guesses (G, m)`.
    """

    values: np.ndarray
    converged: np.ndarray
    best_guess: np.ndarray
    seconds: np.ndarray
    guess_values: np.ndarray
    guess_converged: np.ndarray
    guess_status: np.ndarray
    guess_residual: np.ndarray
    guess_seconds: np.ndarray
    guesses: np.ndarray


def _summary(args: tuple[Any, ...]) -> dict[str, Any]:
    """Top-level (spawn-safe) worker: one state's results as plain arrays."""
    game, x0, t0, guesses, tol, max_nodes, n_nodes, residual_factor = args
    res = solve_bvp_game(
        game, x0, t0, guesses, tol, max_nodes, n_nodes, residual_factor, keep_sol=False
    )
    return {
        "values": res.values,
        "best": -1 if res.best_index is None else res.best_index,
        "seconds": res.seconds,
        "guess_values": np.stack([g.values for g in res.guesses]),
        "guess_converged": np.array([g.converged for g in res.guesses]),
        "guess_status": np.array([g.status for g in res.guesses]),
        "guess_residual": np.array([g.residual for g in res.guesses]),
        "guess_seconds": np.array([g.seconds for g in res.guesses]),
    }


def solve_bvp_games(
    game: AbstractGame,
    X0: np.ndarray,
    t0: float | np.ndarray = 0.0,
    guesses: np.ndarray | None = None,
    tol: float = 1e-6,
    max_nodes: int = 20000,
    n_nodes: int = 41,
    residual_factor: float = 10.0,
    processes: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> BVPBatchResult:
    """`solve_bvp_game` on many initial states, optionally in worker processes.

    **Arguments:**
    - `X0`: initial states `(N, n)`; `t0`: a scalar or `(N,)`.
    - `guesses`, `tol`, `max_nodes`, `n_nodes`, `residual_factor`: as `solve_bvp_game`.
    - `processes`: worker processes; `> 1` uses a `spawn` pool (each worker compiles the
      game's functions afresh; call from under `if __name__ == "__main__":` in scripts).
    - `progress`: optional `progress(done, N)` after each state.

    **Returns:** a `BVPBatchResult`.
    """
    enable_x64()
    X0 = np.atleast_2d(np.asarray(X0, dtype=float))
    N = X0.shape[0]
    t0s = np.broadcast_to(np.asarray(t0, dtype=float), (N,))
    rows = _guess_rows(game, guesses)
    jobs = [
        (game, X0[k], float(t0s[k]), rows, tol, max_nodes, n_nodes, residual_factor)
        for k in range(N)
    ]
    out = map_jobs(_summary, jobs, processes, progress)
    rs = [r for r in out if r is not None]
    return BVPBatchResult(
        values=np.stack([r["values"] for r in rs]),
        converged=np.array([r["best"] >= 0 for r in rs]),
        best_guess=np.array([r["best"] for r in rs], dtype=int),
        seconds=np.array([r["seconds"] for r in rs]),
        guess_values=np.stack([r["guess_values"] for r in rs]),
        guess_converged=np.stack([r["guess_converged"] for r in rs]),
        guess_status=np.stack([r["guess_status"] for r in rs]),
        guess_residual=np.stack([r["guess_residual"] for r in rs]),
        guess_seconds=np.stack([r["guess_seconds"] for r in rs]),
        guesses=rows,
    )
