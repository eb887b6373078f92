"""An expert CasADi re-implementation of `nash_jax.solve`'s shooting search, timed against
nash_jax on the same states in the same run (issue 24, item 1).

    python benchmarks/casadi_peer.py [--n 512] [--seed 11] [--processes 2] [--repeats 3]
        [--chunk 32] [--jacobian auto|variational|ad] [--logistic both|shared|each]
        [--out benchmarks/results/casadi_peer.json]

Needs casadi (a benchmark extra, not a dependency of nash_jax): `pip install -e '.[bench]'`.
gcc must be on the PATH.

**The peer.** The paper's two-car intersection game (`nash_jax.intersection()`), its
active BVP system of 8 components `(d1, v1, d2, v2, lambda_1[d1], lambda_1[v1],
lambda_2[d2], lambda_2[v2])`, written out by hand in CasADi SX from the game's formulas
(no JAX inside the peer): the field, its sparse Jacobian (the logistic's derivative as
`s (1 - s)`, the clip's as JAX takes it, 1/2 at a bound) and the running losses. The
penalty's three logistic factors of a player come from one exponential (`--logistic
shared`, the same values to roundoff) or one exponential each (`each`, as nash_jax's
compiled field); `both` (the default) builds a peer of each and times them side by side. The same algorithm as `nash_jax.solve` with
`SolverOptions(branch_neighbours=0, neighbours=0, discretisation_rtol=None)` (docs/SOLVER.md):
30 shooting segments; per segment the RK4 flow and its Jacobian (RK4 on the variational
equation with the field's sparse Jacobian, or CasADi's AD of the RK4 map, `--jacobian`;
`auto` times both and keeps the faster); the condensed Newton correction (node
corrections propagated through the segment Jacobians, one 4x4 solve in the initial
co-states, LU with partial pivoting); the correction scaled so that no unknown moves by more
than `max_step = 1000`; Armijo backtracking on the sum of squared residuals over the
lengths (1, 1/2, 1/4, 1/8) of it, longest first, else 1/16 untried; converged when the
max-abs residual at the start of a step is below `tol = 1e-6` (that step still taken); at
most 40 iterations. The search runs on 6 RK4 steps per segment; each lane it solved gets 3
plain Newton steps on 10 steps per segment, and a lane counts as converged when its
residual there is below `tol` (a lane that converged on 6 steps but not after the
refinement runs the globalised Newton again on 10 steps, as nash_jax does). Starts: the
constant-control guesses (states by RK4 under the control, 4 steps per segment; co-states
from the control law), the game's two tiers (`game.guess_controls()`: the four "one
player goes first" guesses, then the other three), the second only for states where no
first-tier guess converged; the stall rule is off (as in
`SolverOptions()`). Per state the converged start of the lowest `V1 + V2` is kept.

Each lane's whole Newton iteration (the 30 segment flows and Jacobians, the condensing, the
4x4 solve, and the backtracking trials one after the other, each only when the longer one
failed: CasADi `Function.if_else` switches) is one CasADi function, and so is the lane's
evaluation (refinement, values, residual); they and their `Function.map` over 1, 2, 4, ..,
64 lanes are C-code-generated (`CodeGenerator`) and compiled with `gcc -O3 -march=native
-shared -fPIC` in a temporary directory, and loaded with `casadi.external`. Python drives the
iterations: every iteration runs the live lanes of a chunk of states packed, as few maps as
cover them exactly (`Function.buffer`, no copies of CasADi matrices). `--processes` worker
processes (one per core) take chunks of `--chunk` states from a queue.

**The benchmark.** On `nash_jax.latin_hypercube(game.initial_state_box(), n, seed)` (t0 = 0):

1. The peer's segment functions timed alone (both Jacobians, both logistic forms; `auto`
   picks the Jacobian from this), and a check of the peer's field, segment flow, segment
   Jacobian, guesses and one compiled Newton iteration against nash_jax's own
   (`pmp_vector_field`, `segment_flow_and_jacobian`, `_initial_unknowns`,
   `MultipleShooting.newton_correction` and `ShootingNewton`'s trials) at a few points;
   the run stops if any differs by more than 1e-9 (relative).
2. Compilation, not timed in states/s: nash_jax's first calls (both option sets: first
   call minus the median of the timed calls), the peer's code generation and gcc, the
   start of its worker pool and its first (untimed) run.
3. `--repeats` rounds, interleaved: (a) `nash_jax.solve` with its defaults, (b)
   `nash_jax.solve(options=SolverOptions(branch_neighbours=0, neighbours=0,
   discretisation_rtol=None))` (the search the peer does, same guesses), (c) the peer(s).
   states/s from the median wall time of each; lane-iterations (Newton iterations of all
   starts, `Equilibria.guess_iterations` summed) per state, and wall time per
   lane-iteration.
4. nash_jax's dense pass (`_solve._dense`: the left-out co-states, trajectories at every
   RK4 step, the full system's residual, the discretisation error estimate), which the
   peer does not do, timed alone on the peer's winners, so that the per-iteration
   comparison can leave it out; it also checks the peer's solutions on the full system.
5. Quality state by state, peer against each: converged counts, the fraction of states
   where each one's lowest `V1 + V2` is within 0.1 % (relative to `max(|best|, 1)`) of the
   lower of the two, and where both found the same equilibrium (sums within 0.1 %) the
   largest relative difference of the sums, the values and the co-states at t0.

Prints a table and writes every figure, the command, the machine and the code measured as
JSON (atomically).
"""

import argparse
import dataclasses
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it

import jax  # noqa: E402  (after nash_jax on purpose)
import _results  # noqa: E402  (benchmarks/_results.py)
from bvp_throughput import REL_TIE, _plain  # noqa: E402  (benchmarks/bvp_throughput.py)

try:
    import casadi as ca
except ImportError:  # pragma: no cover - the benchmark extra
    ca = None

# ---------------------------------------------------------------------------------------
# The peer: the game's BVP in CasADi SX, and the algorithm of nash_jax.solve
# ---------------------------------------------------------------------------------------

N_STATE, N_ACTIVE, N_COSTATE0 = 4, 8, 4
"""State entries, active BVP components and unknown co-states at t0 of the 2-car game."""

ACTIVE = (0, 1, 2, 3, 4, 5, 10, 11)
"""`nash_jax.active_components(intersection())`: the peer's component order."""

GUESS_STEPS = 4
"""RK4 steps per segment of the guesses' state rollout (`constant_control_guess`'s default)."""


@dataclasses.dataclass(frozen=True)
class Params:
    """The game's parameters and the solver's settings, as plain floats."""

    R: float
    L: float
    W: float
    b: float
    gamma: float
    theta: tuple[float, float]
    alpha: float
    vbar: tuple[float, float]
    T: float
    lo: tuple[float, float]
    hi: tuple[float, float]
    tiers: tuple[tuple[tuple[float, float], ...], ...]
    # the solver's settings, always read off a `SolverOptions` (`params_of`)
    segments: int
    steps: int
    search_steps: int
    refine_iterations: int
    max_iterations: int
    round_iterations: int
    max_step: float
    backtracking: tuple[float, ...]
    armijo: float
    tol: float
    min_converged: int
    logistic: str = "shared"  # the penalty's logistic factors: see `_zones`

    @property
    def unknowns(self) -> int:
        return N_COSTATE0 + (self.segments - 1) * N_ACTIVE


def params_of(game, options) -> Params:
    """`Params` of a two-player, per-player-penalty `IntersectionGame` and `SolverOptions`."""
    if game.n_players != 2 or game.penalty != "per_player":
        raise ValueError("the CasADi peer is written for the paper's 2-player game")
    pair = lambda a: tuple(float(v) for v in np.asarray(a))  # noqa: E731
    tiers = tuple(tuple(pair(g) for g in np.asarray(t)) for t in game.guess_controls())
    return Params(
        R=float(game.R), L=float(game.L), W=float(game.W), b=float(game.b),
        gamma=float(game.gamma), theta=pair(game.theta), alpha=float(game.alpha),
        vbar=pair(game.vbar), T=float(game.horizon), lo=pair(game.control_lower),
        hi=pair(game.control_upper), tiers=tiers, segments=options.num_segments,
        steps=options.steps_per_segment, search_steps=options.search_steps,
        refine_iterations=options.refine_iterations, max_iterations=options.max_iterations,
        round_iterations=options.round_iterations, max_step=options.max_step,
        backtracking=tuple(options.backtracking), tol=options.tol,
        armijo=nash_jax.ShootingNewton(rtol=0.0, atol=1.0).armijo,
        min_converged=options.min_converged,
    )  # fmt: skip


def _sigmoid(z):
    return 1.0 / (1.0 + ca.exp(-z))


def _tanh_sigmoid(z):
    return 0.5 * (1 + ca.tanh(0.5 * z))


def _derivatives(p: Params, a, c):
    """`s = a c` and its first two derivatives in `d`, from the logistic factors
    `a = sigma(gamma (d - ...))`, `c = sigma(-gamma (d - ...))` (the logistic's derivative
    as `sigma (1 - sigma)`, as JAX takes it: finite where `exp` overflows)."""
    a1, c1 = p.gamma * a * (1 - a), -p.gamma * c * (1 - c)
    a2, c2 = p.gamma * a1 * (1 - 2 * a), -p.gamma * c1 * (1 - 2 * c)
    return a * c, a1 * c + a * c1, a2 * c + 2 * a1 * c1 + a * c2


def _zones(d, theta, p: Params, smooth=None):
    """The penalty's zone factors of one player's position `d`, each with its first two
    derivatives in `d`: its own `s(d, theta)` and, as the other player's, `s(d, 1)`, with
    `s(d, th) = sigma(gamma (d - R/2 + th W/2)) sigma(-gamma (d - (R+W)/2 - L))`.

    `smooth=None` and `p.logistic == "shared"`: the three logistic factors from one
    exponential, `E = exp(-gamma (d - R/2))`:
    `sigma(gamma (d - R/2 + th W/2)) = 1 / (1 + E e^{-gamma th W/2})` and
    `sigma(-gamma (d - (R+W)/2 - L)) = 1 / (1 + e^{-gamma (W/2 + L)} / E)` (the same values
    to roundoff, and the right limits where `E` overflows or underflows); `"each"`: the
    logistic `1 / (1 + exp(-z))` of each of the three arguments (what nash_jax's compiled
    field computes: 6 exponentials per evaluation). A given `smooth` is the logistic of
    each argument."""
    if smooth is None and p.logistic == "shared":
        E = ca.exp(-p.gamma * (d - p.R / 2))
        a_own = 1.0 / (1.0 + E * float(np.exp(-p.gamma * theta * p.W / 2)))
        a_oth = 1.0 / (1.0 + E * float(np.exp(-p.gamma * p.W / 2)))
        c = 1.0 / (1.0 + float(np.exp(-p.gamma * (p.W / 2 + p.L))) / E)
    else:
        smooth = smooth or _sigmoid
        a_own = smooth(p.gamma * (d - p.R / 2 + theta * p.W / 2))
        a_oth = smooth(p.gamma * (d - p.R / 2 + 1.0 * p.W / 2))
        c = smooth(-p.gamma * (d - (p.R + p.W) / 2 - p.L))
    return _derivatives(p, a_own, c), _derivatives(p, a_oth, c)


def _control(q, lo, hi):
    """`u = argmax H` (one Newton step from the box centre, clipped) and `du/dq` with
    JAX's derivative of the clip (1/2 of each side at a tie with a bound)."""
    mid = 0.5 * (lo + hi)
    raw = mid + (-(q - 2 * mid)) / (-2.0)
    up = ca.fmax(raw, lo)
    u = ca.fmin(up, hi)
    dmax = ca.if_else(raw > lo, 1.0, ca.if_else(raw == lo, 0.5, 0.0))
    dmin = ca.if_else(up < hi, 1.0, ca.if_else(up == hi, 0.5, 0.0))
    return u, 0.5 * dmax * dmin


def field(w, p: Params, jacobian: bool = True, smooth=None):
    """The active BVP vector field `F(w)` (SX, 8), its sparse Jacobian `A` (8 x 8, the
    entries written out; `None` unless `jacobian`), and the players' running losses
    `l_i = u_i^2 + phi_i` (`smooth`: see `_zones`)."""
    d1, v1, d2, v2, p1, q1, p2, q2 = (w[i] for i in range(N_ACTIVE))
    u1, du1 = _control(q1, p.lo[0], p.hi[0])
    u2, du2 = _control(q2, p.lo[1], p.hi[1])
    (s1, s1d, s1dd), (o1, o1d, _) = _zones(d1, p.theta[0], p, smooth)
    (s2, s2d, s2dd), (o2, o2d, _) = _zones(d2, p.theta[1], p, smooth)
    # lambda_i[d_i]' = -dH_i/dd_i = dphi_i/dd_i, phi_1 = b s(d1, th1) s(d2, 1);
    # lambda_i[v_i]' = -dH_i/dv_i = -lambda_i[d_i]
    F = ca.vertcat(v1, u1, v2, u2, p.b * s1d * o2, -p1, p.b * s2d * o1, -p2)
    losses = ca.vertcat(u1**2 + p.b * s1 * o2, u2**2 + p.b * s2 * o1)
    if not jacobian:
        return F, None, losses
    A = ca.SX(N_ACTIVE, N_ACTIVE)
    A[0, 1] = 1.0
    A[1, 5] = du1
    A[2, 3] = 1.0
    A[3, 7] = du2
    A[4, 0] = p.b * s1dd * o2
    A[4, 2] = p.b * s1d * o2d
    A[5, 4] = -1.0
    A[6, 0] = p.b * s2d * o1d
    A[6, 2] = p.b * s2dd * o1
    A[7, 6] = -1.0
    return F, A, losses


def _rk4(y0, increments):
    """One classical RK4 step as nash_jax.RK4 writes it (`k = F(y) dt`, then
    `y0 + (k1 + 2 k2 + 2 k3 + k4) / 6`) on a tuple of SX matrices; `increments(y)` gives
    the `k` of a stage."""
    axpy = lambda a, k: tuple(yi + a * ki for yi, ki in zip(y0, k))  # noqa: E731
    k1 = increments(y0)
    k2 = increments(axpy(0.5, k1))
    k3 = increments(axpy(0.5, k2))
    k4 = increments(axpy(1.0, k3))
    # `/ 6` as a product with 1/6, as XLA compiles nash_jax's (a division is far slower)
    return tuple(y + (a + 2 * b + 2 * c + d) * (1 / 6) for y, a, b, c, d in zip(y0, k1, k2, k3, k4))


SX_OPTIONS = {"cse": True}
"""Options of the SX functions: common subexpressions eliminated."""


def segment_functions(p: Params, steps: int, jacobian: str = "variational"):
    """SX functions of one segment of `steps` RK4 steps, `(w, h) -> ...`: the flow and its
    Jacobian (`jacobian`: "variational", RK4 on `(w, J)' = (F, A J)` from `J = I`, the
    sparse `A` scaled by the step before the product, `(A dt) J`; "ad", CasADi's AD of
    the unrolled RK4 flow, with the logistic as `(1 + tanh(z/2))/2` so that its derivative
    stays finite), the flow alone, and the flow with the running losses integrated as
    quadrature states."""
    w, h = ca.SX.sym("w", N_ACTIVE), ca.SX.sym("h")
    dt = h / steps

    if jacobian == "variational":
        def var_increments(y):
            F, A, _ = field(y[0], p)
            return F * dt, ca.mtimes(A * dt, y[1])

        y = (w, ca.SX.eye(N_ACTIVE))
        for _ in range(steps):
            y = _rk4(y, var_increments)
    elif jacobian == "ad":
        y = (w,)
        for _ in range(steps):
            y = _rk4(y, lambda y: (field(y[0], p, False, _tanh_sigmoid)[0] * dt,))
        y = (y[0], ca.jacobian(y[0], w))
    else:
        raise ValueError(f"unknown jacobian {jacobian!r}")
    jac = ca.Function(f"segjac{steps}", [w, h], [y[0], ca.densify(y[1])], SX_OPTIONS)

    y = (w,)
    for _ in range(steps):
        y = _rk4(y, lambda y: (field(y[0], p, False)[0] * dt,))
    flow = ca.Function(f"segflow{steps}", [w, h], [y[0]], SX_OPTIONS)

    def cost_increments(y):
        F, _, losses = field(y[0], p, False)
        return F * dt, losses * dt

    y = (w, ca.SX.zeros(2))
    for _ in range(steps):
        y = _rk4(y, cost_increments)
    cost = ca.Function(f"segcost{steps}", [w, h], list(y), SX_OPTIONS)
    return jac, flow, cost


def _max_abs(entries):
    """Max-abs of SX entries (an `fmax` chain, which passes over a NaN: the sum of squares
    beside it is NaN then, and the driver reads that as a non-finite residual)."""
    out = ca.fabs(entries[0])
    for e in entries[1:]:
        out = ca.fmax(out, ca.fabs(e))
    return out


def _residual_parts(p: Params, ends, zs):
    """Continuity defects (8 x M-1) and terminal defect (4) from the segment ends and node
    states (SX, 8 x M each): `lambda(T) + grad g(x(T))` on the active co-states."""
    defects = ends[:, : p.segments - 1] - zs[:, 1:]
    e = ends[:, p.segments - 1]
    terminal = ca.vertcat(
        e[4] - p.alpha, e[5] - (-(2 * (e[1] - p.vbar[0]))),
        e[6] - p.alpha, e[7] - (-(2 * (e[3] - p.vbar[1]))),
    )  # fmt: skip
    return defects, terminal


TERMINAL_JACOBIAN = np.array(
    [[0, 0, 0, 0, 1, 0, 0, 0], [0, 2, 0, 0, 0, 1, 0, 0],
     [0, 0, 0, 0, 0, 0, 1, 0], [0, 0, 0, 2, 0, 0, 0, 1]], dtype=float,
)  # fmt: skip
"""d(terminal defect)/d(segment end): constant (the terminal loss is quadratic)."""


def _lu_solve(K, rhs):
    """`K^{-1} rhs` for a small SX matrix: LU with partial pivoting (LAPACK's choice: the
    first entry of largest magnitude), written out."""
    n = K.shape[0]
    A = [[K[i, j] for j in range(n)] for i in range(n)]
    b = [rhs[i] for i in range(n)]
    for k in range(n - 1):
        piv, best = ca.SX(k), ca.fabs(A[k][k])
        for i in range(k + 1, n):
            take = ca.fabs(A[i][k]) > best
            piv = ca.if_else(take, i, piv)
            best = ca.if_else(take, ca.fabs(A[i][k]), best)
        row_k = [A[k][j] for j in range(n)] + [b[k]]
        rows = [[A[i][j] for j in range(n)] + [b[i]] for i in range(n)]
        new_k = list(row_k)
        for i in range(k + 1, n):
            is_i = piv == i
            new_k = [ca.if_else(is_i, rows[i][j], new_k[j]) for j in range(n + 1)]
            rows[i] = [ca.if_else(is_i, row_k[j], rows[i][j]) for j in range(n + 1)]
        rows[k] = new_k
        for i in range(k + 1, n):
            f = rows[i][k] / rows[k][k]
            rows[i] = [rows[i][j] - f * rows[k][j] if j > k else (0 if j == k else rows[i][j])
                       for j in range(n + 1)]  # fmt: skip
        A = [r[:n] for r in rows]
        b = [r[n] for r in rows]
    x = [None] * n
    for i in reversed(range(n)):
        s = b[i]
        for j in range(i + 1, n):
            s = s - A[i][j] * x[j]
        x[i] = s / A[i][i]
    return ca.vertcat(*x)


def condense_function(p: Params):
    """SX `(ends 8xM, jacs 8x8M, zs 8xM) -> (dy, residual, merit, size)`: the condensed
    Newton correction (`ShootingLinearisation`), the max-abs residual, the sum of squared
    residuals and the max-abs of the correction."""
    M, a, q = p.segments, N_ACTIVE, N_COSTATE0
    ends, jacs, zs = ca.SX.sym("ends", a, M), ca.SX.sym("jacs", a, a * M), ca.SX.sym("zs", a, M)
    defects, terminal = _residual_parts(p, ends, zs)
    G = [jacs[:, a * j: a * (j + 1)] for j in range(M)]
    S = ca.SX(a, q)  # dz_0 = S_0 da: the co-states at t0 are the unknowns there
    for i in range(q):
        S[N_STATE + i, i] = 1.0
    s = ca.SX.zeros(a)
    Ss, ss = [], []
    for j in range(M - 1):
        S = ca.mtimes(G[j], S)
        s = ca.mtimes(G[j], s) + defects[:, j]
        Ss.append(S)
        ss.append(s)
    C = ca.SX(ca.DM(TERMINAL_JACOBIAN))
    K = ca.mtimes(C, ca.mtimes(G[M - 1], S))
    k = terminal + ca.mtimes(C, ca.mtimes(G[M - 1], s))
    da = _lu_solve(K, -k)
    dnodes = [ca.mtimes(Sj, da) + sj for Sj, sj in zip(Ss, ss)]
    dy = ca.vertcat(da, *dnodes)
    entries = ca.vertcat(ca.vec(defects), terminal)
    residual = _max_abs([entries[i] for i in range(entries.numel())])
    merit = ca.sumsqr(entries)
    size = _max_abs([dy[i] for i in range(dy.numel())])
    return ca.Function("condense", [ends, jacs, zs], [dy, residual, merit, size], SX_OPTIONS)


def merit_function(p: Params):
    """SX `(ends, zs) -> (residual, merit)`."""
    M, a = p.segments, N_ACTIVE
    ends, zs = ca.SX.sym("ends", a, M), ca.SX.sym("zs", a, M)
    defects, terminal = _residual_parts(p, ends, zs)
    entries = ca.vertcat(ca.vec(defects), terminal)
    return ca.Function("merit", [ends, zs], [_max_abs([entries[i] for i in range(entries.numel())]),
                                            ca.sumsqr(entries)], SX_OPTIONS)  # fmt: skip


def values_function(p: Params):
    """SX `(ends, costs 2xM, zs) -> (values 2, residual, merit)`: each player's running
    losses summed over the segments plus `g_i(x(T))`."""
    M, a = p.segments, N_ACTIVE
    ends, costs, zs = ca.SX.sym("ends", a, M), ca.SX.sym("costs", 2, M), ca.SX.sym("zs", a, M)
    defects, terminal = _residual_parts(p, ends, zs)
    entries = ca.vertcat(ca.vec(defects), terminal)
    e = ends[:, M - 1]
    g = ca.vertcat(-p.alpha * e[0] + (e[1] - p.vbar[0]) ** 2,
                   -p.alpha * e[2] + (e[3] - p.vbar[1]) ** 2)  # fmt: skip
    values = ca.sum2(costs) + g
    return ca.Function("values", [ends, costs, zs], [
        values, _max_abs([entries[i] for i in range(entries.numel())]), ca.sumsqr(entries)],
        SX_OPTIONS)


def lane_functions(p: Params, jacobian: str = "variational") -> dict[str, Any]:
    """The per-lane MX functions: `iterate{S}` (one globalised Newton iteration on S steps
    per segment) and `evaluate{S}` (the search's roots on S steps refined on `p.steps`, then
    values and residual on `p.steps`), for S = `p.search_steps` and `p.steps`.

    `iterate{S}(x0 4, y U, h) -> (y_new U, residual, merit, trial)`: the correction at `y`
    and the step `y + L dy`, `L` the first of the backtracking lengths that passes the
    Armijo test (each trial computed only when the longer ones failed: a chain of
    `Function.if_else` switches), `trial` its index. `residual` and `merit` are those at
    `y` (convergence is tested there, as ShootingNewton does).
    `evaluate{S}(x0, y, h) -> (y_out, values 2, residual, merit)`."""
    M, a, U = p.segments, N_ACTIVE, p.unknowns
    x0, y, h = ca.MX.sym("x0", N_STATE), ca.MX.sym("y", U), ca.MX.sym("h")

    def nodes(y):
        return ca.horzcat(ca.vertcat(x0, y[:N_COSTATE0]), ca.reshape(y[N_COSTATE0:], a, M - 1))

    condense, merit = condense_function(p), merit_function(p)
    segs = {}
    for S in sorted({p.search_steps, p.steps}):
        jac, flow, cost = segment_functions(p, S, jacobian)
        # the segments of a lane: h is the same for all (not mapped)
        segs[S] = tuple(f.map(f"{f.name()}_m", "serial", M, [1], []) for f in (jac, flow, cost))

    def correction(S):
        zs = nodes(y)
        ends, jacs = segs[S][0](zs, h)
        dy, res, mer, size = condense(ends, jacs, zs)
        return ca.Function(f"correction{S}", [x0, y, h], [dy, res, mer, size])

    def sweep(S):
        zs = nodes(y)
        res, mer = merit(segs[S][1](zs, h), zs)
        return ca.Function(f"sweep{S}", [x0, y, h], [res, mer])

    out = {}
    values = values_function(p)
    for S in sorted({p.search_steps, p.steps}):
        corr, swp = correction(S), sweep(S)
        dy, scale, m0 = ca.MX.sym("dy", U), ca.MX.sym("scale"), ca.MX.sym("merit")
        args = [x0, y, h, dy, scale, m0]
        last = len(p.backtracking) - 1
        chain = ca.Function(f"take{S}_{last}", args, [scale * p.backtracking[last], ca.MX(last)])
        for k in reversed(range(last)):
            L = scale * p.backtracking[k]
            take = ca.Function(f"take{S}_{k}", args, [L, ca.MX(k)])
            switch = ca.Function.if_else(f"switch{S}_{k}", take, chain)
            _, mt = swp(x0, y + L * dy, h)
            mt = ca.if_else(mt <= np.inf, mt, np.inf)  # NaN: as inf (ShootingNewton.accepts)
            ok = mt <= (1.0 - 2 * p.armijo * L) * m0
            chain = ca.Function(f"trial{S}_{k}", args, switch(ok, *args))
        d, res, mer, size = corr(x0, y, h)
        sc = ca.fmin(1.0, p.max_step / size)
        L, trial = chain(x0, y, h, d, sc, mer)
        out[f"iterate{S}"] = ca.Function(f"iterate{S}", [x0, y, h], [y + L * d, res, mer, trial])

        # evaluate: refine the lanes the search (on S steps) solved, then measure on p.steps
        fine = correction(p.steps)
        yr = y
        for _ in range(p.refine_iterations):
            yr = yr + fine(x0, yr, h)[0]
        refine = ca.Function(f"refine{S}", [x0, y, h], [yr])
        keep = ca.Function(f"keep{S}", [x0, y, h], [y])
        pick = ca.Function.if_else(f"pick{S}", refine, keep)
        r_search, m_search = swp(x0, y, h)
        found = ca.logic_and(r_search < p.tol, m_search <= np.inf)
        y_out = pick(found, x0, y, h)
        zs = nodes(y_out)
        ends, costs = segs[p.steps][2](zs, h)
        v, res10, mer10 = values(ends, costs, zs)
        out[f"evaluate{S}"] = ca.Function(f"evaluate{S}", [x0, y, h], [y_out, v, res10, mer10])
    return out


MAP_SIZES = (64, 32, 16, 8, 4, 2, 1)
"""Lane counts of the compiled maps: any count of live lanes is a sum of them."""


def build(p: Params, jacobian: str, build_dir: Path) -> tuple[Path, dict[str, float]]:
    """Generate C for every lane function and its maps, compile it (gcc -O3 -march=native)
    into a shared library in `build_dir`. Returns its path and the seconds of each part."""
    t = time.perf_counter()
    fns = lane_functions(p, jacobian)
    t_build = time.perf_counter() - t
    t = time.perf_counter()
    cg = ca.CodeGenerator("casadi_peer.c", {"with_header": False})
    for name, f in fns.items():
        cg.add(f)
        for n in MAP_SIZES:
            cg.add(f.map(f"{name}_x{n}", "serial", n, [], []))
    cg.generate(str(build_dir) + os.sep)
    t_gen = time.perf_counter() - t
    t = time.perf_counter()
    src, lib = build_dir / "casadi_peer.c", build_dir / "casadi_peer.so"
    subprocess.run(["gcc", "-O3", "-march=native", "-shared", "-fPIC", str(src), "-o", str(lib),
                    "-lm"], check=True)  # fmt: skip
    t_gcc = time.perf_counter() - t
    return lib, {"build_functions_seconds": t_build, "codegen_seconds": t_gen,
                 "gcc_seconds": t_gcc, "c_source_bytes": src.stat().st_size}  # fmt: skip


class Kernels:
    """The compiled lane functions of one process, called through `Function.buffer` on
    packed numpy arrays: `run(name, x0, y, h)` over any number of lanes."""

    def __init__(self, lib: Path, p: Params):
        self.p = p
        self.calls: dict[tuple[str, int], tuple] = {}
        self.names = [f"{k}{s}" for k in ("iterate", "evaluate")
                      for s in sorted({p.search_steps, p.steps})]  # fmt: skip
        U = p.unknowns
        for name in self.names:
            for n in MAP_SIZES:
                f = ca.external(f"{name}_x{n}", str(lib))
                buf, trigger = f.buffer()
                ins = [np.zeros((n, N_STATE)), np.zeros((n, U)), np.zeros((n, 1))]
                width = (U, 1, 1, 1) if name.startswith("iterate") else (U, 2, 1, 1)
                outs = [np.zeros((n, w)) for w in width]
                for i, a in enumerate(ins):
                    buf.set_arg(i, memoryview(a))
                for i, a in enumerate(outs):
                    buf.set_res(i, memoryview(a))
                self.calls[name, n] = (buf, trigger, ins, outs)
        self.seconds = {name: 0.0 for name in self.names}
        self.trials = np.zeros(len(p.backtracking), np.int64)  # steps taken per trial index

    def run(self, name: str, x0, y, h) -> list[np.ndarray]:
        """`name` on lanes `(x0 (L, 4), y (L, U), h (L,))`: its outputs, `(L, width)` each."""
        t = time.perf_counter()
        L = x0.shape[0]
        width = [o.shape[1] for o in self.calls[name, 1][3]]
        results = [np.empty((L, w)) for w in width]
        start = 0
        while start < L:
            n = next(m for m in MAP_SIZES if m <= L - start)
            _, trigger, ins, outs = self.calls[name, n]
            sl = slice(start, start + n)
            ins[0][:] = x0[sl]
            ins[1][:] = y[sl]
            ins[2][:, 0] = h[sl]
            trigger()
            for r, o in zip(results, outs):
                r[sl] = o
            start += n
        self.seconds[name] += time.perf_counter() - t
        return results


CONVERGED, MAX_ITERATIONS, DIVERGED, UNREFINED, NOT_RUN = (
    int(nash_jax.GuessStatus.CONVERGED), int(nash_jax.GuessStatus.MAX_ITERATIONS),
    int(nash_jax.GuessStatus.DIVERGED), int(nash_jax.GuessStatus.UNREFINED),
    int(nash_jax.GuessStatus.NOT_RUN),
)  # fmt: skip


def guesses(p: Params, x0: np.ndarray, t0: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """`constant_control_guess` on the active components, per lane `(L, U)`: the state
    rolled out by RK4 under the (clipped) control, `GUESS_STEPS` steps per segment; every
    node's co-states those for which the control law returns that control."""
    lo, hi = np.asarray(p.lo), np.asarray(p.hi)
    u = np.clip(controls, lo, hi)  # (L, 2)
    steps = p.segments * GUESS_STEPS
    dt = ((p.T - t0) / steps)[:, None]

    def f(x):
        return np.stack([x[:, 1], u[:, 0], x[:, 3], u[:, 1]], axis=1)

    x = x0.copy()
    xs = [x]
    for _ in range(steps):
        k1 = f(x) * dt
        k2 = f(x + 0.5 * k1) * dt
        k3 = f(x + 0.5 * k2) * dt
        k4 = f(x + 1.0 * k3) * dt
        x = x + (k1 + 2 * k2 + 2 * k3 + k4) / 6
        xs.append(x)
    xs = np.stack(xs, axis=1)  # (L, steps + 1, 4)
    nodes_x, x_end = xs[:, :-1:GUESS_STEPS], xs[:, -1]
    # terminal co-states -grad g_i, corrected along df/du_i (= e_{v_i}) so that
    # dH_i/du_i = 0: lambda_i[v_i] = 2 u_i, lambda_i[d_i] = alpha
    lam_v_end = -(2 * (x_end[:, [1, 3]] - np.asarray(p.vbar)))
    lam_v = lam_v_end + (2 * u - lam_v_end)
    costates = np.stack([np.full(len(u), p.alpha), lam_v[:, 0], np.full(len(u), p.alpha),
                         lam_v[:, 1]], axis=1)  # fmt: skip
    M = p.segments
    nodes = np.concatenate([nodes_x[:, 1:], np.repeat(costates[:, None], M - 1, axis=1)], axis=2)
    return np.concatenate([costates, nodes.reshape(len(u), -1)], axis=1)


def search(kern: Kernels, S: int, x0, h, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The globalised Newton search on `S` steps per segment from `y` on every lane, as
    nash_jax's rounds run it (stall rule off): up to `max_iterations` iterations per lane,
    a lane leaving once its residual at the start of an iteration is below `tol`
    (CONVERGED, that iteration's step taken), non-finite (DIVERGED), or out of iterations.
    A lane whose unknowns are not finite at the start of a round of `round_iterations`
    stops there without a step (DIVERGED), as in nash_jax. Returns `(y, iterations, status)`."""
    p = kern.p
    y = y.copy()
    its = np.zeros(len(y), np.int64)
    status = np.full(len(y), MAX_ITERATIONS, np.int8)
    live = np.arange(len(y))
    while live.size:
        at_round = its[live] % p.round_iterations == 0
        if at_round.any():
            bad = at_round & ~np.all(np.isfinite(y[live]), axis=1)
            status[live[bad]] = DIVERGED
            live = live[~bad]
            if not live.size:
                break
        y_new, res, merit, trial = kern.run(f"iterate{S}", x0[live], y[live], h[live])
        res, merit = res[:, 0], merit[:, 0]
        np.add.at(kern.trials, trial[:, 0].astype(np.int64), 1)
        y[live] = y_new
        its[live] += 1
        converged = res < p.tol
        diverged = ~np.isfinite(res) | np.isnan(merit)
        status[live[converged]] = CONVERGED
        status[live[diverged]] = DIVERGED
        live = live[~(converged | diverged | (its[live] >= p.max_iterations))]
    return y, its, status


def evaluate(kern: Kernels, S: int, x0, h, y, status):
    """The search's lanes refined and measured on `p.steps` (`evaluate{S}`): unknowns,
    values, residual (inf where not finite), converged, and the status with UNREFINED
    for a lane the search solved whose refinement failed."""
    p = kern.p
    y, values, res, merit = kern.run(f"evaluate{S}", x0, y, h)
    res = np.where(np.isfinite(res[:, 0]) & ~np.isnan(merit[:, 0]), res[:, 0], np.inf)
    ok = (res < p.tol) & np.all(np.isfinite(values), axis=1)
    status = np.where(ok, CONVERGED, np.where(status == CONVERGED, UNREFINED, status))
    return y, values, res, ok, status


def solve_states(kern: Kernels, x0: np.ndarray, t0: float = 0.0) -> dict[str, np.ndarray]:
    """The peer's `solve` of states `x0 (N, 4)` at `t0`: the guess tiers (a later one for
    the states with fewer than `min_converged` converged starts), each lane searched,
    refined, and searched again on the returned grid where the refinement failed; per
    state the converged start with the lowest `V1 + V2`."""
    p = kern.p
    N = x0.shape[0]
    tiers = [np.asarray(t, float) for t in p.tiers]
    G = sum(len(t) for t in tiers)
    t0 = np.full(N, float(t0))
    h_state = (p.T - t0) / p.segments
    values = np.full((N, G, 2), np.nan)
    ok = np.zeros((N, G), bool)
    its = np.zeros((N, G), np.int64)
    status = np.full((N, G), NOT_RUN, np.int8)
    unknowns = np.full((N, G, p.unknowns), np.nan)
    first = 0
    for tier in tiers:
        cols = np.arange(first, first + len(tier))
        first += len(tier)
        todo = np.flatnonzero(ok.sum(axis=1) < p.min_converged)
        if todo.size == 0:
            break
        rows = np.repeat(todo, len(tier))
        c = np.tile(cols, todo.size)
        lx0, lh = x0[rows], h_state[rows]
        y0 = guesses(p, lx0, t0[rows], np.tile(tier, (todo.size, 1)))
        y, it, st = search(kern, p.search_steps, lx0, lh, y0)
        y, v, r, good, st = evaluate(kern, p.search_steps, lx0, lh, y, st)
        again = np.flatnonzero(st == UNREFINED)
        if again.size and p.search_steps < p.steps:
            y2, it2, st2 = search(kern, p.steps, lx0[again], lh[again], y[again])
            y2, v2, r2, good2, st2 = evaluate(kern, p.steps, lx0[again], lh[again], y2, st2)
            y[again], v[again], good[again], st[again] = y2, v2, good2, st2
            it[again] += it2
        values[rows, c], ok[rows, c], its[rows, c], status[rows, c] = v, good, it, st
        unknowns[rows, c] = y
    totals = np.where(ok, values.sum(-1), np.inf)
    best = np.argmin(totals, axis=1)
    converged = np.isfinite(totals[np.arange(N), best])
    pick = lambda a: np.where(  # noqa: E731
        converged.reshape((-1,) + (1,) * (a.ndim - 2)), a[np.arange(N), best], np.nan)
    y_best = pick(unknowns)
    return {
        "converged": converged, "guess": best, "values": pick(values),
        "costates0": y_best[:, :N_COSTATE0], "unknowns": y_best, "guess_iterations": its,
        "guess_status": status, "guess_converged": ok,
    }  # fmt: skip


# --- worker processes ------------------------------------------------------------------

_KERNELS: Kernels | None = None


def _worker_init(lib: str, p: Params) -> None:
    global _KERNELS
    _KERNELS = Kernels(Path(lib), p)


def _worker_solve(task):
    index, x0 = task
    before, trials = dict(_KERNELS.seconds), _KERNELS.trials.copy()
    t = time.perf_counter()
    out = solve_states(_KERNELS, x0)
    out["seconds"] = time.perf_counter() - t
    out["kernel_seconds"] = {k: v - before[k] for k, v in _KERNELS.seconds.items()}
    out["trials"] = (_KERNELS.trials - trials).tolist()
    out["pid"] = os.getpid()
    return index, out


def _worker_ping(_):
    time.sleep(0.05)  # long enough that every worker takes one
    return os.getpid()


def time_segment_functions(p: Params, build_dir: Path, repeats: int = 7) -> dict[str, float]:
    """Microseconds per call of one segment on the search grid, compiled as the peer is
    (best of `repeats` x 2000 calls): the flow and its Jacobian each way
    (`segment_functions`: "variational" and "ad"), and the flow alone, each with the
    penalty's logistic factors both ways (`Params.logistic`, `_zones`)."""
    names = {}
    cg = ca.CodeGenerator("segment_timing.c", {"with_header": False})
    for logistic in ("shared", "each"):
        q = dataclasses.replace(p, logistic=logistic)
        for mode in ("variational", "ad"):
            if mode == "ad" and logistic == "each":
                continue  # the AD form has its own logistic (tanh)
            f = segment_functions(q, q.search_steps, mode)[0]
            names[f"jacobian_{mode}" + ("" if mode == "ad" else f"_logistic_{logistic}")] = f
        names[f"flow_logistic_{logistic}"] = segment_functions(q, q.search_steps)[1]
    for key, f in list(names.items()):
        names[key] = ca.Function(key, f.sx_in(), f.call(f.sx_in()))
        cg.add(names[key])
    cg.generate(str(build_dir) + os.sep)
    src, lib = build_dir / "segment_timing.c", build_dir / "segment_timing.so"
    subprocess.run(["gcc", "-O3", "-march=native", "-shared", "-fPIC", str(src), "-o", str(lib),
                    "-lm"], check=True)  # fmt: skip
    w = np.array([30.0, 20.0, 33.0, 21.0, 1.0, 2.0, 3.0, 4.0])
    h = np.array([(p.T - 0.0) / p.segments])
    out = {}
    for key in names:
        f = ca.external(key, str(lib))
        buf, trigger = f.buffer()
        buf.set_arg(0, memoryview(w))
        buf.set_arg(1, memoryview(h))
        res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i, r in enumerate(res):
            buf.set_res(i, memoryview(r))
        best = np.inf
        for _ in range(repeats):
            t = time.perf_counter()
            for _ in range(2000):
                trigger()
            best = min(best, (time.perf_counter() - t) / 2000)
        out[key] = best * 1e6
    return out


class Peer:
    """The compiled peer and its pool of worker processes (one per core): `solve(X)`."""

    def __init__(self, p: Params, jacobian: str, processes: int, chunk: int, build_dir: Path):
        self.p, self.processes, self.chunk, self.jacobian = p, processes, chunk, jacobian
        self.lib, self.build_seconds = build(p, jacobian, build_dir)
        t = time.perf_counter()
        # spawn: the parent runs JAX's threads, which `fork` would copy mid-flight
        ctx = mp.get_context("spawn")
        self.pool = ctx.Pool(processes, initializer=_worker_init, initargs=(str(self.lib), p))
        pids: set[int] = set()
        while len(pids) < processes:  # every worker started and its library loaded
            pids |= set(self.pool.map(_worker_ping, range(2 * processes), chunksize=1))
        self.pool_seconds = time.perf_counter() - t

    def solve(self, X: np.ndarray) -> dict[str, Any]:
        """Every state of `X` (t0 = 0), in chunks of `chunk` states dealt to the workers as
        they free up; per-state arrays in the order of `X`, and per worker its busy seconds
        and its seconds in each kernel."""
        tasks = [(i, X[i: i + self.chunk]) for i in range(0, X.shape[0], self.chunk)]
        parts = dict(self.pool.imap_unordered(_worker_solve, tasks, chunksize=1))
        first = parts[0]
        keys = [k for k in first if isinstance(first[k], np.ndarray)]
        out: dict[str, Any] = {k: np.concatenate([parts[i][k] for i, _ in tasks]) for k in keys}
        busy: dict[int, float] = {}
        kernel: dict[str, float] = {}
        trials = np.zeros(len(self.p.backtracking), np.int64)
        for part in parts.values():
            trials += part["trials"]
            busy[part["pid"]] = busy.get(part["pid"], 0.0) + part["seconds"]
            for k, v in part["kernel_seconds"].items():
                kernel[k] = kernel.get(k, 0.0) + v
        out["worker_busy_seconds"] = sorted(busy.values())
        out["kernel_seconds"] = kernel
        out["trial_taken"] = trials
        return out

    def close(self):
        self.pool.close()
        self.pool.join()


# ---------------------------------------------------------------------------------------
# The benchmark: the peer checked against nash_jax, then both timed on the same states
# ---------------------------------------------------------------------------------------


def _rel(a, b) -> float:
    """Largest `|a - b| / max(|b|, 1)`."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1.0)))


def check_against_nash_jax(p: Params, kern: Kernels, game, options, points: int = 8) -> dict:
    """The peer's pieces against nash_jax's own at a few points (JAX outside the peer):
    the field and its Jacobian (`pmp_vector_field`, `jax.jacfwd`; also with the controls
    at their bounds, where the clip's derivative is JAX's 1/2), the segment flow and
    Jacobian on both grids (`segment_flow_and_jacobian`), the guesses (`_initial_unknowns`)
    and one compiled Newton iteration (`MultipleShooting.newton_correction`, then
    `ShootingNewton`'s trials) near the guesses. Largest relative differences."""
    import jax.numpy as jnp
    from nash_jax._solver._integrate import segment_flow_and_jacobian
    from nash_jax._solver._shooting import ShootingUnknowns
    from nash_jax._solver._solve import _initial_unknowns

    rng = np.random.default_rng(0)
    active = nash_jax.active_components(game)
    sparsity = nash_jax.jacobian_sparsity(game, active)
    idx = jnp.asarray(active)

    def nj_field(w):
        z = jnp.zeros(N_STATE * 3).at[idx].set(w)
        dx, dlam = nash_jax.pmp_vector_field(game, z[:N_STATE], z[N_STATE:].reshape(2, N_STATE))
        return jnp.concatenate([dx, dlam.reshape(-1)])[idx]

    w_sym = ca.SX.sym("w", N_ACTIVE)
    F, A, _ = field(w_sym, p)
    peer_field = ca.Function("peer_field", [w_sym], [F, ca.densify(A)])
    W = np.column_stack([rng.uniform(20, 50, points), rng.uniform(15, 25, points),
                         rng.uniform(20, 50, points), rng.uniform(15, 25, points),
                         rng.normal(0, 10, (points, 4))])  # fmt: skip
    W_bounds = W[:2].copy()
    W_bounds[:, [5, 7]] = [[-10.0, 20.0], [20.0, -10.0]]  # u at its lower / upper bound
    out: dict[str, Any] = {"field": 0.0, "field_jacobian": 0.0}
    for w in np.concatenate([W, W_bounds]):
        Fc, Ac = (np.asarray(a) for a in peer_field(w))
        out["field"] = max(out["field"], _rel(Fc.ravel(), nj_field(jnp.asarray(w))))
        Aj = np.asarray(jax.jacfwd(nj_field)(jnp.asarray(w)))
        out["field_jacobian"] = max(out["field_jacobian"],
                                    float(np.max(np.abs(Ac - Aj)) / max(np.max(np.abs(Aj)), 1.0)))  # fmt: skip
    h = (p.T - 0.0) / p.segments
    for S in sorted({p.search_steps, p.steps}):
        jac = segment_functions(p, S, "variational")[0]
        worst_end = worst_jac = 0.0
        for w in W:
            end, J = (np.asarray(a) for a in jac(w, h))
            e_nj, J_nj = segment_flow_and_jacobian(game, jnp.asarray(w), jnp.asarray(h), S,
                                                   active, sparsity)  # fmt: skip
            worst_end = max(worst_end, _rel(end.ravel(), e_nj))
            worst_jac = max(worst_jac, float(np.max(np.abs(J - np.asarray(J_nj)))
                                             / np.max(np.abs(np.asarray(J_nj)))))  # fmt: skip
        out[f"segment_flow_{S}_steps"], out[f"segment_jacobian_{S}_steps"] = worst_end, worst_jac

    X = nash_jax.latin_hypercube(game, 4, seed=1)
    controls = np.concatenate([np.asarray(t) for t in p.tiers])[:4]
    t0 = np.zeros(len(X))
    y_nj = _initial_unknowns(game, options, active, None, jnp.asarray(X), jnp.asarray(t0),
                             jnp.asarray(controls))  # fmt: skip
    y_nj = np.concatenate([np.asarray(y_nj.costates0), np.asarray(y_nj.nodes).reshape(len(X), -1)], 1)
    y_peer = guesses(p, X, t0, controls)
    out["guesses"] = _rel(y_peer, y_nj)
    newton = options.newton()
    worst_step, same_trial = 0.0, 0
    for S in sorted({p.search_steps, p.steps}):
        shooting = options.shooting(game, active, "variational", search=S < p.steps,
                                    sparsity=sparsity)  # fmt: skip
        y = y_peer + rng.normal(0, 0.1, y_peer.shape)
        y_new, _, _, trial = kern.run(f"iterate{S}", X, y, np.full(len(X), h))
        for i in range(len(X)):
            u = ShootingUnknowns(jnp.asarray(y[i, :N_COSTATE0]),
                                 jnp.asarray(y[i, N_COSTATE0:].reshape(p.segments - 1, N_ACTIVE)))  # fmt: skip
            args = (jnp.asarray(X[i]), jnp.asarray(0.0))
            dy, _, merit = shooting.newton_correction(u, args)
            _, lengths = newton.trial_lengths(dy)
            k = next((j for j in range(len(p.backtracking) - 1)
                      if newton.accepts(shooting, u, dy, lengths[j], merit, args)),
                     len(p.backtracking) - 1)  # fmt: skip
            step = float(lengths[k]) * np.concatenate([np.asarray(dy.costates0), np.asarray(dy.nodes).ravel()])
            worst_step = max(worst_step, float(np.max(np.abs(y_new[i] - y[i] - step))
                                               / np.max(np.abs(step))))  # fmt: skip
            same_trial += int(trial[i, 0]) == k
    out["newton_step"] = worst_step
    out["same_backtracking_trial"] = f"{same_trial} of {2 * len(X)}"
    return out


def time_nash_jax_dense(game, options, X, unknowns, repeats: int) -> dict[str, Any]:
    """nash_jax's dense pass (`_solve._dense`, the last stage of `solve`: the left-out
    co-states, the trajectories at every RK4 step, the full system's residual, the
    discretisation error estimate), which the peer does not do, timed alone on the peer's
    winners as `solve` runs it (same batches; median of `repeats` after a compiling call),
    and the full system's residual of the peer's solutions there. Private API: any error
    is reported, not raised."""
    try:
        from nash_jax._solver import _solve
        from nash_jax._solver._shooting import ShootingUnknowns
        from nash_jax._x64 import float64_game

        g = float64_game(game)
        active = nash_jax.active_components(g)
        mesh = _solve.device_mesh()
        N = X.shape[0]
        slots = _solve._round_up(_solve._bucket(N * len(game.guess_controls()[0]), 512), mesh)
        size = _solve._round_up(min(slots, _solve._bucket(N, 512)), mesh)
        ok = np.all(np.isfinite(unknowns), axis=1)
        rows = np.flatnonzero(ok)
        y = ShootingUnknowns(unknowns[rows, :N_COSTATE0],
                             unknowns[rows, N_COSTATE0:].reshape(rows.size, -1, N_ACTIVE))  # fmt: skip

        def run():
            t = time.perf_counter()
            out = _solve._map_batches(
                lambda a, b, c: _solve._dense(g, options, active, mesh, a, b, c), size, mesh,
                X[rows], np.zeros(rows.size), y,
            )  # fmt: skip
            return time.perf_counter() - t, out

        run()
        times, out = [], None
        for _ in range(repeats):
            seconds, out = run()
            times.append(seconds)
        residual = np.asarray(out[5])
        return {"states": int(rows.size), "seconds": times,
                "median_seconds": float(np.median(times)),
                "peer_solutions_full_system_residual_max": float(residual.max()),
                "peer_solutions_full_system_converged": int((residual < options.tol).sum())}  # fmt: skip
    except Exception as e:  # noqa: BLE001 - a private API may have moved
        return {"error": repr(e)}


def _args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=512, help="states (512)")
    p.add_argument("--seed", type=int, default=11, help="Latin-hypercube seed (11)")
    p.add_argument("--processes", type=int, default=2, help="peer worker processes (2)")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed rounds, each nash_jax (defaults), nash_jax (the peer's "
                   "search), peer (3)")  # fmt: skip
    p.add_argument("--chunk", type=int, default=32, help="states per peer task (32)")
    p.add_argument("--jacobian", choices=("auto", "variational", "ad"), default="auto",
                   help="the peer's segment Jacobians (auto: the faster, measured)")  # fmt: skip
    p.add_argument("--logistic", choices=("both", "shared", "each"), default="both",
                   help="the peer's logistic factors of the penalty: shared, one exponential "
                   "per player and field evaluation; each, one per factor as nash_jax's "
                   "field; both: a peer of each, timed side by side (both)")  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/casadi_peer.json"))
    a = p.parse_args(argv)
    if min(a.n, a.processes, a.repeats, a.chunk) < 1:
        p.error("--n, --processes, --repeats and --chunk must be >= 1")
    return a


def _nash_jax_run(game, X, options) -> tuple[float, dict[str, np.ndarray]]:
    t = time.perf_counter()
    eq = jax.block_until_ready(nash_jax.solve(game, X, options=options))
    seconds = time.perf_counter() - t
    c = np.asarray(eq.costates)[:, 0]  # (N, 2, 4): the active co-states at t0
    return seconds, {
        "converged": np.asarray(eq.converged, bool), "values": np.asarray(eq.values),
        "costates0": np.stack([c[:, 0, 0], c[:, 0, 1], c[:, 1, 2], c[:, 1, 3]], axis=1),
        "guess": np.asarray(eq.guess), "guess_iterations": np.asarray(eq.guess_iterations),
    }  # fmt: skip


def quality(a: dict, b: dict) -> dict[str, Any]:
    """State by state, solvers `a` and `b`: converged counts, the fraction of states where
    each one's lowest `V1 + V2` is within `REL_TIE` (relative to `max(|lower|, 1)`) of the
    lower of the two, and where both found the same equilibrium (sums within that) the
    largest relative differences of the sums, the values and the co-states at t0."""
    ta = np.where(a["converged"], a["values"].sum(1), np.nan)
    tb = np.where(b["converged"], b["values"].sum(1), np.nan)
    lower = np.fmin(ta, tb)
    scale = np.maximum(np.abs(lower), 1.0)
    with np.errstate(invalid="ignore"):
        a_good = a["converged"] & (ta - lower <= REL_TIE * scale)
        b_good = b["converged"] & (tb - lower <= REL_TIE * scale)
        same = a["converged"] & b["converged"] & (np.abs(ta - tb) <= REL_TIE * scale)
    out: dict[str, Any] = {
        "states": int(ta.size),
        "a_converged": int(a["converged"].sum()), "b_converged": int(b["converged"].sum()),
        "a_within_0.1%_of_lower": float(a_good.mean()),
        "b_within_0.1%_of_lower": float(b_good.mean()),
        "a_lower_by_more": int((b["converged"] & a_good & ~b_good).sum()),
        "b_lower_by_more": int((a["converged"] & b_good & ~a_good).sum()),
        "same_equilibrium": int(same.sum()),
        "same_winning_guess": int((same & (a["guess"] == b["guess"])).sum()),
    }  # fmt: skip
    if same.any():
        rel = lambda x, y: np.abs(x - y) / np.maximum(np.abs(y), 1.0)  # noqa: E731
        out["same_equilibrium_max_rel_diff_sum"] = float(rel(ta, tb)[same].max())
        out["same_equilibrium_max_rel_diff_values"] = float(rel(a["values"], b["values"])[same].max())
        out["same_equilibrium_max_rel_diff_costates0"] = float(
            rel(a["costates0"], b["costates0"])[same].max())
    return out


def _peer_summary(peer: "Peer", res: dict, args) -> dict[str, Any]:
    its = int(res["guess_iterations"].sum())
    search_kernel = sum(v for k, v in res["kernel_seconds"].items() if k.startswith("iterate"))
    taken = res["trial_taken"]
    last = len(peer.p.backtracking) - 1  # the shortest length is taken untried
    sweeps = float(np.sum(np.minimum(np.arange(len(taken)) + 1, last) * taken) / taken.sum())
    return {
        "jacobian": peer.jacobian, "logistic": peer.p.logistic,
        "build_seconds": peer.build_seconds, "pool_start_seconds": peer.pool_seconds,
        "processes": args.processes, "chunk_states": args.chunk,
        "worker_busy_seconds_last_round": res["worker_busy_seconds"],
        "kernel_worker_seconds_last_round": res["kernel_seconds"],
        "worker_ms_per_lane_iteration_in_newton_kernels": 1e3 * search_kernel / its,
        "steps_taken_per_backtracking_length": dict(zip(map(str, peer.p.backtracking),
                                                        taken.tolist())),
        "trial_sweeps_per_lane_iteration": sweeps,
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    args = _args(argv)
    if ca is None:
        sys.exit("casadi_peer.py needs casadi: pip install -e '.[bench]'")
    if shutil.which("gcc") is None:
        sys.exit("casadi_peer.py needs gcc on the PATH")
    prov = _results.provenance("casadi_peer.py")  # before solving: the code measured
    machine = _results.machine()
    game = nash_jax.intersection()
    defaults = nash_jax.SolverOptions()
    restricted = nash_jax.SolverOptions(branch_neighbours=0, neighbours=0, discretisation_rtol=None)
    if nash_jax.active_components(game) != ACTIVE:
        sys.exit(f"the peer assumes the active components {ACTIVE}")
    base = params_of(game, restricted)
    # the peers: "peer" with the logistic factors shared, "peer_logistic_each" as nash_jax
    logistics = {"both": ("shared", "each"), "shared": ("shared",), "each": ("each",)}[args.logistic]
    peer_names = {lg: "peer" if i == 0 else f"peer_logistic_{lg}" for i, lg in enumerate(logistics)}
    X = nash_jax.latin_hypercube(game.initial_state_box(), args.n, args.seed)
    N = X.shape[0]
    print(f"{N} states (latin_hypercube seed {args.seed}); nash_jax on "
          f"{machine['jax_backend']} {machine['jax_devices']}; CasADi {ca.__version__} peer on "
          f"{args.processes} processes", flush=True)  # fmt: skip

    build_dir = Path(tempfile.mkdtemp(prefix="casadi_peer_"))
    peers: dict[str, Peer] = {}
    checks: dict[str, dict] = {}
    try:
        t = time.perf_counter()
        segment_us = time_segment_functions(base, build_dir)
        segment_seconds = time.perf_counter() - t
        print("peer, one segment on the search grid, us per call: " + ", ".join(
            f"{k} {v:.2f}" for k, v in segment_us.items()), flush=True)  # fmt: skip
        for lg, name in peer_names.items():
            p = dataclasses.replace(base, logistic=lg)
            jacobian = args.jacobian
            if jacobian == "auto":
                jacobian = min(("variational", "ad"), key=lambda m: segment_us[
                    "jacobian_ad" if m == "ad" else f"jacobian_variational_logistic_{lg}"])
            d = build_dir / name
            d.mkdir()
            peers[name] = peer = Peer(p, jacobian, args.processes, args.chunk, d)
            b = peer.build_seconds
            print(f"{name} (logistic {lg}, segment Jacobians {jacobian}) built: functions "
                  f"{b['build_functions_seconds']:.1f} s, C code {b['codegen_seconds']:.1f} s "
                  f"({b['c_source_bytes'] / 1e6:.1f} MB), gcc {b['gcc_seconds']:.1f} s; "
                  f"{args.processes} workers started in {peer.pool_seconds:.1f} s", flush=True)  # fmt: skip
            checks[name] = check = check_against_nash_jax(p, Kernels(peer.lib, p), game, restricted)
            print(f"{name} against nash_jax (largest relative differences): " + ", ".join(
                f"{k} {v:.1e}" if isinstance(v, float) else f"{k} {v}" for k, v in check.items()),
                flush=True)  # fmt: skip
            worst = max(v for v in check.values() if isinstance(v, float))
            if worst > 1e-9:
                sys.exit(f"{name} disagrees with nash_jax ({worst:.1e}); not timing it")

        def run_peer(peer):
            def run():
                t = time.perf_counter()
                out = peer.solve(X)
                return time.perf_counter() - t, out
            return run

        solvers = {
            "nash_jax_defaults": lambda: _nash_jax_run(game, X, defaults),
            "nash_jax_restricted": lambda: _nash_jax_run(game, X, restricted),
            **{name: run_peer(peer) for name, peer in peers.items()},
        }
        first, times, results = {}, {k: [] for k in solvers}, {}
        for name, fn in solvers.items():  # nash_jax compiles; the peers' first runs
            first[name], _ = fn()
            print(f"first call {name}: {first[name]:.2f} s", flush=True)
        for r in range(args.repeats):  # interleaved, so that the machine's noise hits all
            for name, fn in solvers.items():
                seconds, results[name] = fn()
                times[name].append(seconds)
                print(f"round {r + 1}: {name} {seconds:.2f} s", flush=True)
    finally:
        for peer in peers.values():
            peer.close()
        shutil.rmtree(build_dir, ignore_errors=True)

    dense = time_nash_jax_dense(game, restricted, X, results["peer"]["unknowns"], args.repeats)
    if "error" not in dense:
        print(f"nash_jax's dense pass alone (on the peer's winners): {dense['median_seconds']:.2f} s; "
              f"the peer's solutions pass its full-system residual test on "
              f"{dense['peer_solutions_full_system_converged']} of {dense['states']}", flush=True)  # fmt: skip
    summary: dict[str, Any] = {}
    for name, res in results.items():
        median = float(np.median(times[name]))
        its = int(res["guess_iterations"].sum())
        summary[name] = {
            "seconds": times[name], "median_seconds": median, "min_seconds": min(times[name]),
            "first_call_seconds": first[name], "states_per_second": N / median,
            "converged": int(res["converged"].sum()), "lane_iterations": its,
            "lane_iterations_per_state": its / N,
            "wall_ms_per_lane_iteration": 1e3 * median / its,
        }  # fmt: skip
    for name in ("nash_jax_defaults", "nash_jax_restricted"):
        s = summary[name]
        s["compile_seconds"] = s["first_call_seconds"] - s["median_seconds"]
    for name, peer in peers.items():
        summary[name] |= _peer_summary(peer, results[name], args)
    nj = summary["nash_jax_restricted"]
    if "error" not in dense:
        nj["wall_ms_per_lane_iteration_without_dense_pass"] = (
            1e3 * (nj["median_seconds"] - dense["median_seconds"]) / nj["lane_iterations"])
    compare, ratio, per_iteration, per_iteration_search = {}, {}, {}, {}
    for name in peers:
        for other in ("nash_jax_restricted", "nash_jax_defaults"):
            compare[f"{name}_vs_{other}"] = quality(results[name], results[other])
            ratio[f"{name}_over_{other}"] = (summary[name]["states_per_second"]
                                             / summary[other]["states_per_second"])  # fmt: skip
        per_iteration[name] = nj["wall_ms_per_lane_iteration"] / summary[name]["wall_ms_per_lane_iteration"]
        if "error" not in dense:
            per_iteration_search[name] = (nj["wall_ms_per_lane_iteration_without_dense_pass"]
                                          / summary[name]["wall_ms_per_lane_iteration"])  # fmt: skip
    labels = {"nash_jax_defaults": "nash_jax.solve, defaults",
              "nash_jax_restricted": "nash_jax.solve, the peer's search",
              **{name: f"CasADi peer, logistic {lg}" for lg, name in peer_names.items()}}  # fmt: skip
    lines = [
        "",
        f"{'solver':<36}{'states/s':>10}{'converged':>11}{'lane-its/state':>16}"
        f"{'ms/lane-it':>12}{'compile s':>11}",
    ]
    for name, label in labels.items():
        s = summary[name]
        compile_s = s.get("compile_seconds")
        if compile_s is None:
            compile_s = sum(v for k, v in s["build_seconds"].items() if k.endswith("seconds"))
        lines.append(f"{label:<36}{s['states_per_second']:>10.1f}{s['converged']:>7} / {N:<3}"
                     f"{s['lane_iterations_per_state']:>14.2f}{s['wall_ms_per_lane_iteration']:>12.4f}"
                     f"{compile_s:>11.1f}")  # fmt: skip
    for lg, name in peer_names.items():
        s = summary[name]
        lines += [
            f"{name} (logistic {lg}): states/s over nash_jax's "
            f"{ratio[f'{name}_over_nash_jax_restricted']:.2f}x (the same search), "
            f"{ratio[f'{name}_over_nash_jax_defaults']:.2f}x (nash_jax's defaults); wall time "
            f"per lane-iteration, nash_jax / peer {per_iteration[name]:.2f}x"
            + (f", {per_iteration_search[name]:.2f}x without nash_jax's dense pass"
               if name in per_iteration_search else ""),
            f"  its Newton kernels {s['worker_ms_per_lane_iteration_in_newton_kernels']:.4f} ms of "
            f"a worker's time per lane-iteration, {s['trial_sweeps_per_lane_iteration']:.2f} "
            "trial sweeps per lane-iteration",
        ]  # fmt: skip
        for other, what in (("nash_jax_restricted", "the same search"),
                            ("nash_jax_defaults", "defaults")):  # fmt: skip
            q = compare[f"{name}_vs_{other}"]
            lines.append(
                f"  against nash_jax ({what}): within 0.1 % of the lower best V1+V2 on "
                f"{q['a_within_0.1%_of_lower']:.1%} / {q['b_within_0.1%_of_lower']:.1%} of the "
                f"states; the same equilibrium on {q['same_equilibrium']}, there the sums differ "
                f"by at most {q.get('same_equilibrium_max_rel_diff_sum', float('nan')):.1e}, the "
                f"co-states at t0 by {q.get('same_equilibrium_max_rel_diff_costates0', float('nan')):.1e}")  # fmt: skip
    if "error" not in dense:
        lines.append(
            f"nash_jax's dense pass (which the peers do not do): {dense['median_seconds']:.2f} s; "
            f"without it nash_jax (the same search) takes "
            f"{nj['wall_ms_per_lane_iteration_without_dense_pass']:.4f} ms per lane-iteration")  # fmt: skip
    print("\n".join(lines))

    report = {
        "benchmark": "casadi_peer",
        **prov,
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "machine": machine,
        "load_average_after": list(os.getloadavg()),
        "casadi": ca.__version__,
        "gcc": subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout.split("\n")[0],
        "compiler_flags": "gcc -O3 -march=native -shared -fPIC",
        "solver_options": {"defaults": {f.name: getattr(defaults, f.name)
                                        for f in dataclasses.fields(defaults)},
                           "restricted": {f.name: getattr(restricted, f.name)
                                          for f in dataclasses.fields(restricted)}},  # fmt: skip
        "peer_params": dataclasses.asdict(base) | {"logistic": list(logistics)},
        "segment_us_per_call_search_grid": segment_us,
        "segment_timing_seconds": segment_seconds,
        "check_against_nash_jax": checks,
        "timing_method": "interleaved rounds (nash_jax defaults, nash_jax restricted, the "
        "peers) after one untimed first call of each (nash_jax compiles there); states/s from "
        "the median wall time; the peers' code generation, gcc and worker start not included",
        "summary": summary,
        "ratio_states_per_second": ratio,
        "ratio_wall_per_lane_iteration_nash_jax_restricted_over_peer": per_iteration,
        "nash_jax_dense_pass": dense,
        "ratio_wall_per_lane_iteration_nash_jax_restricted_without_dense_over_peer":
            per_iteration_search,
        "quality": compare,
        "quality_keys": "a = the peer, b = nash_jax; same equilibrium: both converged and "
        f"the sums within {REL_TIE} relative to max(|lower|, 1)",
        "per_state": {
            "x0": X,
            **{f"{name}_{k}": results[name][k] for name in results
               for k in ("converged", "values", "costates0", "guess")},
            **{f"{name}_lane_iterations": results[name]["guess_iterations"].sum(1)
               for name in results},
        },  # fmt: skip
        "table": lines[1:],
    }
    _results.write_json(args.out, _plain(report), allow_nan=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
