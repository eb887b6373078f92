"""Closed-loop control with learned models, and the co-state prediction error (SPEC.md:
"Closed loop: both players use the learned model; u_i = clip(0.5 lambda_hat_i[v_i], -5,
10); time step 0.03 s over [0, T]"; paper, Case Study: "Closed-loop control", Fig. 3b).

Every player acts on the same model's current co-state at each step and holds its control
for `dt` (zero-order hold). The dynamics `d_i' = v_i`, `v_i' = u_i` are integrated exactly
over a step (`d += v dt + u dt^2 / 2`, `v += u dt`). One compiled `lax.scan` over the steps,
`vmap`ped over initial states and over a stack of models, the states split over the local
devices (one per CPU core by default; see the package docstring).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._game import AbstractGame
from .._solver._devices import device_mesh, map_over_devices
from ._models import AbstractPolicyModel, model_count, require_intersection, stack_models
from ._normalisation import DTYPE

CONTROL_PERIOD = 0.03
"""The paper's control period (s) of the closed loop (SPEC.md), the default `dt`."""


class ClosedLoopResult(eqx.Module):
    """Closed-loop rollouts of `M` models from `N` initial states over `K` instants.

    - `times (K,)`: `t0, t0 + dt, ..., T`.
    - `states (M, N, K, n)`; `controls (M, N, K - 1, P)` (held over each step).
    - `collided (M, N)`: SPEC.md's collision: at some instant at least two players'
      positions lie in `game.collision_zone()` (both `d_1`, `d_2` in `[34.25, 38.75]`).
    - `min_gap (M, N)`: the closest approach to a collision, in metres: per instant, each
      player's distance from its position to the zone interval (0 inside); the gap is the
      second smallest of these (two players: the larger one, i.e. the L-infinity distance
      of `(d_1, d_2)` to the collision square); minimum over the instants. 0 iff
      `collided`.
    - `collision_percent (M,)`: `100 * mean(collided)` over the states.
    """

    times: Float[Array, " K"]
    states: Float[Array, "M N K state"]
    controls: Float[Array, "M N K1 players"]
    collided: Bool[Array, "M N"]
    min_gap: Float[Array, "M N"]
    collision_percent: Float[Array, " M"]


@eqx.filter_jit
def _rollouts(models, game, x0, t0, dt, n_steps: int):
    pos = np.asarray([ps[0] for ps in game.player_states])
    vel = np.asarray([ps[1] for ps in game.player_states])
    lo, hi = (jnp.asarray(a, DTYPE) for a in game.collision_zone())
    times = t0 + dt * jnp.arange(n_steps + 1, dtype=DTYPE)

    def one(model, x):
        def step(x, t):
            u = model.controls(x, t, game)
            d, v = x[pos], x[vel]
            x_next = x.at[pos].set(d + v * dt + 0.5 * u * dt * dt).at[vel].set(v + u * dt)
            return x_next, (x_next, u)

        _, (xs, us) = jax.lax.scan(step, x, times[:-1])
        return jnp.concatenate([x[None], xs]), us

    def per_state(x, models):
        return eqx.filter_vmap(lambda model: one(model, x))(models)

    # the states split over the local devices
    states, controls = map_over_devices(device_mesh(), per_state, x0, shared=(models,))
    states, controls = (jnp.swapaxes(a, 0, 1) for a in (states, controls))  # (M, N, ...)
    d = states[..., pos]  # (M, N, K, P)
    dist = jnp.maximum(jnp.maximum(lo - d, d - hi), 0.0)
    gap = jnp.sort(dist, axis=-1)[..., 1]  # second smallest: two players in the zone
    inside = jnp.sum((d >= lo) & (d <= hi), axis=-1) >= 2
    collided = jnp.any(inside, axis=-1)
    return ClosedLoopResult(
        times=times,
        states=states,
        controls=controls,
        collided=collided,
        min_gap=jnp.min(gap, axis=-1),
        collision_percent=100.0 * jnp.mean(collided.astype(DTYPE), axis=-1),
    )


def _as_stack(models):
    if not isinstance(models, AbstractPolicyModel):
        raise ValueError(f"expected a policy model or a stack of them, got {type(models).__name__}")
    return stack_models([models]) if model_count(models) is None else models


def closed_loop(
    models: AbstractPolicyModel,
    game: AbstractGame,
    x0: Float[Array, "N state"],
    *,
    dt: float = CONTROL_PERIOD,
    t0: float = 0.0,
) -> ClosedLoopResult:
    """Roll out every model of a stack in closed loop from every initial state (module
    docstring).

    **Arguments:**
    - `models`: a stack of `M` models (`stack_models`, `train_many`), or one model (`M = 1`).
    - `game`: the intersection game (control bounds, collision zone, `T`).
    - `x0`: initial states `(N, n)`.
    - `dt`: the control period (s), `> 0`, with `(T - t0) / dt` an integer (to 1e-6).
    - `t0`: start time in `[0, T)`.

    **Returns:** a `ClosedLoopResult`.

    **Raises:** `ValueError` for bad `x0`, `dt` or `t0`, or a game other than the
    intersection.
    """
    require_intersection(game, "closed_loop")
    models = _as_stack(models)
    T = float(np.asarray(game.horizon))
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 2 or x0.shape[1] != game.state_dim or not np.all(np.isfinite(x0)):
        raise ValueError(f"closed_loop: `x0` must be finite with shape (N, {game.state_dim}), got {x0.shape}")
    if not 0.0 <= t0 < T:
        raise ValueError(f"closed_loop: `t0` must lie in [0, T) = [0, {T:g}), got {t0!r}")
    steps = (T - t0) / dt if dt > 0 else np.nan
    if not (dt > 0 and abs(steps - round(steps)) < 1e-6):
        raise ValueError(f"closed_loop: `dt` must be > 0 and divide T - t0 = {T - t0:g}, got {dt!r}")
    return _rollouts(models, game, jnp.asarray(x0, DTYPE), jnp.asarray(t0, DTYPE), jnp.asarray(dt, DTYPE),
                     int(round(steps)))  # fmt: skip


@eqx.filter_jit
def _costates_at(models, x, t):
    return eqx.filter_vmap(lambda m: jax.vmap(m.costate)(x, t))(models)


def costate_error(
    models: AbstractPolicyModel,
    split: dict,
    game: AbstractGame,
    times,
) -> Float[Array, "M players 2"]:
    """The co-state prediction error at current time (paper, Fig. 3b): per model, player
    `i` and own component `(d_i, v_i)`, the mean over the split's valid grid samples
    `(x*(t), t)` of `(lambda_hat_i(x*(t), t) - lambda_i*(t))^2` against the BVP co-state.

    **Arguments:**
    - `models`: a stack of `M` models, or one model (`M = 1`).
    - `split`: a loaded split (`grid_states`, `grid_costates`, `grid_index`).
    - `game`: the intersection game (`player_states`).
    - `times`: the grid `(S,)` (`ds.times`).

    **Returns:** `(M, P, 2)` mean squared errors (float32).
    """
    models = _as_stack(models)
    for k in ("grid_states", "grid_costates", "grid_index"):
        if k not in split:
            raise ValueError(f"costate_error: `split` lacks {k!r}")
    times = np.asarray(times, dtype=float)
    index = np.asarray(split["grid_index"])
    if times.shape != (index.shape[1],):
        raise ValueError(f"costate_error: `times` must have shape ({index.shape[1]},), got {times.shape}")
    x = np.asarray(split["grid_states"], dtype=float)
    lam = np.asarray(split["grid_costates"], dtype=float)
    valid = (index >= 0) & np.all(np.isfinite(x), -1) & np.all(np.isfinite(lam), (-1, -2))
    rows, cols = np.nonzero(valid)
    if rows.size == 0:
        raise ValueError("costate_error: the split has no valid samples")
    P = game.n_players
    own = np.asarray(game.player_states)  # (P, 2)
    truth = lam[rows, cols][:, np.arange(P)[:, None], own]  # (S, P, 2)
    pred = _costates_at(models, jnp.asarray(x[rows, cols], DTYPE), jnp.asarray(times[cols], DTYPE))
    pred = pred[:, :, np.arange(P)[:, None], own]  # (M, S, P, 2)
    return jnp.mean((pred - jnp.asarray(truth, DTYPE)) ** 2, axis=1)
