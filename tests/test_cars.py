"""The two-car games of dayanbatuofu/Value_Appro_Game: lane change and narrow road."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nash_jax
from nash_jax.games._lane_change import LaneChangeGame, lane_change
from nash_jax.games._narrow_road import NarrowRoadGame, narrow_road

# The first state of the authors' ground-truth trajectory and its costs-to-go (minus their
# `V`), typed in from Double_lane_change/examples/vehicle/data_test_lane_GT.mat (X[:, 0],
# V[:, 0]) of dayanbatuofu/Value_Appro_Game.
LANE_GT_X0 = [
    1.284407836087376, 32.98584749024123, 0.009956529884721628, 24.73273574313627,
    1.9634200114062517, 36.68525882352467, 0.008555800773852373, 24.29396698414652,
]  # fmt: skip
LANE_GT_COST = [16.517938510726378, 15.283184802847222]

# Four states in batches of four with the default options and guesses: the programs
# tests/test_catalogue.py compiles for the lane change (one compilation per process).
BATCH = 4


@pytest.fixture(scope="module")
def lane_eq():
    game = lane_change()
    x0 = np.concatenate([[LANE_GT_X0], nash_jax.latin_hypercube(game, BATCH - 1, seed=1)])
    return game, nash_jax.solve(game, x0, batch_size=BATCH)


@pytest.mark.parametrize("make", [lane_change, narrow_road])
def test_control_law_is_the_clipped_closed_form(make) -> None:
    """`equilibrium_controls` gives `omega_i = clip(lambda_i[th_i] / (2 omega_weight))` and
    `a_i = clip(lambda_i[v_i] / 2)` per car, from each car's own co-state only."""
    game = make()
    assert game.player_controls == ((0, 1), (2, 3)) and game.control_dim == 4
    key = jax.random.PRNGKey(3)
    x = nash_jax.latin_hypercube(game, 1, seed=2)[0]
    for scale in (1.0, 300.0):  # inside the box, and clipped
        lam = scale * jax.random.normal(key, (2, 8))
        u = nash_jax.equilibrium_controls(game, jnp.asarray(x), lam)
        expected = np.array([
            lam[0, 2] / 200, lam[0, 3] / 2, lam[1, 6] / 200, lam[1, 7] / 2
        ])  # fmt: skip
        expected = np.clip(expected, game.control_lower, game.control_upper)
        np.testing.assert_allclose(u, expected, rtol=1e-12, atol=1e-12)


def test_pmp_pieces_match_hand_derivatives() -> None:
    """Dynamics, terminal co-states and the co-state of speed, against hand derivatives."""
    game = lane_change()
    x = jnp.asarray(LANE_GT_X0)
    u = jnp.asarray([0.1, 2.0, -0.2, -1.0])
    f = game.dynamics(x, u)
    np.testing.assert_allclose(
        f[:4], [x[3] * np.cos(x[2]), x[3] * np.sin(x[2]), 0.1, 2.0], rtol=1e-14
    )
    lam_T = nash_jax.terminal_costates(game, x)
    np.testing.assert_allclose(
        lam_T[0, :4], [1e-6, -2 * (x[1] - 37), -200 * x[2], -2 * (x[3] - 18)], rtol=1e-12
    )
    np.testing.assert_allclose(lam_T[0, 4:], 0.0)
    lam = jnp.ones((2, 8))
    dlam = nash_jax.costate_dynamics(game, x, lam, u)
    # lambda_i[v_1]' = -(lambda_i[x_1] cos th_1 + lambda_i[y_1] sin th_1): no loss term in v
    np.testing.assert_allclose(dlam[:, 3], -(np.cos(x[2]) + np.sin(x[2])), rtol=1e-12)


@pytest.mark.parametrize(
    "make, overrides, name",
    [
        (lane_change, dict(beta=-1.0), "beta"),
        (lane_change, dict(T=0.0), "T"),
        (lane_change, dict(a_min=10.0, a_max=5.0), "a_min"),
        (lane_change, dict(y_target=[1.0, 2.0, 3.0]), "y_target"),
        (lane_change, dict(gamma=float("nan")), "gamma"),
        (lane_change, dict(R=70.0), "R"),
        (narrow_road, dict(R=0.0), "R"),
        (narrow_road, dict(omega_weight=0.0), "omega_weight"),
        (narrow_road, dict(threshold=-1.0), "threshold"),
        (narrow_road, dict(heading_weight=1.0), "heading_weight"),
    ],
)
def test_invalid_parameters_raise(make, overrides, name) -> None:
    with pytest.raises(ValueError, match=name):
        make(**overrides)


def test_class_is_constructible_from_its_fields() -> None:
    """No custom `__init__`: the dataclass fields rebuild the same game."""
    for game in (lane_change(), narrow_road()):
        fields = {f.name: getattr(game, f.name) for f in dataclasses.fields(game)}
        rebuilt = type(game)(**fields)
        assert isinstance(rebuilt, (LaneChangeGame, NarrowRoadGame))
        np.testing.assert_array_equal(rebuilt.control_upper, game.control_upper)


def test_in_collision_is_the_authors_distance_test() -> None:
    lane, narrow = lane_change(), narrow_road()
    car = np.array([10.0, 35.0, 0.0, 20.0])
    assert lane.in_collision(jnp.asarray([*car, *(car + [2.4, 0, 0, 0])]))
    assert not lane.in_collision(jnp.asarray([*car, *(car + [1.5, 2.1, 0, 0])]))  # 2.58 apart
    # narrow road: car 2 sits at R - x_2 in car 1's frame
    assert narrow.in_collision(jnp.asarray([*car, *(car + [49.0, 0.5, 0, 0])]))  # 1.12 apart
    assert not narrow.in_collision(jnp.asarray([*car, *(car + [48.0, 1.0, 0, 0])]))  # 2.2
    assert not narrow.in_collision(jnp.asarray([*car, *car]))  # 50 m apart


def test_lane_change_converges_and_matches_the_authors_ground_truth(lane_eq) -> None:
    """Every state converges, without collision; the authors' ground-truth state gets
    their costs to 1e-5 relative (their BVP tolerance is 5e-3)."""
    game, eq = lane_eq
    assert np.all(eq.converged)
    np.testing.assert_allclose(eq.values[0], LANE_GT_COST, rtol=1e-5)
    for states in np.asarray(eq.states):
        assert not np.any(jax.vmap(game.in_collision)(jnp.asarray(states)))
