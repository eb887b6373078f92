"""Inverse games: game parameters from observed trajectories, by gradient descent through
the equilibrium (`differentiable_equilibrium`)."""

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float

from .._game import AbstractGame
from .._solver._solve import SolverOptions, solve
from .._x64 import enable_x64, float64_game
from ._differentiable import DifferentiableEquilibrium, differentiable_equilibrium


class GameFit(eqx.Module):
    """The result of `fit_game`.

    Fields (`B` interactions, `S` optimiser steps):
    - `game`: the game with its free fields fitted (the others as given).
    - `x0 (B, n)`: the initial states used at the end (fitted, or as given).
    - `loss (S + 1,)`: the mean squared state mismatch before each step and, last, at the
      fitted parameters.
    - `valid (S + 1,)`: how many interactions had a usable gradient at that evaluation
      (`gradient_ok`); the others were left out of the loss.
    - `resolved (S + 1,)`: whether `nash_jax.solve` chose the equilibria afresh there.
    - `history`: the free fields' values before each step and, last, the fitted ones:
      `{name: (S + 1, *shape)}`.
    - `equilibria`: a `DifferentiableEquilibrium` (leading axis `B`) at the fitted
      parameters.
    """

    game: AbstractGame
    x0: Float[Array, "B n"]
    loss: Float[Array, " steps"]
    valid: Array
    resolved: Array
    history: dict[str, Array]
    equilibria: DifferentiableEquilibrium


def _free_mask(game: AbstractGame, free: Sequence[str], fit_initial_states: bool):
    """A pytree like `game`, True at the leaves of the fields named in `free`."""
    if isinstance(free, str):
        free = (free,)
    free = tuple(free)
    if not free and not fit_initial_states:
        raise ValueError(
            "fit_game: nothing to fit: `free` names no field and `fit_initial_states` is False"
        )
    accepted = sorted(
        f for f in game.__dataclass_fields__ if eqx.is_inexact_array(getattr(game, f, None))
    )
    for name in free:
        if name not in accepted:
            raise ValueError(
                f"fit_game: `free` entry {name!r} is not a float field of "
                f"{type(game).__name__}; accepted: {accepted}"
            )
    mask = jax.tree.map(lambda _: False, game)
    return eqx.tree_at(lambda g: [getattr(g, n) for n in free], mask, replace=[True] * len(free))


def _interp_states(times, ts, states):
    """States `(K, n)` on the grid `ts` at `times (K_obs,)`, linearly interpolated."""
    return jax.vmap(lambda col: jnp.interp(times, ts, col), in_axes=1, out_axes=1)(states)


def _mismatch(diff_game, x0, t0, static_game, times, observations, weights, warm, settings):
    """Mean weighted squared state mismatch at the observed times over the interactions
    whose equilibrium has a usable gradient; aux: the equilibria and each interaction's
    mean mismatch (inf where the gradient is not usable), not differentiated."""
    game = eqx.combine(diff_game, static_game)
    eq = jax.vmap(lambda x, t, w: differentiable_equilibrium(game, x, t, w, **settings))(
        x0, t0, warm
    )
    pred = jax.vmap(_interp_states)(times, eq.ts, eq.states)
    err = jnp.sum(weights * (pred - observations) ** 2, axis=-1)  # (B, K_obs)
    ok = eq.gradient_ok
    count = jnp.maximum(jnp.sum(ok), 1) * err.shape[1]
    loss = jnp.sum(jnp.where(ok[:, None], err, 0.0)) / count
    per_interaction = jnp.where(ok, jnp.mean(err, axis=1), jnp.inf)
    return loss, jax.lax.stop_gradient((eq, per_interaction))


@eqx.filter_jit
def _mismatch_and_grad(game, x0, t0, times, observations, weights, warm, settings):
    """`_mismatch` and its gradient in every float field of `game`, in `x0` and in `t0`
    (one reverse pass; the fields to fit are picked afterwards, so one compiled program
    serves every choice of free parameters)."""
    diff_game, static_game = eqx.partition(game, eqx.is_inexact_array)
    (loss, (eq, per_interaction)), grads = jax.value_and_grad(
        _mismatch, argnums=(0, 1, 2), has_aux=True
    )(diff_game, x0, t0, static_game, times, observations, weights, warm, settings)
    return loss, eq, grads, per_interaction


class _Coordinates(eqx.Module):
    """The fitted quantities in optimiser coordinates: the free fields (log or raw) and
    the initial states' offsets in units of `x0_scale` (or None)."""

    free: AbstractGame  # only the free leaves, others None
    dx0: Array | None


def _check(game, times, observations, t0, x0, fit_initial_states, weights, steps, resolve_every):
    n = game.state_dim
    obs = np.asarray(observations, dtype=float)
    if obs.ndim != 3 or obs.shape[2] != n or obs.shape[0] < 1 or obs.shape[1] < 1:
        raise ValueError(
            f"fit_game: `observations` must have shape (B, K_obs, {n}) with B, K_obs >= 1, "
            f"got {obs.shape}"
        )
    if not np.all(np.isfinite(obs)):
        raise ValueError("fit_game: `observations` must be finite")
    B, K_obs = obs.shape[:2]
    times = np.asarray(times, dtype=float)
    if times.shape == (K_obs,):
        times = np.broadcast_to(times, (B, K_obs))
    if times.shape != (B, K_obs):
        raise ValueError(
            f"fit_game: `times` must have shape ({K_obs},) or ({B}, {K_obs}), got {times.shape}"
        )
    t0 = np.asarray(t0, dtype=float)
    t0 = np.full(B, float(t0)) if t0.ndim == 0 else t0
    if t0.shape != (B,):
        raise ValueError(f"fit_game: `t0` must be a scalar or have shape ({B},), got {t0.shape}")
    T = float(game.horizon)
    if not np.all(np.isfinite(t0)) or np.any(t0 < 0) or np.any(t0 >= T):
        raise ValueError(f"fit_game: `t0` must lie in [0, T) = [0, {T}), got {t0}")
    if np.any(times < t0[:, None] - 1e-12) or np.any(times > T + 1e-12):
        raise ValueError(f"fit_game: `times` must lie in [t0, T] = [t0, {T}]")
    if x0 is None:
        if not fit_initial_states and not np.allclose(times[:, 0], t0):
            raise ValueError(
                "fit_game: without `x0`, the first observation must be at `t0` (it is taken "
                "as the initial state) unless `fit_initial_states=True`"
            )
        x0 = obs[:, 0]
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (B, n) or not np.all(np.isfinite(x0)):
        raise ValueError(f"fit_game: `x0` must be finite with shape ({B}, {n}), got {x0.shape}")
    weights = np.ones(n) if weights is None else np.asarray(weights, dtype=float)
    if weights.shape != (n,) or np.any(weights < 0) or not np.any(weights > 0):
        raise ValueError(f"fit_game: `weights` must be ({n},), >= 0 and not all zero")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"fit_game: `steps` must be an integer >= 0, got {steps!r}")
    if resolve_every is not None and (
        isinstance(resolve_every, bool) or not isinstance(resolve_every, int) or resolve_every < 1
    ):
        raise ValueError(
            f"fit_game: `resolve_every` must be None or an integer >= 1, got {resolve_every!r}"
        )
    return times, obs, t0, x0, weights


def fit_game(
    game: AbstractGame,
    times: Float[ArrayLike, " K_obs"] | Float[ArrayLike, "B K_obs"],
    observations: Float[ArrayLike, "B K_obs n"],
    free: Sequence[str],
    *,
    t0: float | Float[ArrayLike, " B"] = 0.0,
    x0: Float[ArrayLike, "B n"] | None = None,
    fit_initial_states: bool = True,
    x0_scale: float = 0.1,
    log_parameters: bool = True,
    weights: Float[ArrayLike, " n"] | None = None,
    optimizer: optax.GradientTransformation | None = None,
    steps: int = 100,
    resolve_every: int | None = 25,
    selection: str = "best_fit",
    options: SolverOptions = SolverOptions(),
    tol: float = 1e-10,
    max_iterations: int = 10,
    batch_size: int | None = 512,
    progress: Callable[[int, float], None] | None = None,
) -> GameFit:
    """Fit the free parameters of `game` to observed trajectories of `B` interactions:
    minimise the mean squared state mismatch at the observed times between the
    observations and the open-loop Nash equilibria, by gradient descent (optax) through
    `differentiable_equilibrium`, all interactions at once under `vmap`.

    Which equilibrium: `nash_jax.solve` chooses each interaction's equilibrium (its
    lowest-cost one, SPEC.md's rule) at the start and every `resolve_every` steps; in
    between each step polishes the previous step's equilibrium at the new parameters
    (Newton from a warm start, so the equilibrium is followed continuously). At a re-solve,
    `selection="best_fit"` keeps, per interaction, whichever of the followed equilibrium
    and `solve`'s choice matches the observations better; `"lowest_cost"` always takes
    `solve`'s choice (the loss can then jump where the lowest-cost equilibrium at the
    current parameters is of another type than the one observed, e.g. the other player
    goes first, and the fit can stay there). An interaction whose polish fails
    (`gradient_ok` False) is left out of that step's loss and makes the next step re-solve.

    **Arguments:**
    - `game`: the game, at the initial values of the free parameters.
    - `times`: observation times in `[t0, T]`, shared `(K_obs,)` or per interaction.
    - `observations`: observed states `(B, K_obs, n)` (noisy, any grid).
    - `free`: names of float fields of the game to fit, e.g. `("theta",)` (per-player
      fields such as `theta` are fitted per player); may be empty when only the initial
      states are fitted.
    - `t0`: the interactions' start time(s).
    - `x0`: initial states `(B, n)`; default the first observations.
    - `fit_initial_states`: fit `x0` too (recommended with noisy data).
    - `x0_scale`: the fitted initial states move in units of this (so with `adam(lr)` a
      step moves them by about `lr * x0_scale`).
    - `log_parameters`: fit the free fields in log coordinates (they must be > 0): steps
      are relative, and parameters of different scales share one learning rate.
    - `weights`: per state entry weight of the squared mismatch, default ones.
    - `optimizer`: an optax optimiser, default `optax.adam(0.05)`. Its update runs outside
      the compiled program, so a new optimiser does not recompile anything.
    - `steps`: optimiser steps.
    - `resolve_every`: re-run `nash_jax.solve` every so many steps (`None`: only at the
      start and after a failed polish).
    - `selection`: `"best_fit"` or `"lowest_cost"`, see above.
    - `options`, `batch_size`: passed to `nash_jax.solve`; `options` also sets the
      discretisation of the polish. `tol`, `max_iterations`: of the polish.
    - `progress`: optional callback `progress(step, loss)` after each step.

    **Returns:** a `GameFit`.

    **Raises:** `ValueError` for a malformed argument.
    """
    enable_x64()
    times, obs, t0, x0, weights = _check(
        game, times, observations, t0, x0, fit_initial_states, weights, steps, resolve_every
    )
    if selection not in ("best_fit", "lowest_cost"):
        raise ValueError(
            f"fit_game: `selection` must be 'best_fit' or 'lowest_cost', got {selection!r}"
        )
    if not (isinstance(x0_scale, (int, float)) and x0_scale > 0):
        raise ValueError(f"fit_game: `x0_scale` must be > 0, got {x0_scale!r}")
    game = float64_game(game)
    mask = _free_mask(game, free, fit_initial_states)
    free_part, rest = eqx.partition(game, mask)
    if log_parameters:
        if not all(np.all(np.asarray(a) > 0) for a in jax.tree.leaves(free_part)):
            raise ValueError("fit_game: with `log_parameters=True` the free fields must be > 0")
        free_part = jax.tree.map(jnp.log, free_part)
    x0_init = jnp.asarray(x0, jnp.float64)
    coords = _Coordinates(free_part, jnp.zeros_like(x0_init) if fit_initial_states else None)
    optimizer = optax.adam(0.05) if optimizer is None else optimizer
    opt_state = optimizer.init(coords)
    settings = dict(options=options, tol=tol, max_iterations=max_iterations)
    data = tuple(jnp.asarray(a, jnp.float64) for a in (t0, times, obs, weights))

    def current(c: _Coordinates):
        free_values = jax.tree.map(jnp.exp, c.free) if log_parameters else c.free
        x = x0_init if c.dx0 is None else x0_init + x0_scale * c.dx0
        return eqx.combine(free_values, rest), x

    def coordinate_grads(c: _Coordinates, g_game, g_x0):
        g_free = eqx.filter(g_game, mask)
        if log_parameters:  # d/d log p = p d/dp
            g_free = jax.tree.map(lambda g, p: g * jnp.exp(p), g_free, c.free)
        return _Coordinates(g_free, None if c.dx0 is None else x0_scale * g_x0)

    names = (free,) if isinstance(free, str) else tuple(free)
    losses, valid, resolved, history = [], [], [], {name: [] for name in names}
    warm = None
    for step in range(steps + 1):
        g, x = current(coords)
        for name in names:
            history[name].append(np.asarray(getattr(g, name)))
        fresh = warm is None or (resolve_every is not None and step % resolve_every == 0)
        if fresh:
            chosen = _Grid.of(solve(g, np.asarray(x), t0, options=options, batch_size=batch_size))
            if warm is not None and selection == "best_fit":
                # per interaction, the followed equilibrium or solve's, whichever fits
                _, eq_new, _, err_new = _mismatch_and_grad(g, x, *data, chosen, settings)
                _, eq_old, _, err_old = _mismatch_and_grad(g, x, *data, warm, settings)
                keep = np.asarray(err_old < err_new)
                chosen = jax.tree.map(
                    lambda a, b: jnp.where(keep.reshape(-1, *([1] * (a.ndim - 1))), a, b),
                    _Grid.of(eq_old), _Grid.of(eq_new),
                )
            warm = chosen
        args = (g, x, *data, warm, settings)
        # (the last evaluation needs no gradient, but one program for all keeps the
        # compile count at one)
        loss, eq, (g_game, g_x0, _), _ = _mismatch_and_grad(*args)
        if step < steps:
            # the optimiser's update runs outside the compiled program, so a new optimiser
            # (new closures) does not recompile the equilibrium's gradient
            grads = coordinate_grads(coords, g_game, g_x0)
            updates, opt_state = optimizer.update(grads, opt_state, coords)
            coords = eqx.apply_updates(coords, updates)
        losses.append(float(loss))
        valid.append(int(np.sum(np.asarray(eq.gradient_ok))))
        resolved.append(fresh)
        if progress is not None and step < steps:
            progress(step, float(loss))
        # follow the equilibrium; after a failed polish re-solve (once: not again right
        # after a re-solve, where the failing interactions stay left out)
        warm = None if (valid[-1] < obs.shape[0] and not fresh) else _Grid.of(eq)
    g, x = current(coords)
    return GameFit(
        game=g,
        x0=x,
        loss=jnp.asarray(losses),
        valid=jnp.asarray(valid),
        resolved=jnp.asarray(resolved),
        history={name: jnp.asarray(np.stack(v)) for name, v in history.items()},
        equilibria=eq,
    )


class _Grid(eqx.Module):
    ts: Array
    states: Array
    costates: Array

    @classmethod
    def of(cls, solution):
        return cls(*(jnp.asarray(a) for a in (solution.ts, solution.states, solution.costates)))
