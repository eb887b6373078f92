"""The improvement pass of `solve` (`SolverOptions.improvement_neighbours`): every solved
state started from its nearest states' winners, so a lower branch found next door is
carried across the batch."""

import types

import numpy as np
import pytest

import nash_jax
from nash_jax._solver._solve import _nearest_states

GAME = nash_jax.intersection()
X0 = nash_jax.latin_hypercube(GAME, 48, seed=5)
FIRST, SECOND = [[5.0, -5.0]], [[-5.0, 5.0]]  # "player 1 goes first", "player 2 goes first"
K = 3
OFF = nash_jax.SolverOptions()
ON = nash_jax.SolverOptions(improvement_neighbours=K)
EVEN = np.arange(len(X0)) % 2 == 0


def _totals(eq) -> np.ndarray:
    return np.where(np.asarray(eq.converged), np.asarray(eq.values).sum(axis=1), np.inf)


@pytest.fixture(scope="module")
def runs():
    """Each state searched from "player 1 goes first" alone, the even states also given
    their "player 2 goes first" equilibrium as a warm start (so only they know that
    branch), without and with the improvement pass; and both branches for reference."""
    second = nash_jax.solve(GAME, X0, guesses=SECOND)
    hide = np.where(EVEN, 0.0, np.nan)[:, None]
    given = types.SimpleNamespace(
        ts=np.asarray(second.ts) + hide, states=second.states, costates=second.costates
    )
    off = nash_jax.solve(GAME, X0, guesses=FIRST, warm_start=given, options=OFF)
    on = nash_jax.solve(GAME, X0, guesses=FIRST, warm_start=given, options=ON)
    first = nash_jax.solve(GAME, X0, guesses=FIRST)
    return off, on, np.minimum(_totals(first), _totals(second))


def test_improvement_carries_the_lower_branch_to_the_neighbours(runs) -> None:
    """With the pass no state is worse (to 1e-9 relative), at least one odd state (which
    never saw "player 2 goes first") is lower, every lower state has reached the lower of
    the two branches (to 1e-6), and its winner is an improvement start seeded by one of
    its `K` nearest states."""
    off, on, lowest = runs
    a, b = _totals(off), _totals(on)
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    assert np.all(b <= a * (1 + 1e-9))
    lower = np.flatnonzero(b < a * (1 - 1e-6))
    assert np.any(~EVEN[lower]), lower
    np.testing.assert_allclose(b[lower], lowest[lower], rtol=1e-6)
    S = on.guess_converged.shape[1]
    first_improvement = S - K * ON.neighbour_passes
    near = _nearest_states(X0, np.zeros(len(X0)), K)
    for i in lower:
        w = int(on.guess[i])
        assert w >= first_improvement, (i, w)
        assert on.guess_source[i, w] in near[i], (i, on.guess_source[i, w], near[i])


def test_improvement_starts_are_extra_columns_and_not_counted_as_confidence(runs) -> None:
    """The pass adds `K * neighbour_passes` columns after the others; the columns before
    them and `confident` are exactly those of the search without it, and every
    improvement start that ran names its seeding state."""
    off, on, _ = runs
    S_off = off.guess_converged.shape[1]
    assert on.guess_converged.shape[1] == S_off + K * ON.neighbour_passes
    for field in ("guess_values", "guess_converged", "guess_iterations", "guess_status", "guess_source"):
        np.testing.assert_array_equal(
            np.asarray(getattr(on, field))[:, :S_off], np.asarray(getattr(off, field)), err_msg=field
        )
    np.testing.assert_array_equal(on.confident, off.confident)
    ran = np.asarray(on.guess_status)[:, S_off:] != nash_jax.GuessStatus.NOT_RUN
    assert ran.any()
    np.testing.assert_array_equal(np.asarray(on.guess_source)[:, S_off:] >= 0, ran)


def test_improvement_neighbours_must_be_a_count() -> None:
    """A negative or non-integer `improvement_neighbours` is refused, naming it."""
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="improvement_neighbours"):
            nash_jax.SolverOptions(improvement_neighbours=bad)
