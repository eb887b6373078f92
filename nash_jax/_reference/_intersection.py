"""Reference solver of the two-player intersection game's open-loop Nash BVP.

This module is an *oracle*: it is written by hand in numpy/scipy from ``SPEC.md`` and does
not import anything from the JAX side of ``nash_jax``. It solves the Pontryagin boundary
value problem with :func:`scipy.integrate.solve_bvp` (the solver the paper used), from a
family of constant-acceleration initial guesses, and reports the converged local equilibrium
with the lowest ``V_1 + V_2``.

Conventions (``SPEC.md``, the paper's sign convention):

- joint state ``x = (d1, v1, d2, v2)``; dynamics ``d_i' = v_i``, ``v_i' = u_i``;
- the BVP unknown is ``y = (x, lambda_1, lambda_2)`` in ``R^12``; ``lambda_i`` is player
  ``i``'s co-state on the *joint* state, ordered like ``x``;
- ``H_i = lambda_i^T f(x, u) - l_i``, ``l_i = u_i^2 + phi_i(x)``,
  ``g_i = -alpha d_i(T) + (v_i(T) - vbar)^2``;
- ``lambda_i' = grad_x phi_i - A^T lambda_i``, ``lambda_i(T) = -grad_x g_i(x(T))``;
- ``u_i = clip(lambda_i[v_i] / 2, u_min, u_max)``;
- ``phi_i(x) = b s(d_i, theta_i) s(d_-i, 1)`` (or, with ``penalty="shared"``, the
  authors' ``phi_1 = phi_2 = b s(d_1, theta_1) s(d_2, theta_2)``) with
  ``s(d, th) = sigmoid(gamma (d - R/2 + th W/2)) sigmoid(-gamma (d - (R+W)/2 - L))``.

Index map of ``y``::

    0 d1   1 v1   2 d2   3 v2                      (state)
    4 l1[d1]  5 l1[v1]  6 l1[d2]  7 l1[v2]          (player 1's co-state)
    8 l2[d1]  9 l2[v1] 10 l2[d2] 11 l2[v2]          (player 2's co-state)

Initial-guess families:

- :data:`DEFAULT_GUESSES_7`: the seven constant-acceleration pairs used throughout the
  project, ``(0,0), (5,-5), (-5,5), (10,-5), (-5,10), (5,5), (-5,-5)``.
- :data:`RICH_GUESSES`: those seven plus five more that keep the family symmetric under
  swapping the players: ``(10,0)`` / ``(0,10)`` (one player speeds up hard, the other keeps
  its speed: "I go first"), ``(0,-5)`` / ``(-5,0)`` (one player keeps its speed, the other
  brakes hard: "you go first"), and ``(10,10)`` (both race).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.integrate import simpson, solve_bvp
from scipy.special import expit

from ._pool import map_jobs

__all__ = [
    "DEFAULT_GUESSES_7",
    "RICH_GUESSES",
    "BatchResult",
    "GuessResult",
    "IntersectionParams",
    "StateResult",
    "bc_jac",
    "bc_residual",
    "collision_penalty",
    "controls",
    "fun",
    "fun_jac",
    "initial_guess",
    "lq_closed_form",
    "pmp_residual",
    "running_cost",
    "solve_state",
    "solve_states",
    "terminal_cost",
    "values",
]

DEFAULT_GUESSES_7: tuple[tuple[float, float], ...] = (
    (0.0, 0.0),
    (5.0, -5.0),
    (-5.0, 5.0),
    (10.0, -5.0),
    (-5.0, 10.0),
    (5.0, 5.0),
    (-5.0, -5.0),
)
"""Seven constant-acceleration guesses ``(a1, a2)`` [m/s^2]."""

RICH_GUESSES: tuple[tuple[float, float], ...] = DEFAULT_GUESSES_7 + (
    (10.0, 0.0),
    (0.0, 10.0),
    (0.0, -5.0),
    (-5.0, 0.0),
    (10.0, 10.0),
)
"""Twelve constant-acceleration guesses: :data:`DEFAULT_GUESSES_7` plus
``(10,0), (0,10), (0,-5), (-5,0), (10,10)`` (symmetric under swapping the players)."""

_N_Y = 12


@dataclass(frozen=True)
class IntersectionParams:
    """Parameters of the two-player uncontrolled-intersection game (``SPEC.md`` defaults).

    **Arguments:**

    - `R`: road length [m]; the collision box is centred at ``R/2``.
    - `L`: car length [m].
    - `W`: car width [m].
    - `b`: collision-penalty magnitude.
    - `gamma`: sigmoid sharpness [1/m].
    - `theta`: per-player safety-buffer factor ``(theta_1, theta_2)``; player ``i``'s own
      factor ``s(d_i, theta_i)`` uses ``theta_i``; the other player's factor uses 1
      (``penalty="per_player"``) or ``theta_{-i}`` (``penalty="shared"``: both players pay
      ``b s(d_1, theta_1) s(d_2, theta_2)``).
    - `alpha`: terminal reward per metre travelled.
    - `vbar`: target terminal speed [m/s], one for both players or ``(vbar_1, vbar_2)``.
    - `T`: final time [s].
    - `u_min`, `u_max`: acceleration bounds [m/s^2].
    """

    R: float = 70.0
    L: float = 3.0
    W: float = 1.5
    b: float = 1e4
    gamma: float = 5.0
    theta: tuple[float, float] = (5.0, 5.0)
    alpha: float = 1e-6
    vbar: float | tuple[float, float] = 18.0
    T: float = 3.0
    u_min: float = -5.0
    u_max: float = 10.0
    penalty: str = "per_player"

    def target_speeds(self) -> tuple[float, float]:
        """``(vbar_1, vbar_2)``."""
        v = np.broadcast_to(np.asarray(self.vbar, dtype=float), (2,))
        return float(v[0]), float(v[1])


def params_of(game: Any) -> IntersectionParams:
    """The parameters of a two-player `nash_jax.IntersectionGame`, read off its fields
    (duck-typed: nothing of the JAX side is imported), so that both sides solve one game.

    **Raises:** `ValueError` for a game this oracle cannot express (not two players, or
    control bounds that differ between the players).
    """
    lo, hi = np.asarray(game.control_lower), np.asarray(game.control_upper)
    if game.n_players != 2:
        raise ValueError(f"the scipy reference solves two-player games, got {game.n_players}")
    if not (np.all(lo == lo[0]) and np.all(hi == hi[0])):
        raise ValueError("the scipy reference needs the same control bounds for both players")
    theta = np.asarray(game.theta, dtype=float)
    vbar = np.broadcast_to(np.asarray(game.vbar, dtype=float), (2,))
    return IntersectionParams(
        R=float(game.R), L=float(game.L), W=float(game.W), b=float(game.b),
        gamma=float(game.gamma), theta=(float(theta[0]), float(theta[1])),
        alpha=float(game.alpha), vbar=(float(vbar[0]), float(vbar[1])), T=float(game.horizon),
        u_min=float(lo[0]), u_max=float(hi[0]), penalty=str(getattr(game, "penalty", "per_player")),
    )  # fmt: skip


# ---------------------------------------------------------------------------------------
# The game, by hand
# ---------------------------------------------------------------------------------------


def _s_and_derivatives(
    d: np.ndarray, theta: float, p: IntersectionParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``s(d, theta)`` and its first two derivatives in ``d``, elementwise."""
    a = p.gamma * (d - p.R / 2.0 + theta * p.W / 2.0)
    c = -p.gamma * (d - (p.R + p.W) / 2.0 - p.L)
    sa = expit(a)
    sc = expit(c)
    s = sa * sc
    diff = sc - sa
    ds = p.gamma * s * diff
    d2s = p.gamma**2 * s * (diff**2 - sc * (1.0 - sc) - sa * (1.0 - sa))
    return s, ds, d2s


def _penalty_parts(x: np.ndarray, p: IntersectionParams) -> dict[str, np.ndarray]:
    """The sigmoid factors entering ``phi_1`` and ``phi_2``, with derivatives.

    Keys: ``o1`` = s(d1, theta1) (player 1's own factor), ``c2`` = s(d2, 1) (player 1's
    factor on player 2); ``o2`` = s(d2, theta2), ``c1`` = s(d1, 1); each with suffixes
    ``''``, ``'_d'``, ``'_dd'`` for the value, first and second derivative.
    """
    d1, d2 = x[0], x[2]
    shared = p.penalty == "shared"
    out: dict[str, np.ndarray] = {}
    for name, d, th in (
        ("o1", d1, p.theta[0]),
        ("c2", d2, p.theta[1] if shared else 1.0),
        ("o2", d2, p.theta[1]),
        ("c1", d1, p.theta[0] if shared else 1.0),
    ):
        s, ds, d2s = _s_and_derivatives(d, th, p)
        out[name], out[name + "_d"], out[name + "_dd"] = s, ds, d2s
    return out


def collision_penalty(x: np.ndarray, params: IntersectionParams = IntersectionParams()) -> np.ndarray:
    """Softened collision penalties ``(phi_1, phi_2)``.

    **Arguments:**

    - `x`: joint states, shape ``(4,)`` or ``(4, m)`` (a longer leading axis is allowed: only
      rows 0 and 2 are read).
    - `params`: game parameters.

    **Returns:** array of shape ``(2,)`` or ``(2, m)``.
    """
    x = np.asarray(x, dtype=float)
    q = _penalty_parts(x, params)
    return np.stack([params.b * q["o1"] * q["c2"], params.b * q["o2"] * q["c1"]])


def controls(y: np.ndarray, params: IntersectionParams = IntersectionParams()) -> np.ndarray:
    """Equilibrium controls ``u_i = clip(lambda_i[v_i] / 2, u_min, u_max)``.

    **Arguments:**

    - `y`: BVP unknowns, shape ``(12,)`` or ``(12, m)``.
    - `params`: game parameters.

    **Returns:** array ``(u_1, u_2)`` of shape ``(2,)`` or ``(2, m)``.
    """
    y = np.asarray(y, dtype=float)
    return np.clip(np.stack([y[5], y[11]]) / 2.0, params.u_min, params.u_max)


def running_cost(y: np.ndarray, params: IntersectionParams = IntersectionParams()) -> np.ndarray:
    """Running losses ``l_i = u_i^2 + phi_i(x)`` along ``y``.

    **Arguments:**

    - `y`: BVP unknowns, shape ``(12,)`` or ``(12, m)``.
    - `params`: game parameters.

    **Returns:** array of shape ``(2,)`` or ``(2, m)``.
    """
    y = np.asarray(y, dtype=float)
    return controls(y, params) ** 2 + collision_penalty(y, params)


def terminal_cost(x_T: np.ndarray, params: IntersectionParams = IntersectionParams()) -> np.ndarray:
    """Terminal losses ``g_i = -alpha d_i(T) + (v_i(T) - vbar)^2``.

    **Arguments:**

    - `x_T`: terminal joint state (at least 4 leading entries are read), shape ``(4,)`` or
      ``(4, m)``.
    - `params`: game parameters.

    **Returns:** array of shape ``(2,)`` or ``(2, m)``.
    """
    x_T = np.asarray(x_T, dtype=float)
    vbar1, vbar2 = params.target_speeds()
    return np.stack(
        [
            -params.alpha * x_T[0] + (x_T[1] - vbar1) ** 2,
            -params.alpha * x_T[2] + (x_T[3] - vbar2) ** 2,
        ]
    )


def fun(t: np.ndarray, y: np.ndarray, params: IntersectionParams = IntersectionParams()) -> np.ndarray:
    """Right-hand side of the PMP system ``y' = F(y)`` (autonomous; `t` is unused).

    **Arguments:**

    - `t`: times, shape ``(m,)``.
    - `y`: BVP unknowns, shape ``(12, m)``.
    - `params`: game parameters.

    **Returns:** ``y'`` of shape ``(12, m)``.
    """
    del t
    y = np.asarray(y, dtype=float)
    p = params
    q = _penalty_parts(y, p)
    u = controls(y, p)
    dy = np.empty_like(y)
    dy[0] = y[1]
    dy[1] = u[0]
    dy[2] = y[3]
    dy[3] = u[1]
    # player 1: phi_1 = b s(d1, th1) s(d2, 1)
    dy[4] = p.b * q["o1_d"] * q["c2"]
    dy[5] = -y[4]
    dy[6] = p.b * q["o1"] * q["c2_d"]
    dy[7] = -y[6]
    # player 2: phi_2 = b s(d2, th2) s(d1, 1)
    dy[8] = p.b * q["o2"] * q["c1_d"]
    dy[9] = -y[8]
    dy[10] = p.b * q["o2_d"] * q["c1"]
    dy[11] = -y[10]
    return dy


def fun_jac(t: np.ndarray, y: np.ndarray, params: IntersectionParams = IntersectionParams()) -> np.ndarray:
    """Analytic Jacobian ``dF/dy`` of :func:`fun`, in ``solve_bvp``'s layout.

    The control's clip contributes 1/2 strictly inside the bounds and 0 outside.

    **Arguments:**

    - `t`: times, shape ``(m,)``.
    - `y`: BVP unknowns, shape ``(12, m)``.
    - `params`: game parameters.

    **Returns:** array ``J`` of shape ``(12, 12, m)`` with ``J[i, j, k] = dF_i/dy_j`` at
    ``y[:, k]``.
    """
    del t
    y = np.asarray(y, dtype=float)
    p = params
    m = y.shape[1]
    q = _penalty_parts(y, p)
    J = np.zeros((_N_Y, _N_Y, m))
    J[0, 1] = 1.0
    J[2, 3] = 1.0
    for row, col in ((1, 5), (3, 11)):
        half = y[col] / 2.0
        J[row, col] = np.where((half > p.u_min) & (half < p.u_max), 0.5, 0.0)
    # player 1: dy4 = b o1' c2, dy6 = b o1 c2'
    J[4, 0] = p.b * q["o1_dd"] * q["c2"]
    J[4, 2] = p.b * q["o1_d"] * q["c2_d"]
    J[6, 0] = J[4, 2]
    J[6, 2] = p.b * q["o1"] * q["c2_dd"]
    J[5, 4] = -1.0
    J[7, 6] = -1.0
    # player 2: dy8 = b o2 c1', dy10 = b o2' c1
    J[8, 0] = p.b * q["o2"] * q["c1_dd"]
    J[8, 2] = p.b * q["o2_d"] * q["c1_d"]
    J[10, 0] = J[8, 2]
    J[10, 2] = p.b * q["o2_dd"] * q["c1"]
    J[9, 8] = -1.0
    J[11, 10] = -1.0
    return J


def bc_residual(
    ya: np.ndarray, yb: np.ndarray, x0: np.ndarray, params: IntersectionParams = IntersectionParams()
) -> np.ndarray:
    """Boundary residual: ``x(t0) = x0`` and ``lambda_i(T) = -grad_x g_i(x(T))``.

    **Arguments:**

    - `ya`: ``y(t0)``, shape ``(12,)``.
    - `yb`: ``y(T)``, shape ``(12,)``.
    - `x0`: initial joint state, shape ``(4,)``.
    - `params`: game parameters.

    **Returns:** residual of shape ``(12,)``.
    """
    p = params
    vbar1, vbar2 = p.target_speeds()
    r = np.empty(_N_Y)
    r[0:4] = ya[0:4] - x0
    r[4] = yb[4] - p.alpha
    r[5] = yb[5] + 2.0 * (yb[1] - vbar1)
    r[6] = yb[6]
    r[7] = yb[7]
    r[8] = yb[8]
    r[9] = yb[9]
    r[10] = yb[10] - p.alpha
    r[11] = yb[11] + 2.0 * (yb[3] - vbar2)
    return r


def bc_jac(
    ya: np.ndarray, yb: np.ndarray, x0: np.ndarray | None = None, params: IntersectionParams | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`bc_residual` in ``ya`` and ``yb`` (constant matrices).

    **Arguments:**

    - `ya`, `yb`: ``y(t0)``, ``y(T)`` (unused: the boundary conditions are linear).
    - `x0`, `params`: unused; accepted for a signature parallel to :func:`bc_residual`.

    **Returns:** ``(dbc_dya, dbc_dyb)``, each of shape ``(12, 12)``.
    """
    del ya, yb, x0, params
    dya = np.zeros((_N_Y, _N_Y))
    dyb = np.zeros((_N_Y, _N_Y))
    dya[0:4, 0:4] = np.eye(4)
    for k in range(4, 12):
        dyb[k, k] = 1.0
    dyb[5, 1] = 2.0
    dyb[11, 3] = 2.0
    return dya, dyb


def initial_guess(
    x0: np.ndarray,
    accel: tuple[float, float],
    t0: float = 0.0,
    params: IntersectionParams = IntersectionParams(),
    n_nodes: int = 41,
) -> tuple[np.ndarray, np.ndarray]:
    """Constant-acceleration initial guess for ``solve_bvp``.

    ``x`` follows constant accelerations ``(a1, a2)`` from ``x0`` over ``[t0, T]``;
    ``lambda_i[v_i] = 2 a_i`` (so the guessed control is ``a_i``, clipped),
    ``lambda_i[d_i] = alpha``, the other co-state entries 0.

    **Arguments:**

    - `x0`: initial joint state, shape ``(4,)``.
    - `accel`: ``(a1, a2)`` [m/s^2].
    - `t0`: initial time.
    - `params`: game parameters.
    - `n_nodes`: number of mesh nodes of the initial mesh (uniform on ``[t0, T]``).

    **Returns:** ``(t, y)`` with shapes ``(n_nodes,)`` and ``(12, n_nodes)``.
    """
    x0 = np.asarray(x0, dtype=float)
    t = np.linspace(t0, params.T, n_nodes)
    tau = t - t0
    y = np.zeros((_N_Y, n_nodes))
    a1, a2 = float(accel[0]), float(accel[1])
    y[0] = x0[0] + x0[1] * tau + 0.5 * a1 * tau**2
    y[1] = x0[1] + a1 * tau
    y[2] = x0[2] + x0[3] * tau + 0.5 * a2 * tau**2
    y[3] = x0[3] + a2 * tau
    y[4] = params.alpha
    y[5] = 2.0 * a1
    y[10] = params.alpha
    y[11] = 2.0 * a2
    return t, y


# ---------------------------------------------------------------------------------------
# Quadrature and post-checks along a solution
# ---------------------------------------------------------------------------------------

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(5)


def _gl_points(edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """5-point Gauss-Legendre nodes and weights on every interval of ``edges``."""
    a, b = edges[:-1], edges[1:]
    half = 0.5 * (b - a)
    mid = 0.5 * (a + b)
    t = (mid[:, None] + half[:, None] * _GL_NODES[None, :]).ravel()
    w = (half[:, None] * _GL_WEIGHTS[None, :]).ravel()
    return t, w


def values(
    sol: Any,
    params: IntersectionParams = IntersectionParams(),
    n_grid: int = 4001,
) -> np.ndarray:
    """Values ``V_i = int_{t0}^T (u_i^2 + phi_i) dt + g_i(x(T))`` along a solution.

    **Arguments:**

    - `sol`: either the result of ``solve_bvp`` (its mesh ``sol.x`` spans ``[t0, T]`` and its
      interpolant ``sol.sol`` is integrated), or a pair ``(t, y)`` of arrays with shapes
      ``(n,)`` and ``(12, n)`` on a grid spanning ``[t0, T]``.
    - `params`: game parameters.
    - `n_grid`: for a ``solve_bvp`` result: the interval ``[t0, T]`` is cut at the mesh nodes
      and at ``n_grid`` uniform points, and 5-point Gauss-Legendre is applied on every piece
      (the interpolant is a cubic between mesh nodes, the penalty is analytic; relative
      quadrature error well below 1e-6 at the default). For arrays: ignored; composite
      Simpson on the given grid.

    **Returns:** array ``(V_1, V_2)`` of shape ``(2,)``.
    """
    if hasattr(sol, "sol") and hasattr(sol, "x"):
        mesh = np.asarray(sol.x, dtype=float)
        t0, tf = mesh[0], mesh[-1]
        edges = np.union1d(mesh, np.linspace(t0, tf, n_grid))
        tq, wq = _gl_points(edges)
        run = running_cost(sol.sol(tq), params) @ wq
        y_T = sol.sol(np.array([tf]))[:, 0]
    else:
        t, y = sol
        t = np.asarray(t, dtype=float)
        y = np.asarray(y, dtype=float)
        run = simpson(running_cost(y, params), x=t, axis=-1)
        y_T = y[:, -1]
    return run + terminal_cost(y_T, params)


def pmp_residual(sol: Any, params: IntersectionParams = IntersectionParams()) -> float:
    """Independent re-check of a ``solve_bvp`` solution's collocation residual.

    On every mesh interval ``[t_j, t_{j+1}]`` computes
    ``sqrt(mean over the interval of ||(y' - F(y)) / (1 + |F(y)|)||^2)`` with 5-point
    Gauss-Legendre (``solve_bvp`` uses Lobatto points for its own estimate), and returns the
    maximum over intervals.

    **Arguments:**

    - `sol`: a ``solve_bvp`` result.
    - `params`: game parameters.

    **Returns:** the largest relative rms residual over mesh intervals (a float).
    """
    mesh = np.asarray(sol.x, dtype=float)
    tq, wq = _gl_points(mesh)
    yq = sol.sol(tq)
    dyq = sol.sol(tq, 1)
    f = fun(tq, yq, params)
    r = (dyq - f) / (1.0 + np.abs(f))
    sq = (np.sum(r**2, axis=0) * wq).reshape(-1, _GL_NODES.size).sum(axis=1)
    h = np.diff(mesh)
    return float(np.sqrt(np.max(sq / h)))


def lq_closed_form(
    x0: np.ndarray, t0: float = 0.0, params: IntersectionParams = IntersectionParams()
) -> np.ndarray:
    """Closed-form values of the game with the penalty switched off (``phi = 0``).

    Each player then solves ``min int u^2 dt + (v(T) - vbar)^2 - alpha d(T)`` alone:
    ``lambda_d = alpha``, ``lambda_v(t) = -2 (v(T) - vbar) + alpha (T - t)``,
    ``u = lambda_v / 2``, hence with ``tau = T - t0``
    ``v(T) = (v0 + tau vbar + alpha tau^2 / 4) / (1 + tau)``. Valid while ``u`` stays
    strictly inside the bounds (checked; raises otherwise).

    **Arguments:**

    - `x0`: initial joint state, shape ``(4,)``.
    - `t0`: initial time.
    - `params`: game parameters (only ``alpha, vbar, T, u_min, u_max`` are read).

    **Returns:** array ``(V_1, V_2)`` of shape ``(2,)``.
    """
    x0 = np.asarray(x0, dtype=float)
    tau = params.T - t0
    k = params.alpha / 2.0
    out = np.empty(2)
    for i, (d0, v0) in enumerate(((x0[0], x0[1]), (x0[2], x0[3]))):
        vbar = params.target_speeds()[i]
        v_T = (v0 + tau * vbar + params.alpha * tau**2 / 4.0) / (1.0 + tau)
        c = -(v_T - vbar)  # u(t) = c + k (T - t)
        u_ends = np.array([c, c + k * tau])
        if np.any(u_ends <= params.u_min) or np.any(u_ends >= params.u_max):
            raise ValueError("closed form invalid: the control reaches its bounds")
        effort = c**2 * tau + c * k * tau**2 + k**2 * tau**3 / 3.0
        d_T = d0 + v0 * tau + c * tau**2 / 2.0 + k * tau**3 / 3.0
        out[i] = effort - params.alpha * d_T + (v_T - vbar) ** 2
    return out


# ---------------------------------------------------------------------------------------
# Solving one state
# ---------------------------------------------------------------------------------------


@dataclass
class GuessResult:
    """Outcome of ``solve_bvp`` from one initial guess.

    **Fields:**

    - `accel`: the guess ``(a1, a2)``.
    - `status`, `message`: ``solve_bvp``'s status (0 = success) and message.
    - `converged`: ``status == 0``, the solution is finite, its boundary residual is within
      ``tol`` and the independently re-computed collocation residual
      (:func:`pmp_residual`) is within ``residual_factor * tol``.
    - `values`: ``(V_1, V_2)`` if converged, else NaN.
    - `total`: ``V_1 + V_2`` (NaN if not converged).
    - `seconds`: wall time of this solve.
    - `n_nodes`: final mesh size.
    - `residual`: :func:`pmp_residual` of the result (NaN if not finite).
    - `sol`: the ``solve_bvp`` result (``None`` once stripped for transport).
    """

    accel: tuple[float, float]
    status: int
    message: str
    converged: bool
    values: np.ndarray
    total: float
    seconds: float
    n_nodes: int
    residual: float
    sol: Any = field(default=None, repr=False)


@dataclass
class StateResult:
    """All guesses' outcomes for one initial state, and the selected equilibrium.

    **Fields:**

    - `x0`, `t0`: the initial condition.
    - `params`: game parameters.
    - `guesses`: one :class:`GuessResult` per initial guess, in the order given.
    - `best_index`: index of the converged guess with the lowest ``V_1 + V_2``, or ``None``
      if no guess converged.
    - `seconds`: total wall time for this state.
    """

    x0: np.ndarray
    t0: float
    params: IntersectionParams
    guesses: list[GuessResult]
    best_index: int | None
    seconds: float

    @property
    def best(self) -> GuessResult | None:
        """The selected :class:`GuessResult`, or ``None`` when nothing converged."""
        return None if self.best_index is None else self.guesses[self.best_index]

    @property
    def converged(self) -> bool:
        """Whether at least one guess converged."""
        return self.best_index is not None

    @property
    def values(self) -> np.ndarray:
        """``(V_1, V_2)`` of the selected equilibrium; NaN when nothing converged."""
        b = self.best
        return np.full(2, np.nan) if b is None else b.values.copy()

    def trajectory(self, t: np.ndarray) -> np.ndarray:
        """The selected equilibrium's ``y = (x, lambda_1, lambda_2)`` on times ``t``.

        **Arguments:**

        - `t`: times in ``[t0, T]``, shape ``(n,)``.

        **Returns:** array of shape ``(12, n)``.

        Raises `ValueError` when nothing converged or the solutions were stripped.
        """
        b = self.best
        if b is None or b.sol is None:
            raise ValueError("no converged solution (or solutions were not kept)")
        return b.sol.sol(np.asarray(t, dtype=float))

    def states(self, t: np.ndarray) -> np.ndarray:
        """``x(t)``, shape ``(4, n)``; see :meth:`trajectory`."""
        return self.trajectory(t)[0:4]

    def costates(self, t: np.ndarray) -> np.ndarray:
        """``(lambda_1(t), lambda_2(t))``, shape ``(2, 4, n)``; see :meth:`trajectory`."""
        return self.trajectory(t)[4:12].reshape(2, 4, -1)


def _solve_one_guess(
    x0: np.ndarray,
    t0: float,
    accel: tuple[float, float],
    params: IntersectionParams,
    tol: float,
    max_nodes: int,
    n_nodes: int,
    residual_factor: float,
    keep_sol: bool,
    analytic_jacobian: bool = True,
) -> GuessResult:
    t_init, y_init = initial_guess(x0, accel, t0, params, n_nodes)

    def f(t: np.ndarray, y: np.ndarray) -> np.ndarray:
        return fun(t, y, params)

    def fj(t: np.ndarray, y: np.ndarray) -> np.ndarray:
        return fun_jac(t, y, params)

    def bc(ya: np.ndarray, yb: np.ndarray) -> np.ndarray:
        return bc_residual(ya, yb, x0, params)

    def bcj(ya: np.ndarray, yb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return bc_jac(ya, yb)

    start = time.perf_counter()
    with np.errstate(over="ignore", invalid="ignore"):
        jacobians = dict(fun_jac=fj, bc_jac=bcj) if analytic_jacobian else {}
        sol = solve_bvp(f, bc, t_init, y_init, tol=tol, max_nodes=max_nodes, **jacobians)
    seconds = time.perf_counter() - start

    finite = bool(np.all(np.isfinite(sol.y)))
    residual = pmp_residual(sol, params) if finite else float("nan")
    bc_ok = finite and float(np.max(np.abs(bc(sol.y[:, 0], sol.y[:, -1])))) <= tol
    converged = bool(sol.status == 0 and finite and bc_ok and residual <= residual_factor * tol)
    if converged:
        v = values(sol, params)
        converged = bool(np.all(np.isfinite(v)))
    if not converged:
        v = np.full(2, np.nan)
    return GuessResult(
        accel=(float(accel[0]), float(accel[1])),
        status=int(sol.status),
        message=str(sol.message),
        converged=converged,
        values=v,
        total=float(v.sum()),
        seconds=seconds,
        n_nodes=int(sol.x.size),
        residual=residual,
        sol=sol if keep_sol else None,
    )


def solve_state(
    x0: Sequence[float] | np.ndarray,
    t0: float = 0.0,
    params: IntersectionParams = IntersectionParams(),
    guesses: Sequence[tuple[float, float]] = RICH_GUESSES,
    tol: float = 1e-3,
    max_nodes: int = 10000,
    n_nodes: int = 41,
    residual_factor: float = 10.0,
    keep_sol: bool = True,
    analytic_jacobian: bool = True,
) -> StateResult:
    """Solve the open-loop Nash BVP for one initial state from every guess.

    **Arguments:**

    - `x0`: initial joint state ``(d1, v1, d2, v2)``.
    - `t0`: initial time in ``[0, T)``; the BVP lives on ``[t0, T]``.
    - `params`: game parameters.
    - `guesses`: constant-acceleration guesses ``(a1, a2)``.
    - `tol`: ``solve_bvp``'s relative residual tolerance (the paper's 1e-3).
    - `max_nodes`: ``solve_bvp``'s mesh-size cap.
    - `n_nodes`: size of the initial uniform mesh.
    - `residual_factor`: a solution counts as converged only when its re-computed
      collocation residual is at most ``residual_factor * tol`` (see :class:`GuessResult`).
    - `keep_sol`: keep the ``solve_bvp`` result objects (needed by
      :meth:`StateResult.trajectory`).
    - `analytic_jacobian`: give ``solve_bvp`` the hand-derived ``fun_jac`` and ``bc_jac``;
      ``False`` lets it use finite differences (its default, as a plain pipeline would).

    **Returns:** a :class:`StateResult`; ``best_index`` is the converged guess with the lowest
    ``V_1 + V_2``, or ``None`` if none converged (no value is invented).
    """
    x0_arr = np.asarray(x0, dtype=float).reshape(4)
    t0 = float(t0)
    if not (0.0 <= t0 < params.T):
        raise ValueError(f"t0={t0} must lie in [0, T={params.T})")
    start = time.perf_counter()
    results = [
        _solve_one_guess(
            x0_arr, t0, g, params, tol, max_nodes, n_nodes, residual_factor, keep_sol,
            analytic_jacobian,
        )
        for g in guesses
    ]
    totals = np.array([r.total if r.converged else np.inf for r in results])
    best = int(np.argmin(totals)) if np.isfinite(totals).any() else None
    return StateResult(
        x0=x0_arr,
        t0=t0,
        params=params,
        guesses=results,
        best_index=best,
        seconds=time.perf_counter() - start,
    )


# ---------------------------------------------------------------------------------------
# Batches
# ---------------------------------------------------------------------------------------


@dataclass
class BatchResult:
    """Reference solutions for a batch of ``N`` states with ``G`` guesses each.

    **Fields:**

    - `values`: ``(N, 2)``, the selected equilibrium's values; NaN where nothing converged.
    - `converged`: ``(N,)`` bool, at least one guess converged.
    - `best_guess`: ``(N,)`` int, index of the selected guess; -1 where nothing converged.
    - `seconds`: ``(N,)`` wall time per state (all guesses).
    - `guess_values`: ``(N, G, 2)``, every guess's values; NaN where that guess failed.
    - `guess_converged`: ``(N, G)`` bool.
    - `guess_seconds`: ``(N, G)`` wall time per solve.
    - `guess_status`: ``(N, G)`` int, ``solve_bvp``'s status.
    - `trajectories`: ``(N, 12, n)`` selected ``y`` on ``t_eval`` (NaN where nothing
      converged), or ``None`` when no ``t_eval`` was given.
    - `t_eval`: the evaluation grid, or ``None``.
    - `guesses`: the guesses, ``(G, 2)``.
    """

    values: np.ndarray
    converged: np.ndarray
    best_guess: np.ndarray
    seconds: np.ndarray
    guess_values: np.ndarray
    guess_converged: np.ndarray
    guess_seconds: np.ndarray
    guess_status: np.ndarray
    trajectories: np.ndarray | None
    t_eval: np.ndarray | None
    guesses: np.ndarray


def _solve_state_summary(args: tuple[Any, ...]) -> dict[str, Any]:
    """Top-level (spawn-safe) worker: solve one state and return plain arrays."""
    x0, t0, params, guesses, tol, max_nodes, n_nodes, residual_factor, t_eval, jac = args
    res = solve_state(
        x0, t0, params, guesses, tol, max_nodes, n_nodes, residual_factor,
        keep_sol=t_eval is not None, analytic_jacobian=jac,
    )
    traj = None
    if t_eval is not None:
        traj = res.trajectory(t_eval) if res.converged else np.full((_N_Y, len(t_eval)), np.nan)
    return {
        "values": res.values,
        "best": -1 if res.best_index is None else res.best_index,
        "seconds": res.seconds,
        "guess_values": np.stack([g.values for g in res.guesses]),
        "guess_converged": np.array([g.converged for g in res.guesses]),
        "guess_seconds": np.array([g.seconds for g in res.guesses]),
        "guess_status": np.array([g.status for g in res.guesses]),
        "trajectory": traj,
    }


def solve_states(
    X0: np.ndarray,
    t0: float | np.ndarray = 0.0,
    params: IntersectionParams = IntersectionParams(),
    guesses: Sequence[tuple[float, float]] = RICH_GUESSES,
    tol: float = 1e-3,
    max_nodes: int = 10000,
    n_nodes: int = 41,
    residual_factor: float = 10.0,
    t_eval: np.ndarray | None = None,
    processes: int = 1,
    progress: Callable[[int, int], None] | None = None,
    analytic_jacobian: bool = True,
) -> BatchResult:
    """Solve many initial states (see :func:`solve_state`), optionally in parallel.

    **Arguments:**

    - `X0`: initial joint states, shape ``(N, 4)``.
    - `t0`: initial time, a scalar or an array of shape ``(N,)``.
    - `params`, `guesses`, `tol`, `max_nodes`, `n_nodes`, `residual_factor`: as in
      :func:`solve_state`.
    - `t_eval`: optional absolute time grid inside every ``[t0, T]`` on which to return the
      selected trajectories.
    - `processes`: worker processes; ``> 1`` uses a ``spawn`` multiprocessing pool (call from
      under ``if __name__ == "__main__":`` in scripts).
    - `progress`: optional callback ``progress(done, N)`` after each state.
    - `analytic_jacobian`: as in :func:`solve_state`.

    **Returns:** a :class:`BatchResult`.
    """
    X0 = np.atleast_2d(np.asarray(X0, dtype=float))
    n = X0.shape[0]
    t0s = np.broadcast_to(np.asarray(t0, dtype=float), (n,))
    guesses = tuple((float(a), float(b)) for a, b in guesses)
    t_eval_arr = None if t_eval is None else np.asarray(t_eval, dtype=float)
    jobs = [
        (X0[k], float(t0s[k]), params, guesses, tol, max_nodes, n_nodes, residual_factor, t_eval_arr,
         analytic_jacobian)
        for k in range(n)
    ]
    out = map_jobs(_solve_state_summary, jobs, processes, progress)
    rs: list[dict[str, Any]] = [r for r in out if r is not None]
    return BatchResult(
        values=np.stack([r["values"] for r in rs]),
        converged=np.array([r["best"] >= 0 for r in rs]),
        best_guess=np.array([r["best"] for r in rs], dtype=int),
        seconds=np.array([r["seconds"] for r in rs]),
        guess_values=np.stack([r["guess_values"] for r in rs]),
        guess_converged=np.stack([r["guess_converged"] for r in rs]),
        guess_seconds=np.stack([r["guess_seconds"] for r in rs]),
        guess_status=np.stack([r["guess_status"] for r in rs]),
        trajectories=None if t_eval_arr is None else np.stack([r["trajectory"] for r in rs]),
        t_eval=t_eval_arr,
        guesses=np.array(guesses),
    )


if __name__ == "__main__":
    demo_states = [(17.5, 20.0, 17.5, 20.0), (15.0, 25.0, 20.0, 18.0), (20.0, 18.0, 15.0, 25.0)]
    for x0_demo in demo_states:
        res_demo = solve_state(x0_demo)
        print(f"x0 = {x0_demo}: {res_demo.seconds:.2f} s, best guess {res_demo.best_index}")
        for j, g in enumerate(res_demo.guesses):
            print(
                f"  [{j:2d}] a={g.accel!s:>12} status={g.status} conv={g.converged!s:5} "
                f"V=({g.values[0]:10.4f}, {g.values[1]:10.4f}) sum={g.total:10.4f} "
                f"nodes={g.n_nodes:5d} res={g.residual:.1e} {g.seconds:6.2f} s"
            )
        print(f"  selected values: {res_demo.values}")
