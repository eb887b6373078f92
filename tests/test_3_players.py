"""The same API on a three-player intersection (pairwise collision penalties)."""

import numpy as np
import pytest

import nash_jax
from nash_jax._reference import _intersection as sr

# Two states that are a cyclic relabelling of each other: players (1, 2, 3) -> (2, 3, 1).
P1, P2, P3 = (17.0, 21.0), (18.0, 20.0), (16.0, 23.0)
STATES = np.array([[*P1, *P2, *P3], [*P2, *P3, *P1]])
BATCH = 4  # lane slots: every solve here (and tests/test_catalogue.py's) shares one compiled set


@pytest.fixture(scope="module")
def eq():
    return nash_jax.solve(nash_jax.intersection(n_players=3), STATES, batch_size=BATCH)


def test_three_player_batch_converges_with_full_shapes(eq) -> None:
    """Both states converge below tol; outputs carry three players and six state entries."""
    assert eq.converged.all() and np.all(eq.residual < nash_jax.SolverOptions().tol)
    assert eq.values.shape == (2, 3)
    assert eq.states.shape[-1] == 6 and eq.costates.shape[-2:] == (3, 6)
    assert eq.controls.shape[-1] == 3


def test_relabelling_the_players_relabels_the_values(eq) -> None:
    """Solving the cyclically relabelled state gives the same equilibrium with the players'
    values relabelled the same way (to 1e-6 relative)."""
    values = np.asarray(eq.values)
    np.testing.assert_allclose(values[1], values[0][[1, 2, 0]], rtol=1e-6)


def test_three_player_no_interaction_limit_is_the_lq_solution() -> None:
    """With the box far away (R = 1000) every player solves its own LQ problem: each value
    matches the closed form of `nash_jax._reference._intersection.lq_closed_form` (per player pair)."""
    far = nash_jax.intersection(n_players=3, R=1000.0)
    eq = nash_jax.solve(far, STATES[:1], batch_size=BATCH)
    assert eq.converged.all()
    params = sr.IntersectionParams(R=1000.0)
    x = STATES[0]
    expected = [
        sr.lq_closed_form(x[[0, 1, 2, 3]], 0.0, params)[0],
        sr.lq_closed_form(x[[2, 3, 4, 5]], 0.0, params)[0],
        sr.lq_closed_form(x[[4, 5, 0, 1]], 0.0, params)[0],
    ]
    np.testing.assert_allclose(eq.values[0], expected, rtol=1e-8, atol=1e-10)


def test_active_components_drop_cross_costates() -> None:
    """For three players only the state and each player's co-state on its own position and
    speed move the trajectory: 6 + 3 x 2 of the 6 + 3 x 6 entries."""
    active = nash_jax.active_components(nash_jax.intersection(n_players=3))
    assert active == (0, 1, 2, 3, 4, 5, 6, 7, 14, 15, 22, 23)


def test_guesses_cover_every_passing_order_and_each_player_alone() -> None:
    """`1 + 4P + P(P - 1)` distinct guesses in one tier, inside the control box: everyone
    cruising; each player alone braking / speeding up against the others; and for every
    ordered pair of players one guess where the first speeds up hard and the second brakes."""
    game = nash_jax.intersection(n_players=3)
    (rows,) = game.guess_controls()
    rows = np.asarray(rows)
    assert rows.shape == (1 + 4 * 3 + 3 * 2, 3) and len({tuple(r) for r in rows}) == len(rows)
    assert np.all((rows >= np.asarray(game.control_lower)) & (rows <= np.asarray(game.control_upper)))
    orders = {(int(np.argmax(r)), int(np.argmin(r))) for r in rows if sorted(r) == [-5.0, 5.0, 10.0]}
    assert orders == {(i, j) for i in range(3) for j in range(3) if i != j}


def test_a_state_whose_lowest_equilibrium_needs_a_passing_order_guess() -> None:
    """State 12 of `latin_hypercube(game, 16, seed=0)` (docs/BENCHMARKS.md, "The 3-player
    intersection's guesses"): the seven guesses of before (the first seven rows) converge
    only to equilibria above 5500; the default guesses reach scipy's lowest from many
    guesses, `V_1 + V_2 + V_3 = 2973.09`, to 0.1 %."""
    game = nash_jax.intersection(n_players=3)
    x0 = np.asarray(nash_jax.latin_hypercube(game, 16, seed=0))[12:13]
    seven = np.asarray(game.guess_controls()[0])[:7]
    before = nash_jax.solve(game, x0, guesses=[seven], batch_size=BATCH)
    now = nash_jax.solve(game, x0, batch_size=BATCH)
    assert before.converged.all() and now.converged.all()
    assert float(np.sum(before.values)) > 5500.0
    assert abs(float(np.sum(now.values)) - 2973.0926) <= 1e-3 * 2973.0926
