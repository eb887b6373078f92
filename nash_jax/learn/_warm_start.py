"""Warm starts for `solve` from a learned model (docs/LEARNING.md, "Models as warm starts").

A model trained on solved equilibria predicts each state's co-states; rolled out in closed
loop from the state (both players on the game's own control law at the predicted
co-states), it gives a whole trajectory, states and co-states, which `solve` reads its
shooting unknowns off like any other warm start. Where the model is good, Newton starts
a few steps from the equilibrium; where it is not, the warm start does not converge
within `SolverOptions.warm_start_iterations` and the cold search runs as without it.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from .._game import AbstractGame
from .._pmp import equilibrium_controls
from .._solver._integrate import RK4, integrate_fixed
from .._solver._warm_starts import WarmStart
from .._x64 import enable_x64, float64_game
from ._models import AbstractPolicyModel, model_count

STEPS = 120
"""RK4 steps of the roll-out on `[t0, T]` (every one saved): a multiple of `solve`'s
default segment count, so that its segment starts lie on the roll-out's points."""


def _rollouts_of(model, game, x0, t0, steps: int):
    T = jnp.asarray(game.horizon, x0.dtype)

    def costate(x, t):
        return model.costate(x, t).astype(x.dtype)

    def field(t, x, args):
        return game.dynamics(x, equilibrium_controls(game, x, costate(x, t)))

    def one(x, t):
        xs = integrate_fixed(diffrax.ODETerm(field), RK4(), x, t, T, steps, save_steps=True)
        ts = t + (T - t) * jnp.arange(steps + 1) / steps
        return ts, xs, jax.vmap(costate)(xs, ts)

    return jax.vmap(one)(x0, t0)


_rollouts = eqx.filter_jit(_rollouts_of)


@eqx.filter_jit
def _stacked_rollouts(models, game, x0, t0, steps: int):
    """`_rollouts` of each model of a stack `(M,)` from its own states `(M, G, n)`."""
    return eqx.filter_vmap(lambda m, x, t: _rollouts_of(m, game, x, t, steps), in_axes=(eqx.if_array(0), 0, 0))(
        models, x0, t0
    )


def stacked_model_warm_start(models: AbstractPolicyModel, game: AbstractGame, x0, t0) -> WarmStart:
    """`model_warm_start` of every model of a stack from its own states, in one compiled
    call (the active learners' solves: each run's games warm-started from its own network).

    **Arguments:**
    - `models`: a stack of `M` models (`stack_models`).
    - `game`: the game.
    - `x0`: states `(M, G, n)`, `G` per model.
    - `t0`: their initial times `(M, G)` in `[0, T)`.

    **Returns:** a `WarmStart` of `M * G` rows, model-major (row `m * G + g` is model `m`'s
    roll-out from `x0[m, g]`).

    **Raises:** `ValueError` for an unstacked model or shapes that do not match.
    """
    M = model_count(models) if isinstance(models, AbstractPolicyModel) else None
    if M is None:
        raise ValueError("stacked_model_warm_start: `models` must be a stack of AbstractPolicyModels")
    game, x0, t0 = _checked("stacked_model_warm_start", models, game, x0, t0, f"{M}, G", stacked=True)
    ts, states, costates = _stacked_rollouts(models, game, jnp.asarray(x0), jnp.asarray(t0), STEPS)
    rows = M * x0.shape[1]
    flat = lambda a: a.reshape(rows, *a.shape[2:])  # noqa: E731
    return WarmStart(flat(ts), flat(states), flat(costates), jnp.full(rows, -1))


def _checked(name: str, model, game, x0, t0, lead: str, *, stacked: bool):
    """The float64 game and `x0`, `t0` as float arrays, `t0` broadcast to `x0`'s leading
    shape (`(N,)`; for a stack of `M` models `(M, G)`, which `t0` must have); `ValueError`
    naming `name` for a model of another player count, a non-finite `x0` or one of
    another shape (`(lead, n)`), or a `t0` outside `[0, T)` or of another shape."""
    enable_x64()
    game = float64_game(game)
    n = game.state_dim
    x0 = np.asarray(x0, dtype=float)
    M = model_count(model) if stacked else None
    if x0.ndim != (3 if stacked else 2) or x0.shape[-1] != n or (stacked and x0.shape[0] != M) or not np.all(np.isfinite(x0)):
        raise ValueError(f"{name}: `x0` must be finite with shape ({lead}, {n}), got {x0.shape}")
    if len(model.player_states) != game.n_players:
        raise ValueError(f"{name}: `model` is for {len(model.player_states)} players, `game` has {game.n_players}")
    T = float(np.asarray(game.horizon))
    t0 = np.asarray(t0, dtype=float)
    shapes = (x0.shape[:-1],) if stacked else ((), x0.shape[:-1])
    if t0.shape not in shapes or not np.all((t0 >= 0) & (t0 < T)):
        allowed = f"{x0.shape[:-1]}" if stacked else f"a scalar or {x0.shape[:-1]}"
        raise ValueError(f"{name}: `t0` must be {allowed} in [0, T) = [0, {T:g})")
    return game, x0, np.broadcast_to(t0, x0.shape[:-1])


def model_warm_start(
    model: AbstractPolicyModel,
    game: AbstractGame,
    x0: Float[ArrayLike, "N n"],
    t0: Float[ArrayLike, ""] | Float[ArrayLike, " N"] = 0.0,
) -> WarmStart:
    """A warm start for `solve` from a learned model: from each state, the closed-loop
    trajectory in which every player plays the game's control law
    (`nash_jax.equilibrium_controls`) at the model's co-states `model.costate(x, t)`,
    and those co-states along it (RK4, `STEPS` steps on `[t0, T]`, in float64; the
    model evaluates in its own precision).

    `solve(game, x0, t0, warm_start=model)` calls this itself; call it to reuse one
    prediction, or to combine it with other warm starts in a list.

    **Arguments:**
    - `model`: one trained model (not a stack), e.g. a `CostateNetwork` or a
      `ValueNetwork` trained on equilibria of `game`.
    - `game`: the game whose equilibria it predicts (dynamics, control law, horizon).
    - `x0`: initial states `(N, n)`.
    - `t0`: initial times in `[0, T)`, a scalar or `(N,)`.

    **Returns:** a `WarmStart` with `STEPS + 1` points per state; `source` is -1 (no solved
    state) and rows whose roll-out is not finite are left so (`solve` gives those states
    no start from them).

    **Raises:** `ValueError` for a stack of models, a model of another state size, or bad
    `x0` / `t0`.
    """
    if not isinstance(model, AbstractPolicyModel) or model_count(model) is not None:
        raise ValueError("model_warm_start: `model` must be one (unstacked) AbstractPolicyModel")
    game, x0, t0 = _checked("model_warm_start", model, game, x0, t0, "N", stacked=False)
    ts, states, costates = _rollouts(model, game, jnp.asarray(x0), jnp.asarray(t0), STEPS)
    return WarmStart(ts, states, costates, jnp.full(x0.shape[0], -1))
