"""`solve(..., warm_start=)`: Newton from given trajectories first, the cold tiers only
where that fails (issue: warm-started solves; docs/SOLVER.md, "Warm starts")."""

from __future__ import annotations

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
    import equinox as eqx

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
