"""A sharp collision penalty (`intersection(gamma=40)`): reached by continuation, its grid
error estimated (`Equilibria.discretisation_error`) and the grid refined where the
default one does not resolve it (`SolverOptions.discretisation_rtol`)."""

import dataclasses

import jax
import numpy as np
import pytest

import nash_jax
from nash_jax._solver._solve import DISCRETISATION_RTOL

OPTIONS = nash_jax.SolverOptions()
TOL = OPTIONS.tol
BATCH = 4
COARSE = dataclasses.replace(OPTIONS, discretisation_rtol=None)  # no grid refinement
FINE = dataclasses.replace(COARSE, steps_per_segment=40, search_steps_per_segment=20)
STATES = np.array([[15.99, 20.89, 15.04, 22.44], [15.27, 24.6, 15.14, 24.57]])


@pytest.fixture(scope="module")
def sharp():
    return nash_jax.intersection(gamma=40.0)


def _solve(game, options):
    return jax.tree.map(np.asarray, nash_jax.solve(game, STATES, options=options, batch_size=BATCH))


@pytest.fixture(scope="module")
def coarse(sharp):
    return _solve(sharp, COARSE)


@pytest.fixture(scope="module")
def resolved(sharp):
    """The search run directly on a grid four times finer."""
    return _solve(sharp, FINE)


def test_a_sharp_penalty_is_reached_by_continuation(sharp, coarse) -> None:
    """gamma = 40: the guesses' equilibria at gamma = 5 carried through 10 and 20
    (`IntersectionGame.continuation`) converge on every state, to residuals below tol on
    the returned grid, where the guesses alone on the gamma = 40 game (continuation off)
    leave these two states unsolved."""
    assert coarse.converged.all() and np.all(coarse.residual < TOL)
    cold = _solve(sharp, dataclasses.replace(COARSE, continuation=False))
    assert not cold.converged.any()


def test_the_grid_error_estimate_matches_the_change_on_a_finer_grid(coarse, resolved) -> None:
    """The 10-step grid does not resolve a penalty 1/40 m wide, and says so: its estimate
    is the size of the values' change on a grid four times finer, whose own estimate is
    below the threshold."""
    assert np.all(coarse.discretisation_error > DISCRETISATION_RTOL)
    assert np.all(coarse.steps_per_segment == 10)
    assert resolved.converged.all()
    assert np.all(resolved.discretisation_error < DISCRETISATION_RTOL / 10)
    change = np.max(np.abs(coarse.values - resolved.values) / np.abs(resolved.values), axis=1)
    assert np.all((coarse.discretisation_error > change / 2.5) & (coarse.discretisation_error < 2.5 * change))


def test_a_grid_too_coarse_for_the_game_is_refined(sharp, resolved) -> None:
    """By default a state whose estimate is above `DISCRETISATION_RTOL` is solved again
    on a grid with twice the RK4 steps, from its converged starts, until the estimate is
    below it: the returned solutions satisfy a finer grid (`steps_per_segment`), at the
    default grid's points, their residuals below tol there, and their sums are as good as
    the search run directly on a grid four times finer (within the tolerance, or lower)."""
    eq = _solve(sharp, OPTIONS)
    assert eq.converged.all() and np.all(eq.residual < TOL)
    assert np.all(np.isin(eq.steps_per_segment, (20, 40)))
    assert np.all(eq.discretisation_error < DISCRETISATION_RTOL)
    K = OPTIONS.num_segments * OPTIONS.steps_per_segment + 1
    assert eq.ts.shape == (2, K) and eq.states.shape == (2, K, 4)
    np.testing.assert_allclose(eq.states[:, 0], STATES)
    ours, theirs = eq.values.sum(axis=1), resolved.values.sum(axis=1)
    assert np.all(ours <= theirs + DISCRETISATION_RTOL * np.abs(theirs))
