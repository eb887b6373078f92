"""`solve(..., warm_start=)`: Newton from given trajectories first, the cold tiers only
where that fails (issue: warm-started solves; docs/SOLVER.md, "Warm starts")."""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
import pytest

import nash_jax
from nash_jax import GuessStatus

X0 = np.array([(15.0, 25.0, 20.0, 18.0), (19.5, 23.5, 15.5, 18.5), (17.0, 20.0, 18.0, 21.0),
               (16.0, 22.0, 16.5, 22.5)])  # fmt: skip


@pytest.fixture(scope="module")
def cold(game):
    return jax.tree.map(np.asarray, nash_jax.solve(game, X0))


def test_a_solution_as_its_own_warm_start_converges_at_once_without_the_tiers(game, cold) -> None:
    G = sum(len(t) for t in game.guess_controls())
    eq = jax.tree.map(np.asarray, nash_jax.solve(game, X0, warm_start=cold))
    assert eq.converged.all() and np.all(eq.guess == G)
    assert np.all(eq.guess_status[:, :G] == GuessStatus.NOT_RUN)  # no cold tier ran
    assert np.all(eq.guess_iterations[:, G] <= 2)
    np.testing.assert_allclose(eq.values, cold.values, rtol=1e-9)
    np.testing.assert_allclose(eq.costates, cold.costates, rtol=1e-7, atol=1e-9)


def test_a_receding_horizon_step_follows_the_equilibrium_from_the_shifted_trajectory(game, cold) -> None:
    """From `x*(0.5)` at `t0 = 0.5`, warm-started from the solution on `[0, T]`: a few
    Newton steps to the equilibrium of the game on `[0.5, T]`, whose values are the
    cost-to-go of the first solution (to the grids' difference) and what a cold solve finds."""
    from nash_jax import data

    k = 50  # t = 0.5 on the 0.01 s grid
    x = cold.states[:, k]
    warm = jax.tree.map(np.asarray, nash_jax.solve(game, x, 0.5, warm_start=cold))
    G = sum(len(t) for t in game.guess_controls())
    assert warm.converged.all() and np.all(warm.guess == G)
    assert np.all(warm.guess_iterations[:, G] <= 5)
    togo = data.equilibria_on_grid(cold, game, np.array([0.0, 0.5])).values[:, 1]
    # two RK4 grids (segments of 0.1 s from 0, of 0.0833 s from 0.5): they differ by the
    # grids' error, a few 1e-3 on values of 10-1500 here
    np.testing.assert_allclose(warm.values, togo, rtol=1e-5, atol=1e-2)
    fresh = jax.tree.map(np.asarray, nash_jax.solve(game, x, 0.5))
    np.testing.assert_allclose(warm.values, fresh.values, rtol=1e-8)


def test_states_without_a_warm_start_fall_back_to_the_guesses(game, cold) -> None:
    states = cold.states.copy()
    states[1, 3, 0] = np.nan  # no warm start for state 1

    partial = eqx.tree_at(lambda e: e.states, cold, states)
    eq = jax.tree.map(np.asarray, nash_jax.solve(game, X0, warm_start=partial))
    G = sum(len(t) for t in game.guess_controls())
    assert eq.converged.all()
    assert eq.guess_status[1, G] == GuessStatus.NOT_RUN and eq.guess[1] < G
    assert np.all(eq.guess[[0, 2, 3]] == G)
    np.testing.assert_allclose(eq.values[1], cold.values[1], rtol=1e-9)


@pytest.mark.parametrize("warm", ["an array", "two of four states", "no costates"])
def test_a_warm_start_without_one_trajectory_per_state_is_refused(game, cold, warm) -> None:
    import types

    warm = {
        "an array": np.zeros(3),
        "two of four states": jax.tree.map(lambda a: a[:2], cold),
        "no costates": types.SimpleNamespace(ts=cold.ts, states=cold.states),
    }[warm]
    with pytest.raises(ValueError, match="warm_start"):
        nash_jax.solve(game, X0, warm_start=warm)


SHIFT = np.array([0.3, -0.2, 0.2, 0.15])  # fresh states next to X0


@pytest.fixture(scope="module")
def cold_shifted(game):
    return jax.tree.map(np.asarray, nash_jax.solve(game, X0 + SHIFT))


def _found_by(totals, eq) -> np.ndarray:
    """Per state, whether its sum `totals` is one a converged start of `eq` reached."""
    found = np.where(eq.guess_converged, eq.guess_values.sum(-1), np.nan)
    return np.any(np.abs(found - totals[:, None]) <= 1e-8 * np.abs(totals[:, None]), axis=1)


def test_a_neighbours_solution_is_a_start_that_reaches_its_kind_of_equilibrium(game, cold, cold_shifted) -> None:
    """Warm-started from the solutions of states next to them (trajectories that do not
    pass through the states: searched on the coarser grid, with full steps, then
    refined), fresh states converge in a few iterations, without the tiers, to an
    equilibrium the cold search finds too: the cold search's choice where the
    neighbour's equilibrium is of the same kind (won from the same guess), the
    neighbour's kind where it is not (the equilibrium is followed, not compared)."""
    G = sum(len(t) for t in game.guess_controls())
    eq = jax.tree.map(np.asarray, nash_jax.solve(game, X0 + SHIFT, warm_start=cold))
    assert eq.converged.all() and np.all(eq.guess == G)
    assert np.all(eq.guess_status[:, :G] == GuessStatus.NOT_RUN)
    assert np.all(eq.guess_iterations[:, G] <= nash_jax.SolverOptions().warm_start_iterations)
    assert np.all(eq.residual < nash_jax.SolverOptions().tol)
    totals = eq.values.sum(1)
    assert _found_by(totals, cold_shifted).all()
    # same kind: the guess that won at the neighbour also reaches the cold search's
    # choice at the shifted state (guesses of one kind, e.g. a gentle and a hard pass of
    # the same order, often land in the same equilibrium, and the first of those that
    # reach the winner at one state need not be the first at the other)
    n = np.arange(len(X0))
    won = np.where(cold_shifted.guess_converged[n, cold.guess],
                   cold_shifted.guess_values[n, cold.guess].sum(-1), np.nan)  # fmt: skip
    best = cold_shifted.values.sum(1)
    same = np.abs(won - best) <= 1e-8 * np.abs(best)
    assert same.sum() >= 2
    np.testing.assert_allclose(eq.values[same], cold_shifted.values[same], rtol=1e-8)


def test_several_warm_starts_keep_the_lowest_and_a_slow_one_runs_the_tiers(game, cold, cold_shifted) -> None:
    """Two sets of warm starts are columns G and G + 1; the lower converged one is kept.
    A warm start that needed more than `warm_start_iterations` does not stand for its
    state: the tiers run and the lowest of all starts is kept."""
    G = sum(len(t) for t in game.guess_controls())
    other = jax.tree.map(lambda a: a[::-1], cold)  # every state from a far state's solution
    eq = jax.tree.map(np.asarray, nash_jax.solve(game, X0 + SHIFT, warm_start=[other, cold]))
    assert eq.converged.all()
    totals = np.where(eq.guess_converged[:, G:G + 2], eq.guess_values[:, G:G + 2].sum(-1), np.inf)
    assert np.all(np.isfinite(totals[:, 1]))
    trusted = eq.guess_status[:, 0] == GuessStatus.NOT_RUN  # a warm start stood for the state
    assert trusted.any()
    np.testing.assert_allclose(eq.values[trusted].sum(1), totals[trusted].min(1), rtol=1e-12)
    assert _found_by(eq.values.sum(1), cold_shifted).all()
    strict = nash_jax.SolverOptions(warm_start_iterations=1)
    slow = jax.tree.map(np.asarray, nash_jax.solve(game, X0 + SHIFT, warm_start=cold, options=strict))
    assert np.all(slow.guess_iterations[:, G] > 1)  # none converges in one step from a neighbour
    assert np.all(slow.guess_status[:, 0] != GuessStatus.NOT_RUN)  # so the tiers ran
    np.testing.assert_allclose(slow.values, cold_shifted.values, rtol=1e-8)


def test_a_bad_warm_start_falls_back_to_the_cold_search(game, cold_shifted) -> None:
    """Finite trajectories nowhere near an equilibrium (the co-states scaled by 50): the
    warm start fails or needs many steps, and the cold search gives its equilibria."""
    bad = eqx.tree_at(lambda e: e.costates, cold_shifted, 50.0 * cold_shifted.costates)
    eq = jax.tree.map(np.asarray, nash_jax.solve(game, X0 + SHIFT, warm_start=bad))
    assert np.all(eq.guess_status[:, 0] != GuessStatus.NOT_RUN)  # the tiers ran everywhere
    assert eq.converged.all()
    np.testing.assert_allclose(eq.values, cold_shifted.values, rtol=1e-8)


def _solved(x0, guess):
    M, K = len(x0), 3
    return {"x0": np.asarray(x0, float), "ts": np.tile(np.linspace(0.0, 1.0, K), (M, 1)),
            "states": np.zeros((M, K, 2)), "costates": np.zeros((M, K, 2, 2)),
            "guess": np.asarray(guess), "converged": np.ones(M, bool)}  # fmt: skip


def test_nearest_warm_starts_give_the_nearest_state_of_each_kind() -> None:
    solved = _solved(np.arange(12.0).reshape(6, 2), [0, 0, 1, 1, 0, 2])
    solved["converged"][1] = False
    ws = nash_jax.nearest_warm_starts(solved, np.array([[0.1, 1.1], [10.0, 11.0]]), k=3, candidates=4)
    # state 0: candidates 0, 2, 3, 4 (1 did not converge): kinds 0, 1, 1, 0
    # state 1 is solved state 5 itself: 5 (kind 2), 4 (kind 0), 3 (kind 1)
    np.testing.assert_array_equal([w.source for w in ws], [[0, 5], [2, 4], [-1, 3]])
    assert np.isfinite(ws[2].ts[1]).all() and not np.isfinite(ws[2].ts[0]).any()  # no third kind
    # without kinds: the k nearest
    del solved["guess"]
    ws = nash_jax.nearest_warm_starts(solved, np.array([[0.1, 1.1]]), k=2)
    np.testing.assert_array_equal([w.source for w in ws], [[0], [2]])


@pytest.mark.parametrize(
    "kwargs, match",
    [(dict(k=0), "`k`"), (dict(k=3, candidates=2), "`candidates`"),
     (dict(x0=np.zeros((2, 3))), "`x0`"), (dict(x0=np.full((1, 2), np.nan)), "`x0`"),
     (dict(t0=np.zeros(3)), "`t0`")],
)  # fmt: skip
def test_nearest_warm_starts_refuse_bad_input(kwargs, match) -> None:
    solved = _solved(np.arange(12.0).reshape(6, 2), [0, 0, 1, 1, 0, 2])
    x0 = kwargs.pop("x0", np.zeros((2, 2)))
    with pytest.raises(ValueError, match=match):
        nash_jax.nearest_warm_starts(solved, x0, **kwargs)
    solved["converged"][:] = False
    with pytest.raises(ValueError, match="no converged"):
        nash_jax.nearest_warm_starts(solved, np.zeros((2, 2)))


class _Oracle:
    """A predictor: anything with `warm_start(game, x0, t0)` and no trajectories."""

    def __init__(self, solution):
        self.solution, self.calls = solution, []

    def warm_start(self, game, x0, t0):
        self.calls.append((np.asarray(x0), np.asarray(t0)))
        return self.solution


def test_a_predictor_is_asked_for_its_warm_start(game, cold) -> None:
    """`warm_start=predictor` calls `predictor.warm_start(game, x0, t0)` once and starts
    from what it returns like from another state's trajectories (on the coarser search
    grid, then refined): here the exact solutions, so the search grid's root next to
    them, refined to the same equilibria, without the tiers."""
    oracle = _Oracle(cold)
    G = sum(len(t) for t in game.guess_controls())
    eq = jax.tree.map(np.asarray, nash_jax.solve(game, X0, warm_start=[oracle]))
    (x0, t0), = oracle.calls
    np.testing.assert_array_equal(x0, X0)
    np.testing.assert_array_equal(np.broadcast_to(t0, (len(X0),)), 0.0)
    assert eq.converged.all() and np.all(eq.guess == G)
    assert np.all(eq.guess_status[:, :G] == GuessStatus.NOT_RUN)
    assert np.all(eq.guess_iterations[:, G] <= nash_jax.SolverOptions().warm_start_iterations)
    np.testing.assert_allclose(eq.values, cold.values, rtol=1e-9)


def _zero_costate_model(game):
    """A policy model predicting zero co-states everywhere: the intersection game's
    control law then gives zero accelerations (0 lies in every player's bounds)."""
    import jax.numpy as jnp

    from nash_jax.learn._normalisation import identity

    class ZeroCostate(nash_jax.learn.AbstractPolicyModel):
        kind = "zero"  # a class attribute, not a field
        input_norm: object
        player_states: tuple = eqx.field(static=True)

        def costate(self, x, t):
            return jnp.zeros((len(self.player_states), game.state_dim), jnp.float32)

        def training_loss(self, data, trajectory_weight, targets=None):
            raise NotImplementedError

        def validation_error(self, data):
            raise NotImplementedError

    return ZeroCostate(identity(game.state_dim + 1), game.player_states)


def test_a_models_warm_start_is_its_closed_loop_from_each_state(game) -> None:
    """Zero predicted co-states: zero controls, so each car keeps its speed, `d(t) = d0 +
    v0 (t - t0)`, from each state's own `t0` to `T`; the co-states are the model's."""
    from nash_jax.learn import model_warm_start

    t0 = np.array([0.0, 0.5, 1.0, 2.5])
    ws = model_warm_start(_zero_costate_model(game), game, X0, t0)
    ts, states = np.asarray(ws.ts), np.asarray(ws.states)
    K = ts.shape[1]
    assert states.shape == (4, K, 4) and np.asarray(ws.costates).shape == (4, K, 2, 4)
    np.testing.assert_allclose(ts[:, 0], t0) and np.testing.assert_allclose(ts[:, -1], game.horizon)
    dt = ts - t0[:, None]
    np.testing.assert_allclose(states[..., 0], X0[:, None, 0] + X0[:, None, 1] * dt, rtol=1e-12)
    np.testing.assert_allclose(states[..., 2], X0[:, None, 2] + X0[:, None, 3] * dt, rtol=1e-12)
    np.testing.assert_allclose(states[..., [1, 3]], np.broadcast_to(X0[:, None, [1, 3]], (4, K, 2)))
    assert np.all(np.asarray(ws.costates) == 0) and np.all(np.asarray(ws.source) == -1)


def test_a_stacks_warm_starts_are_each_models_own(game) -> None:
    """`stacked_model_warm_start`: row `m * G + g` is model `m`'s `model_warm_start` from
    its own state `x0[m, g]` (two networks of different initialisations)."""
    import jax

    from nash_jax.learn import make_models, model_warm_start, unstack_models
    from nash_jax.learn import stacked_model_warm_start

    models = make_models("costate", game, None, jax.random.split(jax.random.key(3), 2))
    x0 = np.stack([X0[:3], X0[1:]])
    t0 = np.array([[0.0, 0.5, 1.0], [2.0, 0.0, 0.3]])
    stacked = stacked_model_warm_start(models, game, x0, t0)
    for m, model in enumerate(unstack_models(models)):
        own = model_warm_start(model, game, x0[m], t0[m])
        for a, b in zip(jax.tree.leaves(own), jax.tree.leaves(jax.tree.map(lambda a: a[3 * m : 3 * m + 3], stacked))):
            # float32 networks: their rounding may depend on the batching
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="stacked_model_warm_start"):
        stacked_model_warm_start(models, game, x0[:1], t0[:1])


def test_active_learnings_games_start_from_their_own_runs_network(game) -> None:
    """Active learning's warm starts (`ActiveOptions.warm_start`): each picked game's row is
    its own run's network's roll-out from its own `(x0, t0)`, whatever the order of the
    games and however many each run has (run 2 has none)."""
    import jax

    from nash_jax.learn import make_models, model_warm_start, unstack_models
    from nash_jax.learn._active import _run_warm_starts

    models = make_models("costate", game, None, jax.random.split(jax.random.key(4), 3))
    games = [(1, 7, 0.5), (0, 2, 0.0), (1, 3, 1.5)]
    t0 = np.array([g[2] for g in games])
    warm = _run_warm_starts(models, game, games, X0[:3], t0, per_run=2)
    nets = unstack_models(models)
    for k, (r, _, _) in enumerate(games):
        own = model_warm_start(nets[r], game, X0[k : k + 1], t0[k : k + 1])
        # the networks evaluate in float32, whose rounding depends on the batch's shape;
        # a row of another game or run differs by far more
        np.testing.assert_allclose(np.asarray(warm.states)[k], np.asarray(own.states)[0], rtol=1e-6)
        np.testing.assert_allclose(np.asarray(warm.costates)[k], np.asarray(own.costates)[0], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("bad", ["a stack", "x0 of another size", "t0 past T"])
def test_model_warm_start_refuses_bad_input(game, bad) -> None:
    from nash_jax.learn import model_warm_start, stack_models

    model = _zero_costate_model(game)
    args = {"a stack": (stack_models([model, model]), X0, 0.0),
            "x0 of another size": (model, X0[:, :3], 0.0),
            "t0 past T": (model, X0, game.horizon)}[bad]  # fmt: skip
    with pytest.raises(ValueError, match="model_warm_start"):
        model_warm_start(args[0], game, *args[1:])
