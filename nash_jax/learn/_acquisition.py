"""The PMP-compliance acquisition function of the paper's active learning (Eq.
"acquisition"; SPEC.md: Active learning).

For a candidate game start `(x0, t0)` and a model predicting the co-state structure
`y_hat(x0, t0)`:

1. `lambda_hat(t)`, `t in [t0, T]`: the co-state trajectory rebuilt from `y_hat`
   (`structured_costate`; each player's own entries `(d_i, v_i)`, the others zero);
2. `x_hat`: the predicted controls `u_hat_i(t) = argmax H_i` (the game's control law at
   `lambda_hat(t)`) rolled forward from `x0` (RK4, `steps` equal steps on `[t0, T]`);
3. `lambda_tilde`: the game's co-state dynamics `lambda_i' = -grad_x H_i` integrated
   backward from `lambda_hat(T)` along `(x_hat, u_hat)` (RK4, the same steps). Along a
   known trajectory this equation is affine in the co-states, `lambda' = lambda M(t) +
   b(t)` with `M = -df/dx` and `b = costate_dynamics(game, x, 0, u)` (both by autodiff of
   the game), so `M` and `b` are evaluated at every RK4 stage time at once (`x_hat` at the
   step midpoints by cubic Hermite interpolation of the forward solution), each step's
   RK4 update is built in parallel as the affine map it is, and only the `steps` small
   products `lambda_k = lambda_{k+1} Phi_k + c_k` remain sequential. (Integrating the state
   and co-states backward together instead, with the control law at every stage, is
   slower; its scores agree closely (least closely near the collision zone), with the same
   top states and best start times on every pool compared: docs/RESULTS.md.)
4. the score `a = ||lambda_hat - lambda_tilde||_2` over the own entries of every player,
   as an L2 norm in time: `sqrt(sum_k dt ||lambda_hat(t_k) - lambda_tilde(t_k)||^2)` on the
   `steps + 1` grid points.

`a = 0` when the predicted co-states satisfy Pontryagin's co-state equation along the
trajectory they produce. Everything is one `vmap` over candidates `x` times, one compiled
call.
"""

from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._game import AbstractGame
from .._pmp import costate_dynamics, equilibrium_controls
from .._solver._integrate import RK4, integrate_fixed, rows_times
from ._models import require_intersection
from ._structured_costate import structured_costate

DEFAULT_STEPS = 50
"""RK4 steps on `[t0, T]` of the forward roll-out and the backward co-state integration.
Against 300 steps, the candidates scored by a trained co-state network rank nearly the same
(100 steps: closer still, at more cost); measured by
`benchmarks/acquisition_speed.py` (docs/RESULTS.md, 'How the methods are run')."""


def _own_indices(game: AbstractGame) -> tuple[np.ndarray, np.ndarray]:
    """Indices of each player's own position and speed in the joint state, `(P,)` each."""
    require_intersection(game, "acquisition")
    own = np.asarray(game.player_states)
    if own.ndim != 2 or own.shape[1] != 2:
        raise ValueError(
            "acquisition: the co-state structure needs each player to own (position, "
            f"speed); got player_states {game.player_states}"
        )
    return own[:, 0], own[:, 1]


def _full_costate(game, lam_d, lam_v):
    """`(P, n)` co-states: player `i`'s own `(d_i, v_i)` entries, the others zero."""
    d_idx, v_idx = _own_indices(game)
    eye = np.eye(game.state_dim)
    # one-hot rows (constants) rather than a scatter: cheaper in the vmapped RK4 stages
    return lam_d[:, None] * eye[d_idx] + lam_v[:, None] * eye[v_idx]


def predicted_costate_trajectory(
    game: AbstractGame,
    y: Float[Array, "players 4"],
    ts: Float[Array, " times"],
) -> Float[Array, "times players state"]:
    """The co-states `lambda_hat(t)` of the structure `y` on the times `ts`, own entries
    only (the others zero), `(K, P, n)`."""
    lam_d, lam_v = jax.vmap(structured_costate, (None, 0, None, None))(
        y, ts, game.alpha, game.horizon
    )
    return jax.vmap(lambda d, v: _full_costate(game, d, v))(lam_d, lam_v)


class _Forward(eqx.Module):
    """`x' = f(x, u_hat(t))`, `u_hat` the control law at the structure's co-states."""

    y: Float[Array, "players 4"]

    def __call__(self, t, x, game):
        lam = predicted_costate_trajectory(game, self.y, t[None])[0]
        return game.dynamics(x, equilibrium_controls(game, x, lam))


def _affine_costate_field(game, x, u):
    """The co-state equation at `(x, u)` as the affine map `lambda -> lambda M + b` on the
    `(P, n)` co-states.

    `H_i = lambda_i^T f(x, u) - l_i(x, u_i)` is linear in `lambda_i`, so `lambda_i' =
    -grad_x H_i = -lambda_i (df/dx) + grad_x l_i`: `M = -df/dx` (autodiff of the game's
    dynamics) and `b = costate_dynamics(game, x, 0, u)` (the game's co-state dynamics at
    zero co-states). Returns `(M (n, n), b (P, n))`.
    """
    dfdx = jax.jacfwd(lambda z: game.dynamics(z, u))(x)
    zero = jnp.zeros((game.n_players, game.state_dim), x.dtype)
    return -dfdx, costate_dynamics(game, x, zero, u)


def _interleave(grid, middle):
    """Grid-point values `(K + 1, ...)` and step-midpoint values `(K, ...)` in time order,
    `(2K + 1, ...)`."""
    pairs = jnp.stack([grid[:-1], middle], 1).reshape(-1, *grid.shape[1:])
    return jnp.concatenate([pairs, grid[-1:]])


def _rk4_affine_step(start, middle, end, h):
    """One RK4 step of `lambda' = lambda M(t) + b(t)` with step `h` (negative: backward)
    as the affine map `lambda -> lambda Phi + c` it is; `start`, `middle`, `end` are the
    `(M, b)` at the step's first, middle and last time. Returns `(Phi (n, n), c (P, n))`.
    """
    (m1, b1), (mm, bm), (m4, b4) = start, middle, end
    eye = jnp.eye(m1.shape[-1], dtype=m1.dtype)
    # stage k_j = lambda P_j + q_j
    p1, q1 = m1, b1
    p2, q2 = rows_times(eye + 0.5 * h * p1, mm), rows_times(0.5 * h * q1, mm) + bm
    p3, q3 = rows_times(eye + 0.5 * h * p2, mm), rows_times(0.5 * h * q2, mm) + bm
    p4, q4 = rows_times(eye + h * p3, m4), rows_times(h * q3, m4) + b4
    phi = eye + h / 6 * (p1 + 2 * p2 + 2 * p3 + p4)
    return phi, h / 6 * (q1 + 2 * q2 + 2 * q3 + q4)


def compliance_score(
    game: AbstractGame,
    y: Float[Array, "players 4"],
    x0: Float[Array, " state"],
    t0: Float[ArrayLike, ""],
    steps: int = DEFAULT_STEPS,
) -> Float[Array, ""]:
    """The PMP-compliance score `a` of one candidate (module docstring).

    **Arguments:**
    - `game`: the intersection game (or another whose players own `(position, speed)`).
    - `y`: the predicted structure `(P, 4)` at `(x0, t0)`.
    - `x0`, `t0`: the candidate game start.
    - `steps`: RK4 steps on `[t0, T]`.

    **Returns:** the score (scalar; 0 for `t0 >= T`).
    """
    dtype = jnp.result_type(game.horizon)
    y = jnp.asarray(y, dtype)
    x0 = jnp.asarray(x0, dtype)
    T = game.horizon
    t0 = jnp.minimum(jnp.asarray(t0, dtype), T)
    h = (T - t0) / steps
    xs = integrate_fixed(diffrax.ODETerm(_Forward(y)), RK4(), x0, t0, T, steps, game, save_steps=True)
    # the step's grid points (even indices) and midpoints (odd), where RK4 evaluates
    lam_all = predicted_costate_trajectory(game, y, t0 + 0.5 * h * jnp.arange(2 * steps + 1))
    lam_hat = lam_all[::2]
    controls = jax.vmap(lambda x, lam: equilibrium_controls(game, x, lam))
    u_grid = controls(xs, lam_hat)
    # x_hat at the midpoints: cubic Hermite interpolation of the forward solution
    fs = jax.vmap(game.dynamics)(xs, u_grid)
    x_mid = 0.5 * (xs[:-1] + xs[1:]) + h / 8 * (fs[:-1] - fs[1:])
    x_all = _interleave(xs, x_mid)
    u_all = _interleave(u_grid, controls(x_mid, lam_all[1::2]))
    m, b = jax.vmap(lambda x, u: _affine_costate_field(game, x, u))(x_all, u_all)
    # step k goes back from t_{k+1} to t_k: all steps' affine maps at once
    phi, c = jax.vmap(lambda *mb: _rk4_affine_step(*mb, -h))(
        (m[2::2], b[2::2]), (m[1::2], b[1::2]), (m[:-2:2], b[:-2:2])
    )

    def back(lam, step):
        lam = rows_times(lam, step[0]) + step[1]
        return lam, lam

    _, lam_back = jax.lax.scan(back, lam_hat[-1], (phi, c), reverse=True)
    lam_tilde = jnp.concatenate([lam_back, lam_hat[-1:]])
    d_idx, v_idx = _own_indices(game)
    players = np.arange(game.n_players)
    diff = (lam_hat - lam_tilde)[:, players[:, None], np.stack([d_idx, v_idx], -1)]
    return jnp.sqrt(h * jnp.sum(diff**2))


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=None)  # counts compilations (tests read the count)
def _scores(predict_structure, game, x0, times, steps):
    def one(x, t):
        return compliance_score(game, predict_structure(x, t), x, t, steps)

    scores = jax.vmap(jax.vmap(one, (None, 0)), (0, None))(x0, times)
    return jnp.where(times[None, :] < game.horizon, scores, -jnp.inf)


def _checked(game, x0, times, steps, batch_dims):
    dtype = jnp.result_type(game.horizon)
    x0 = jnp.asarray(x0, dtype)
    times = jnp.asarray(times, dtype)
    lead = ("R", "C")[-batch_dims:] if batch_dims == 1 else ("R", "C")
    want = f"({', '.join(lead)}, {game.state_dim})"
    if x0.ndim != batch_dims + 1 or x0.shape[-1] != game.state_dim:
        raise ValueError(f"acquisition_scores: x0 must have shape {want}, got {x0.shape}")
    if times.ndim != 1:
        raise ValueError(f"acquisition_scores: times must have shape (S,), got {times.shape}")
    if not (bool(jnp.all(jnp.isfinite(x0))) and bool(jnp.all(jnp.isfinite(times)))):
        raise ValueError("acquisition_scores: x0 and times must be finite")
    if bool(jnp.any(times < 0)):
        raise ValueError("acquisition_scores: times must be >= 0")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"acquisition_scores: steps must be an integer >= 1, got {steps!r}")
    return x0, times


def acquisition_scores(
    predict_structure: Callable,
    game: AbstractGame,
    x0: Float[ArrayLike, "candidates state"],
    times: Float[ArrayLike, " times"],
    steps: int = DEFAULT_STEPS,
) -> Float[Array, "candidates times"]:
    """PMP-compliance scores of every candidate start `(x0[c], times[s])`, one compiled
    call.

    **Arguments:**
    - `predict_structure`: `(x (n,), t ()) -> y (P, 4)`, e.g. a `CostateNetwork`'s
      `structure` method (a bound method of an `eqx.Module` is a pytree: retraining does
      not recompile).
    - `game`: the game.
    - `x0`: candidate initial states `(C, n)`.
    - `times`: candidate start times `(S,)` (the paper's `T0`); a time `>= T` scores
      `-inf` (no game left to solve).
    - `steps`: RK4 steps on each `[t0, T]`.

    **Returns:** scores `(C, S)`, higher = less PMP-compliant.
    """
    x0, times = _checked(game, x0, times, steps, 1)
    return _scores(predict_structure, game, x0, times, steps)


@eqx.filter_jit
def _scores_many(models, game, x0, times, steps):
    return eqx.filter_vmap(lambda m, x: _scores(m.structure, game, x, times, steps))(models, x0)


def acquisition_scores_many(
    models,
    game: AbstractGame,
    x0: Float[ArrayLike, "runs candidates state"],
    times: Float[ArrayLike, " times"],
    steps: int = DEFAULT_STEPS,
) -> Float[Array, "runs candidates times"]:
    """`acquisition_scores` of `R` stacked co-state networks, each on its own candidates,
    in one compiled call.

    **Arguments:**
    - `models`: `R` stacked models with a `structure(x, t)` method (`CostateNetwork`).
    - `game`, `times`, `steps`: as `acquisition_scores`.
    - `x0`: `(R, C, n)`, run `r`'s candidates `x0[r]`.

    **Returns:** `(R, C, S)`.
    """
    x0, times = _checked(game, x0, times, steps, 2)
    return _scores_many(models, game, x0, times, steps)
