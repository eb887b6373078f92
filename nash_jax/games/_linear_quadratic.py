"""An N-player linear-quadratic (affine-quadratic) game with vector controls, and its exact
open-loop Nash equilibrium in closed form (an oracle for the shooting solver)."""

import dataclasses
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from jaxtyping import Array, Float

from .._game import AbstractGame, check_start
from .._x64 import enable_x64


class LinearQuadraticGame(AbstractGame):
    """Linear dynamics, quadratic losses, one vector control per player.

    Dynamics `x' = A x + B u = A x + sum_i B_i u_i`, where the columns of `B` are grouped
    by player (player `i` owns the `control_sizes[i]` consecutive entries after those of
    the players before it). Losses

    - running `l_i = (x - r_i)^T Q_i (x - r_i) + sum_{j own} R[j] u_j^2`,
    - terminal `g_i = (x - s_i)^T QT_i (x - s_i)`,

    with `Q_i`, `QT_i` symmetric positive semi-definite (they may couple player `i` to the
    other players' states: a general-sum game) and `R > 0` one weight per control entry,
    charged to the entry's owner. The control weights are diagonal, so each `H_i` is
    concave quadratic in each own entry with no cross terms and the `"quadratic"` control
    law (the unconstrained maximiser `u_j = B[:, j]^T lambda_i / (2 R[j])`, clipped to
    the box) is exact. Where the box is never active the game is the classical
    unconstrained LQ game, whose open-loop equilibrium `lq_open_loop_nash` gives exactly.

    Build it with `linear_quadratic`, which validates the parameters.
    """

    n_players: int = eqx.field(static=True)
    state_dim: int = eqx.field(static=True)
    player_states: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    control_sizes: tuple[int, ...] = eqx.field(static=True)
    horizon: Float[Array, ""]
    control_lower: Float[Array, " controls"]
    control_upper: Float[Array, " controls"]
    A: Float[Array, "state state"]
    B: Float[Array, "state controls"]
    Q: Float[Array, "players state state"]
    r: Float[Array, "players state"]
    R: Float[Array, " controls"]
    QT: Float[Array, "players state state"]
    s: Float[Array, "players state"]
    box_lower: Float[Array, " state"]
    box_upper: Float[Array, " state"]
    control_law: ClassVar[str] = "quadratic"

    @property
    def player_controls(self) -> tuple[tuple[int, ...], ...]:
        """Consecutive entries of `u`, `control_sizes[i]` of them for player `i`."""
        ends = np.cumsum((0,) + tuple(self.control_sizes))
        return tuple(tuple(range(int(a), int(b))) for a, b in zip(ends[:-1], ends[1:]))

    def _owner_mask(self) -> np.ndarray:
        """`(P, m)`: 1 where player `i` owns control entry `j` (static)."""
        mask = np.zeros((self.n_players, self.control_dim))
        for i, own in enumerate(self.player_controls):
            mask[i, list(own)] = 1.0
        return mask

    def dynamics(self, x, u):
        # elementwise products, not `@`: tiny batched matmuls are slow on CPU under vmap
        return jnp.sum(self.A * x[None, :], axis=1) + jnp.sum(self.B * u[None, :], axis=1)

    def running_loss(self, x, u):
        e = x[None, :] - self.r  # (P, n)
        state = jnp.sum(e[:, :, None] * self.Q * e[:, None, :], axis=(1, 2))
        effort = jnp.sum(jnp.asarray(self._owner_mask()) * (self.R * u * u)[None, :], axis=1)
        return state + effort

    def terminal_loss(self, x):
        e = x[None, :] - self.s
        return jnp.sum(e[:, :, None] * self.QT * e[:, None, :], axis=(1, 2))

    def initial_state_box(self):
        return self.box_lower, self.box_upper


# The default: every player a planar point mass, state (px, py, vx, vy), control (ax, ay).
_MODEL_DEFAULTS = dict(
    goal_weight=0.5, track_weight=0.2, control_weight=1.0, terminal_weight=4.0,
    terminal_speed_weight=1.0, spacing=1.5, distance=4.0, box_halfwidth=0.5,
)  # fmt: skip
_MATRICES = ("A", "B", "Q", "r", "R", "QT", "s")
_OTHER = ("T", "u_min", "u_max", "control_sizes", "player_states", "box_lower", "box_upper")

DEFAULT_CONTROL_BOUND = 20.0
"""`|u_j|` bound of the default game: on its initial-state box the unconstrained
equilibrium's accelerations stay below half of it for every `t0` in `[0, T)` (it is an
affine function of `x0`, so its largest acceleration over the box follows exactly from its
linear part: `lq_control_peak`), so the clipped control law is never active there."""


def _point_mass_model(P: int, p: dict) -> dict:
    """The default matrices: player `i` starts near `(0, spacing i)` and wants to reach
    `(distance, spacing (P - 1 - i))` (the players' paths cross), pays `goal_weight` on its
    squared distance to its goal and `track_weight` on its squared distance to the next
    player `(i + 1) mod P` along the way (cross terms in the other player's position),
    `control_weight` per squared acceleration entry, and at `T` `terminal_weight` on the
    squared distance to the goal plus `terminal_speed_weight` on the squared speed."""
    n, m = 4 * P, 2 * P
    A = np.zeros((n, n))
    B = np.zeros((n, m))
    for i in range(P):
        A[4 * i, 4 * i + 2] = A[4 * i + 1, 4 * i + 3] = 1.0
        B[4 * i + 2, 2 * i] = B[4 * i + 3, 2 * i + 1] = 1.0
    starts = np.stack([np.zeros(P), p["spacing"] * np.arange(P)], axis=1)
    goals = np.stack([np.full(P, p["distance"]), p["spacing"] * np.arange(P)[::-1]], axis=1)
    Q = np.zeros((P, n, n))
    r = np.zeros((P, n))
    QT = np.zeros((P, n, n))
    s = np.zeros((P, n))
    for i in range(P):
        j = (i + 1) % P
        for axis in range(2):
            a, b = 4 * i + axis, 4 * j + axis
            Q[i, a, a] += p["goal_weight"]
            if j != i:
                # track_weight (x_a - x_b)^2
                Q[i, a, a] += p["track_weight"]
                Q[i, b, b] += p["track_weight"]
                Q[i, a, b] -= p["track_weight"]
                Q[i, b, a] -= p["track_weight"]
            # both positions at the goal make both terms vanish
            r[i, a] = r[i, b] = goals[i, axis]
            QT[i, a, a] = p["terminal_weight"]
            QT[i, a + 2, a + 2] = p["terminal_speed_weight"]
            s[i, a] = goals[i, axis]
    centre = np.concatenate([np.concatenate([starts[i], np.zeros(2)]) for i in range(P)])
    return dict(
        A=A, B=B, Q=Q, r=r, R=np.full(m, p["control_weight"]), QT=QT, s=s,
        box_lower=centre - p["box_halfwidth"], box_upper=centre + p["box_halfwidth"],
        control_sizes=(2,) * P,
        player_states=tuple(tuple(range(4 * i, 4 * i + 4)) for i in range(P)),
    )  # fmt: skip


def _fail(message: str):
    raise ValueError(f"linear_quadratic: {message}")


def _array(name: str, value, shape: tuple[int, ...] | None = None) -> np.ndarray | None:
    """`value` as a finite float array (of `shape`, if given), or `None` when traced."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        _fail(f"`{name}` must be an array of numbers, got {value!r}")
    if not np.all(np.isfinite(arr)):
        _fail(f"`{name}` must be finite, got {value!r}")
    if shape is not None and arr.shape != shape:
        _fail(f"`{name}` must have shape {shape}, got shape {arr.shape}")
    return arr


def _check_psd(name: str, mats: np.ndarray | None) -> None:
    """Each `(n, n)` matrix of `mats` symmetric and positive semi-definite (to roundoff)."""
    if mats is None:
        return
    for i, a in enumerate(mats):
        scale = max(1.0, float(np.max(np.abs(a))))
        if np.max(np.abs(a - a.T)) > 1e-12 * scale:
            _fail(f"`{name}[{i}]` must be symmetric, got {a.tolist()!r}")
        low = float(np.min(np.linalg.eigvalsh(a)))
        if low < -1e-12 * scale * a.shape[0]:
            _fail(
                f"`{name}[{i}]` must be positive semi-definite, its smallest eigenvalue is "
                f"{low:.3g}"
            )


def _partition(name: str, groups, size: int, P: int) -> tuple[tuple[int, ...], ...]:
    try:
        out = tuple(tuple(int(j) for j in g) for g in groups)
    except (TypeError, ValueError):
        _fail(f"`{name}` must be one tuple of integers per player, got {groups!r}")
    if len(out) != P or any(not 0 <= j < size for g in out for j in g):
        _fail(f"`{name}` must hold {P} tuples of entries in 0..{size - 1}, got {groups!r}")
    return out


def linear_quadratic(n_players: int = 2, **overrides) -> LinearQuadraticGame:
    """An N-player linear-quadratic game; by default planar point masses that each head for
    their own goal (the paths cross) while staying near the next player.

    Default: player `i` has state `(px, py, vx, vy)` (entries `4i .. 4i+3`) and control
    `(ax, ay)` (entries `2i, 2i+1`); it starts in the box `(0, 1.5 i) +- 0.5` with speeds in
    `[-0.5, 0.5]`, wants to be at `(4, 1.5 (P - 1 - i))` (running weight `goal_weight`,
    terminal `terminal_weight`, and `terminal_speed_weight` on its final speed), pays
    `track_weight` on its squared distance to player `(i + 1) mod P` and `control_weight`
    per squared acceleration entry; horizon 3 s, accelerations in
    `[-DEFAULT_CONTROL_BOUND, DEFAULT_CONTROL_BOUND]` (never active on the box, so the
    clipped control law is the unconstrained LQ equilibrium there).

    **Arguments:**
    - `n_players`: number of players (an integer >= 1).
    - `**overrides`: the default model's scalars `goal_weight`, `track_weight`,
      `terminal_weight`, `terminal_speed_weight` (>= 0), `control_weight` (> 0),
      `spacing`, `distance` (finite), `box_halfwidth` (> 0); or the matrices themselves,
      which replace the model's: `A (n, n)`, `B (n, m)`, `Q (P, n, n)` and `QT (P, n, n)`
      (symmetric positive semi-definite), `r`, `s` (`(P, n)`), `R` (scalar or `(m,)`, > 0);
      `control_sizes` (controls per player, each >= 1, summing to `m`), `player_states`
      (one tuple of state entries per player), `box_lower`, `box_upper` (`(n,)`, lower <
      upper), `T` (horizon, > 0), `u_min`, `u_max` (scalar or `(m,)`, `u_min < u_max`).
      `n` is read off `A`, `m` off `B`. A matrix override and a model scalar may not both
      be given where the scalar would build that matrix. Every value must be finite.

    **Returns:** a `LinearQuadraticGame`.

    **Raises:** `ValueError` naming the argument and its accepted range for an unknown or
    invalid parameter.
    """
    if isinstance(n_players, bool) or not isinstance(n_players, int) or n_players < 1:
        _fail(f"`n_players` must be an integer >= 1, got {n_players!r}")
    P = n_players
    accepted = set(_MODEL_DEFAULTS) | set(_MATRICES) | set(_OTHER)
    unknown = set(overrides) - accepted
    if unknown:
        _fail(f"unknown parameter(s) {sorted(unknown)}; accepted: {sorted(accepted)}")
    built_by = {
        "goal_weight": ("Q",), "track_weight": ("Q",), "terminal_weight": ("QT",),
        "terminal_speed_weight": ("QT",), "control_weight": ("R",),
        "spacing": ("r", "s", "box_lower", "box_upper"), "distance": ("r", "s"),
        "box_halfwidth": ("box_lower", "box_upper"),
    }  # fmt: skip
    for scalar, matrices in built_by.items():
        clash = [mat for mat in matrices if scalar in overrides and mat in overrides]
        if clash:
            _fail(f"give either `{scalar}` or `{clash[0]}`, not both (`{scalar}` builds it)")
    model = {k: overrides.get(k, v) for k, v in _MODEL_DEFAULTS.items()}
    for name in _MODEL_DEFAULTS:
        arr = _array(name, model[name], ())
        if arr is None:
            continue
        if name in ("goal_weight", "track_weight", "terminal_weight", "terminal_speed_weight"):
            if arr < 0:
                _fail(f"`{name}` must be >= 0, got {model[name]!r}")
        elif name in ("control_weight", "box_halfwidth") and not arr > 0:
            _fail(f"`{name}` must be > 0, got {model[name]!r}")
        model[name] = float(arr)
    p = {**_point_mass_model(P, model), "T": 3.0}
    p["u_min"], p["u_max"] = -DEFAULT_CONTROL_BOUND, DEFAULT_CONTROL_BOUND
    p.update({k: v for k, v in overrides.items() if k in _MATRICES or k in _OTHER})
    if "A" in overrides and "player_states" not in overrides:
        n_new = np.shape(overrides["A"])[0] if np.ndim(overrides["A"]) == 2 else -1
        if n_new != 4 * P:
            _fail("`player_states` must be given with an `A` of another size than the model's")
    if "B" in overrides and "control_sizes" not in overrides:
        m_new = np.shape(overrides["B"])[1] if np.ndim(overrides["B"]) == 2 else -1
        if m_new != 2 * P:
            _fail("`control_sizes` must be given with a `B` of another width than the model's")

    A = _array("A", p["A"])
    if A is not None and (A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] < 1):
        _fail(f"`A` must be a square (n, n) matrix, got shape {A.shape}")
    n = int(np.shape(p["A"])[0])
    try:
        sizes = tuple(int(c) for c in p["control_sizes"])
    except (TypeError, ValueError):
        _fail(f"`control_sizes` must be one integer per player, got {p['control_sizes']!r}")
    if len(sizes) != P or any(c < 1 for c in sizes):
        _fail(f"`control_sizes` must hold {P} integers >= 1, got {p['control_sizes']!r}")
    m = sum(sizes)
    _array("B", p["B"], (n, m))
    Q = _array("Q", p["Q"], (P, n, n))
    QT = _array("QT", p["QT"], (P, n, n))
    _check_psd("Q", Q)
    _check_psd("QT", QT)
    _array("r", p["r"], (P, n))
    _array("s", p["s"], (P, n))
    R = _array("R", p["R"])
    if R is not None:
        if R.shape not in ((), (m,)):
            _fail(f"`R` must be a scalar or have shape ({m},), got shape {R.shape}")
        if not np.all(R > 0):
            _fail(f"`R` must be > 0 (every control weight), got {p['R']!r}")
    T = _array("T", p["T"], ())
    if T is not None and not T > 0:
        _fail(f"`T` must be > 0, got {p['T']!r}")
    bounds = {}
    for name in ("u_min", "u_max"):
        bounds[name] = arr = _array(name, p[name])
        if arr is not None and arr.shape not in ((), (m,)):
            _fail(f"`{name}` must be a scalar or have shape ({m},), got shape {arr.shape}")
    lo, hi = bounds["u_min"], bounds["u_max"]
    if lo is not None and hi is not None and not np.all(lo < hi):
        _fail(f"`u_min` must be < `u_max`, got u_min={p['u_min']!r}, u_max={p['u_max']!r}")
    box_lo = _array("box_lower", p["box_lower"], (n,))
    box_hi = _array("box_upper", p["box_upper"], (n,))
    if box_lo is not None and box_hi is not None and not np.all(box_lo < box_hi):
        _fail("`box_lower` must be < `box_upper` in every entry")
    player_states = _partition("player_states", p["player_states"], n, P)

    enable_x64()
    dtype = jnp.float64

    def arr(name, shape=None):
        a = jnp.asarray(p[name], dtype=dtype)
        return a if shape is None else jnp.broadcast_to(a, shape)

    return LinearQuadraticGame(
        n_players=P,
        state_dim=n,
        player_states=player_states,
        control_sizes=sizes,
        horizon=arr("T"),
        control_lower=arr("u_min", (m,)),
        control_upper=arr("u_max", (m,)),
        A=arr("A"),
        B=arr("B"),
        Q=arr("Q"),
        r=arr("r"),
        R=arr("R", (m,)),
        QT=arr("QT"),
        s=arr("s"),
        box_lower=arr("box_lower"),
        box_upper=arr("box_upper"),
    )


# ---------------------------------------------------------------------------------------
# The exact open-loop Nash equilibrium of the unconstrained game
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LQEquilibrium:
    """The exact open-loop Nash equilibrium of a `LinearQuadraticGame` without control
    bounds, from one initial state (`lq_open_loop_nash`).

    Fields:
    - `values (P,)`: each player's cost `V_i`; `total`: their sum.
    - `costates0 (P, n)`: `lambda_i(t0)` (the paper's sign, as `nash_jax.solve`'s).
    - `x_T (n,)`: the final state `x(T)`.
    - `x0 (n,)`, `t0`, `T`: the game solved, on `[t0, T]`.
    - `M (d, d)`: the linear BVP's matrix on `z = (x, lambda_1, ..., lambda_P, 1)`
      (`z' = M z`, `d = n + P n + 1`), and `K (m, d)`: the controls `u = K z`.
    """

    values: np.ndarray
    total: float
    costates0: np.ndarray
    x_T: np.ndarray
    x0: np.ndarray
    t0: float
    T: float
    M: np.ndarray
    K: np.ndarray

    def z(self, ts: np.ndarray) -> np.ndarray:
        """The augmented BVP state `z(t) = expm(M (t - t0)) z(t0)` at the times `ts` (in
        `[t0, T]`), `(len(ts), d)`."""
        z0 = np.concatenate([self.x0, self.costates0.reshape(-1), [1.0]])
        ts = np.atleast_1d(np.asarray(ts, dtype=float))
        return np.stack([scipy.linalg.expm(self.M * (t - self.t0)) @ z0 for t in ts])

    def trajectory(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States `(K, n)`, co-states `(K, P, n)` and controls `(K, m)` at the times `ts`."""
        z = self.z(ts)
        n = self.x0.shape[0]
        P = self.costates0.shape[0]
        return z[:, :n], z[:, n:-1].reshape(-1, P, n), z @ self.K.T


def _lq_matrices(game: LinearQuadraticGame):
    """`M (d, d)`, `K (m, d)`, and per player the running-loss weight `W_i (d, d)` with
    `l_i = z^T W_i z` on `z = (x, lambda, 1)` (numpy, float64)."""
    A, B, Q, r, R = (np.asarray(a, dtype=float) for a in (game.A, game.B, game.Q, game.r, game.R))
    P, n, m = game.n_players, game.state_dim, game.control_dim
    d = n + P * n + 1
    lam = lambda i: slice(n + i * n, n + (i + 1) * n)  # noqa: E731
    K = np.zeros((m, d))  # u_j = B[:, j] . lambda_{owner(j)} / (2 R[j])
    for i, own in enumerate(game.player_controls):
        for j in own:
            K[j, lam(i)] = B[:, j] / (2.0 * R[j])
    M = np.zeros((d, d))
    M[:n, :n] = A
    M[:n, :] += B @ K
    for i in range(P):
        # lambda_i' = -A^T lambda_i + 2 Q_i (x - r_i)
        M[lam(i), :n] = 2.0 * Q[i]
        M[lam(i), lam(i)] = -A.T
        M[lam(i), -1] = -2.0 * Q[i] @ r[i]
    W = np.zeros((P, d, d))
    for i, own in enumerate(game.player_controls):
        E = np.zeros((n, d))  # E z = x - r_i
        E[:, :n] = np.eye(n)
        E[:, -1] = -r[i]
        D = np.zeros(m)
        D[list(own)] = R[list(own)]
        W[i] = E.T @ Q[i] @ E + K.T @ (D[:, None] * K)
        W[i] = 0.5 * (W[i] + W[i].T)
    return M, K, W


def _terminal_conditions(game: LinearQuadraticGame) -> np.ndarray:
    """`L (P n, d)` with `L z(T) = 0` the terminal conditions
    `lambda_i(T) + 2 QT_i (x(T) - s_i) = 0` on `z = (x, lambda, 1)`."""
    QT, s = np.asarray(game.QT, dtype=float), np.asarray(game.s, dtype=float)
    P, n = game.n_players, game.state_dim
    L = np.zeros((P * n, n + P * n + 1))
    for i in range(P):
        rows = slice(i * n, (i + 1) * n)
        L[rows, :n] = 2.0 * QT[i]
        L[rows, n + i * n : n + (i + 1) * n] = np.eye(n)
        L[rows, -1] = -2.0 * QT[i] @ s[i]
    return L


def _initial_point(caller: str, game: LinearQuadraticGame, Phi: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """The augmented BVP state `z(t0) = (x0, lambda(t0), 1)` whose image `Phi z(t0)` meets
    the terminal conditions (one linear system for `lambda(t0)`)."""
    n, P = game.state_dim, game.n_players
    L = _terminal_conditions(game)
    z0 = np.concatenate([x0, np.zeros(P * n), [1.0]])
    lhs = L @ Phi[:, n:-1]
    if np.linalg.cond(lhs) > 1e12:
        raise ValueError(
            f"{caller}: the terminal conditions are singular on this horizon (no unique "
            "open-loop Nash equilibrium)"
        )
    z0[n:-1] = np.linalg.solve(lhs, -L @ (Phi @ z0))
    return z0


def lq_open_loop_nash(
    game: LinearQuadraticGame, x0: np.ndarray, t0: float = 0.0, *, values: bool = True
) -> LQEquilibrium:
    """The exact open-loop Nash equilibrium of `game` with its control bounds ignored.

    With the control law `u_j = B[:, j]^T lambda_i / (2 R[j])` substituted, Pontryagin's
    conditions are the linear BVP `z' = M z` on `z = (x, lambda_1, ..., lambda_P, 1)` (the
    constant entry carries the affine terms) with `x(t0) = x0` and
    `lambda_i(T) = -2 QT_i (x(T) - s_i)`. With `Phi = expm(M (T - t0))`, `z(T) = Phi z(t0)`
    is affine in the unknown `lambda(t0)`, so the terminal conditions are one linear system
    for it. The values follow without quadrature: `int l_i dt = z0^T G_i z0` with the Gram
    matrix `G_i = int_0^tau expm(M^T t) W_i expm(M t) dt` read off one block-matrix
    exponential (Van Loan, 1978), plus `g_i(x(T))`. Equal to the bounded game's
    equilibrium wherever the controls stay inside the box (`lq_control_peak`).

    **Arguments:**
    - `game`: a `LinearQuadraticGame`.
    - `x0`: initial state `(n,)`.
    - `t0`: initial time in `[0, T)`.
    - `values`: compute the values (`False`: NaN, for callers that need the trajectory
      only).

    **Returns:** an `LQEquilibrium`.

    **Raises:** `ValueError` for a wrong shape or `t0`, or when the terminal conditions are
    singular (the open-loop equilibrium is not unique on this horizon).
    """
    x0, t0, T = check_start("lq_open_loop_nash", game, x0, t0)
    n, P = game.state_dim, game.n_players
    tau = T - t0
    M, K, W = _lq_matrices(game)
    d = M.shape[0]
    Phi = scipy.linalg.expm(M * tau)
    QT, s = np.asarray(game.QT, dtype=float), np.asarray(game.s, dtype=float)
    z0 = _initial_point("lq_open_loop_nash", game, Phi, x0)
    lam0 = z0[n:-1]
    zT = Phi @ z0
    x_T = zT[:n]
    out = np.full(P, np.nan)
    for i in range(P if values else 0):
        C = np.zeros((2 * d, 2 * d))
        C[:d, :d] = -M.T
        C[:d, d:] = W[i]
        C[d:, d:] = M
        F = scipy.linalg.expm(C * tau)
        gram = F[d:, d:].T @ F[:d, d:]
        e = x_T - s[i]
        out[i] = z0 @ gram @ z0 + e @ QT[i] @ e
    return LQEquilibrium(
        values=out, total=float(out.sum()), costates0=lam0.reshape(P, n), x_T=x_T,
        x0=x0, t0=t0, T=T, M=M, K=K,
    )  # fmt: skip


def lq_control_peak(
    game: LinearQuadraticGame, t0: float = 0.0, samples: int = 61
) -> np.ndarray:
    """The largest `|u_j(t)|` of the unconstrained equilibrium over the game's
    initial-state box, per control entry `(m,)`, on `samples` times in `[t0, T]`.

    The equilibrium is affine in `x0` (`lambda(t0)` solves a linear system with `x0` in
    its right-hand side), so at each time `u(t) = U(t) x0 + c(t)`, whose largest modulus
    over the box is exactly `|U(t) centre + c(t)| + |U(t)| halfwidth`. Comparing the result
    with the control bounds tells whether the closed form is the bounded game's
    equilibrium everywhere on the box (up to the time sampling).
    """
    lo, hi = (np.asarray(a, dtype=float) for a in game.initial_state_box())
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    n = game.state_dim
    ts = np.linspace(t0, float(np.asarray(game.horizon)), samples)
    base = lq_open_loop_nash(game, centre, t0, values=False)
    z_base = np.concatenate([centre, base.costates0.reshape(-1), [1.0]])
    # the linear part: the difference of the solutions from centre + e_k and centre
    columns = []
    for k in range(n):
        x0 = centre + np.eye(n)[k]
        eq = lq_open_loop_nash(game, x0, t0, values=False)
        columns.append(np.concatenate([x0, eq.costates0.reshape(-1), [1.0]]) - z_base)
    dz = np.stack(columns, axis=1)  # (d, n)
    peak = np.zeros(game.control_dim)
    for t in ts:
        E = scipy.linalg.expm(base.M * (t - t0))
        u_mid, U = base.K @ (E @ z_base), base.K @ (E @ dz)
        peak = np.maximum(peak, np.abs(u_mid) + np.abs(U) @ half)
    return peak


def lq_rk4_open_loop_nash(
    game: LinearQuadraticGame, x0: np.ndarray, t0: float = 0.0, steps: int = 300
) -> LQEquilibrium:
    """The exact solution of the RK4 discretisation that `nash_jax.solve` solves: the
    open-loop equilibrium of the unconstrained game with the BVP integrated by `steps`
    equal classical RK4 steps on `[t0, T]` (`num_segments * steps_per_segment`), and the
    running losses integrated by the same steps as quadrature states.

    RK4 maps the linear BVP's `z_k` to `z_{k+1} = S z_k` with `S` the degree-4 Taylor
    polynomial of `expm(M h)`, so the terminal conditions on `S^steps z(t0)` are again one
    linear system for `lambda(t0)`; the values are RK4's quadrature of `z^T W_i z` at the
    stages. The difference to `lq_open_loop_nash` is the solver's discretisation error
    (`O(h^4)`), which separates the grid's error from the solver's own.

    **Arguments:** as `lq_open_loop_nash`, plus `steps`: the number of RK4 steps (>= 1).

    **Returns:** an `LQEquilibrium` of the discretised game (`x_T` after the last step).
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"lq_rk4_open_loop_nash: `steps` must be an integer >= 1, got {steps!r}")
    x0, t0, T = check_start("lq_rk4_open_loop_nash", game, x0, t0)
    n, P = game.state_dim, game.n_players
    h = (T - t0) / steps
    M, K, W = _lq_matrices(game)
    d = M.shape[0]
    X = M * h
    S = np.eye(d) + X + X @ X / 2 + X @ X @ X / 6 + X @ X @ X @ X / 24
    z = _initial_point("lq_rk4_open_loop_nash", game, np.linalg.matrix_power(S, steps), x0)
    lam0 = z[n:-1].copy()
    costs = np.zeros(P)
    loss = lambda y: np.einsum("d,pde,e->p", y, W, y)  # noqa: E731
    for _ in range(steps):
        k1 = M @ z
        k2 = M @ (z + 0.5 * h * k1)
        k3 = M @ (z + 0.5 * h * k2)
        k4 = M @ (z + h * k3)
        costs += h / 6 * (
            loss(z) + 2 * loss(z + 0.5 * h * k1) + 2 * loss(z + 0.5 * h * k2) + loss(z + h * k3)
        )
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    QT, s = np.asarray(game.QT, dtype=float), np.asarray(game.s, dtype=float)
    x_T = z[:n]
    values = costs + np.array([(x_T - s[i]) @ QT[i] @ (x_T - s[i]) for i in range(P)])
    return LQEquilibrium(
        values=values, total=float(values.sum()), costates0=lam0.reshape(P, n), x_T=x_T,
        x0=x0, t0=t0, T=T, M=M, K=K,
    )  # fmt: skip
