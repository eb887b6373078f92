"""The PMP-compliance acquisition function of the paper's active learning (Eq.
"acquisition"; SPEC.md: Active learning).

For a candidate game start `(x0, t0)` and a model predicting the co-state structure
`y_hat(x0, t0)`:

1. `lambda_hat(t)`, `t in [t0, T]`: the co-state trajectory rebuilt from `y_hat`
   (`structured_costate`; each player's own entries `(d_i, v_i)`, the others zero);
2. `x_hat`: the predicted controls `u_hat_i(t) = argmax H_i` (the game's control law at
   `lambda_hat(t)`) rolled forward from `x0` (RK4, `steps` equal steps on `[t0, T]`);
3. `lambda_tilde`: the game's co-state dynamics `lambda_i' = -grad_x H_i` (`nash_jax.
   costate_dynamics`, autodiff) integrated backward from `(x_hat(T), lambda_hat(T))` along
   the same controls (the state is integrated back with them, so it retraces `x_hat`);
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
from .._integrate import RK4, integrate_fixed
from .._pmp import costate_dynamics, equilibrium_controls
from ._structured_costate import structured_costate

DEFAULT_STEPS = 50
"""RK4 steps on `[t0, T]` of the forward roll-out and the backward co-state integration
(0.06 s on the full horizon). Measured on 50 states x 31 start times scored by a trained
co-state network (docs/RESULTS.md): against 300 steps, Spearman rank correlation 0.993 and 9
of the 10 top-ranked states the same (100 steps: 0.999, 10 of 10), at about half the time
of 100 steps."""


def _own_indices(game: AbstractGame) -> tuple[np.ndarray, np.ndarray]:
    """Indices of each player's own position and speed in the joint state, `(P,)` each."""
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


class _Backward(eqx.Module):
    """`(x, lambda)' = (f(x, u_hat(t)), -grad_x H(x, lambda, u_hat(t)))`."""

    y: Float[Array, "players 4"]

    def __call__(self, t, z, game):
        x, lam = z
        lam_hat = predicted_costate_trajectory(game, self.y, t[None])[0]
        u = equilibrium_controls(game, x, lam_hat)
        return game.dynamics(x, u), costate_dynamics(game, x, lam, u)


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
    solver = RK4()
    xs = integrate_fixed(diffrax.ODETerm(_Forward(y)), solver, x0, t0, T, steps, game, save_steps=True)
    lam_hat = predicted_costate_trajectory(game, y, jnp.linspace(t0, T, steps + 1))
    z_T = (xs[-1], lam_hat[-1])
    _, lam_back = integrate_fixed(diffrax.ODETerm(_Backward(y)), solver, z_T, T, t0, steps, game, save_steps=True)
    lam_tilde = lam_back[::-1]
    d_idx, v_idx = _own_indices(game)
    players = np.arange(game.n_players)
    diff = (lam_hat - lam_tilde)[:, players[:, None], np.stack([d_idx, v_idx], -1)]
    dt = (T - t0) / steps
    return jnp.sqrt(dt * jnp.sum(diff**2))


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
