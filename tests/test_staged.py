"""`SolverOptions(cold_fraction=...)`: a batch solved in two stages, a spread part cold, the
rest warm-started from the nearest solved states (docs/SOLVER.md, "A batch in two
stages")."""

import jax
import numpy as np
import pytest

import nash_jax
from nash_jax import GuessStatus
from nash_jax._solver import _staged
from nash_jax._solver._staged import WARM_STARTS, spread_subset


def test_the_spread_subset_takes_one_state_of_each_cluster_first() -> None:
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    z = np.concatenate([c + 0.1 * rng.normal(size=(25, 2)) for c in centres])
    picked = spread_subset(z, 4)
    np.testing.assert_array_equal(np.sort(picked // 25), [0, 1, 2, 3])
    np.testing.assert_array_equal(picked, spread_subset(z, 4))  # deterministic, sorted
    assert np.all(np.diff(picked) > 0)
    more = spread_subset(z, 40)  # greedy: the first four picks come first
    assert np.unique(more).size == 40 and set(picked) <= set(more)


FIRST = 16  # the first stage's fewest states, lowered for a small test batch
N = 64


@pytest.fixture(scope="module")
def batch(game):
    x0 = nash_jax.latin_hypercube(game, N, seed=3)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_staged, "MIN_FIRST", FIRST)
        staged = nash_jax.solve(game, x0, options=nash_jax.SolverOptions(cold_fraction=0.25))
    return x0, jax.tree.map(np.asarray, staged)


def test_a_batch_in_two_stages_is_the_spread_part_solved_cold_then_the_rest_warm(game, batch) -> None:
    """The first stage is `solve` on the spread subset; the second, `solve` on the others
    warm-started from `nearest_warm_starts` of the first; one `Equilibria` with the warm
    starts' columns after the guesses (never run in the first stage), `guess` and
    `guess_source` indexing the whole batch."""
    x0, staged = batch
    G = sum(len(t) for t in game.guess_controls())
    first = spread_subset(np.c_[x0, np.zeros(N)], FIRST)
    rest = np.setdiff1d(np.arange(N), first)
    one = jax.tree.map(np.asarray, nash_jax.solve(game, x0[first]))
    near = nash_jax.nearest_warm_starts(one, x0[rest], k=WARM_STARTS)
    two = jax.tree.map(np.asarray, nash_jax.solve(game, x0[rest], warm_start=near))
    S = one.guess_status.shape[1]
    assert staged.guess_status.shape == (N, S + WARM_STARTS) == (N,) + two.guess_status.shape[1:]
    np.testing.assert_array_equal(staged.x0, x0)
    for part, eq in ((first, one), (rest, two)):
        np.testing.assert_array_equal(staged.values[part], eq.values)
        np.testing.assert_array_equal(staged.states[part], eq.states)
        np.testing.assert_array_equal(staged.converged[part], eq.converged)
    # the first stage's columns, with the warm starts' inserted (never run)
    cols = np.r_[0:G, G + WARM_STARTS : S + WARM_STARTS]
    np.testing.assert_array_equal(staged.guess_status[first][:, cols], one.guess_status)
    assert np.all(staged.guess_status[first, G : G + WARM_STARTS] == GuessStatus.NOT_RUN)
    np.testing.assert_array_equal(staged.guess[first], np.where(one.guess >= G, one.guess + WARM_STARTS, one.guess))
    np.testing.assert_array_equal(staged.guess[rest], two.guess)
    np.testing.assert_array_equal(staged.guess_status[rest], two.guess_status)
    # sources name states of the whole batch: the warm starts' their first-stage state
    src = staged.guess_source[rest, G : G + WARM_STARTS]
    for j, w in enumerate(near):
        np.testing.assert_array_equal(src[:, j], np.where(np.asarray(w.source) >= 0, first[np.asarray(w.source)], -1))
    assert np.any((staged.guess[rest] >= G) & (staged.guess[rest] < G + WARM_STARTS))


def test_given_warm_starts_come_first_in_both_stages(game, batch) -> None:
    """`warm_start` rows go to each stage for its own states, as the columns before the
    nearest states' warm starts: the batch's own solution stands for every state."""
    x0, staged = batch
    G = sum(len(t) for t in game.guess_controls())
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_staged, "MIN_FIRST", FIRST)
        again = nash_jax.solve(game, x0, warm_start=staged, options=nash_jax.SolverOptions(cold_fraction=0.25))
    again = jax.tree.map(np.asarray, again)
    assert again.guess_status.shape[1] == staged.guess_status.shape[1] + 1
    assert np.all(again.guess_iterations[:, G] <= 2)
    np.testing.assert_allclose(again.values, staged.values, rtol=1e-9)
    # no guess ran; the first stage had its given start only, the second the nearest
    # states' too (which reach the same equilibria: either may be kept, to roundoff)
    assert np.all(again.guess_status[:, :G] == GuessStatus.NOT_RUN)
    first = spread_subset(np.c_[x0, np.zeros(N)], FIRST)
    assert np.all(again.guess[first] == G)
    assert np.all(again.guess_status[first, G + 1 : G + 1 + WARM_STARTS] == GuessStatus.NOT_RUN)
    assert np.all((again.guess >= G) & (again.guess <= G + WARM_STARTS))


def test_a_batch_too_small_for_two_stages_is_solved_in_one(game) -> None:
    x0 = nash_jax.latin_hypercube(game, 8, seed=3)
    staged = nash_jax.solve(game, x0, options=nash_jax.SolverOptions(cold_fraction=0.5))
    cold = nash_jax.solve(game, x0)
    jax.tree.map(np.testing.assert_array_equal, staged, cold)


@pytest.mark.parametrize("fraction", [0.0, 1.0, 1.5, -0.1, True, "half"])
def test_cold_fraction_must_lie_between_0_and_1(fraction) -> None:
    with pytest.raises(ValueError, match="cold_fraction"):
        nash_jax.SolverOptions(cold_fraction=fraction)
