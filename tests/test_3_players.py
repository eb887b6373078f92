"""The same API on a three-player intersection (pairwise collision penalties)."""

import numpy as np
import pytest

import nash_jax
from nash_jax._reference import _intersection as sr

# Two states that are a cyclic relabelling of each other: players (1, 2, 3) -> (2, 3, 1).
P1, P2, P3 = (17.0, 21.0), (18.0, 20.0), (16.0, 23.0)
STATES = np.array([[*P1, *P2, *P3], [*P2, *P3, *P1]])


@pytest.fixture(scope="module")
def eq():
    return nash_jax.solve(nash_jax.intersection(n_players=3), STATES)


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
    eq = nash_jax.solve(far, STATES[:1])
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
