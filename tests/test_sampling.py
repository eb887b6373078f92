"""`nash_jax.latin_hypercube`: reproducible, inside the box, one sample per stratum."""

import numpy as np
import pytest

import nash_jax
from nash_jax import latin_hypercube

BOX = (np.array([15.0, 18.0, 15.0, 18.0]), np.array([20.0, 25.0, 20.0, 25.0]))


def test_reproducible_with_seed():
    a = latin_hypercube(BOX, 50, seed=3)
    b = latin_hypercube(BOX, 50, seed=3)
    c = latin_hypercube(BOX, 50, seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


@pytest.mark.parametrize("n", [1, 7, 100])
def test_inside_box_and_one_sample_per_stratum(n):
    lo, hi = BOX
    x = latin_hypercube(BOX, n, seed=0)
    assert x.shape == (n, 4) and x.dtype == np.float64
    assert np.all(x >= lo) and np.all(x <= hi)
    strata = np.floor((x - lo) / (hi - lo) * n).astype(int)
    strata = np.minimum(strata, n - 1)  # a sample exactly on `hi` belongs to the last
    for k in range(4):
        np.testing.assert_array_equal(np.sort(strata[:, k]), np.arange(n))


def test_game_box_is_the_paper_domain():
    game = nash_jax.intersection()
    x = latin_hypercube(game, 20, seed=1)
    np.testing.assert_array_equal(x, latin_hypercube(BOX, 20, seed=1))
    assert np.all((x[:, 0::2] >= 15) & (x[:, 0::2] <= 20))
    assert np.all((x[:, 1::2] >= 18) & (x[:, 1::2] <= 25))


def test_three_players_box_shape():
    x = latin_hypercube(nash_jax.intersection(n_players=3), 5, seed=0)
    assert x.shape == (5, 6)


@pytest.mark.parametrize("n", [0, -1, 2.5, True])
def test_bad_n(n):
    with pytest.raises(ValueError, match="`n`"):
        latin_hypercube(BOX, n, seed=0)


def test_bad_box():
    with pytest.raises(ValueError, match="lo <= hi"):
        latin_hypercube((np.zeros(2), np.array([1.0, -1.0])), 3)
    with pytest.raises(ValueError, match="one length"):
        latin_hypercube((np.zeros(2), np.ones(3)), 3)
    with pytest.raises(ValueError, match="pair"):
        latin_hypercube(5.0, 3)


def test_an_entry_with_lo_equal_to_hi_is_fixed():
    """A degenerate entry (e.g. a fixed initial speed) is that value in every sample; the
    other entries are stratified as ever (one sample per stratum)."""
    x = latin_hypercube((np.array([0.0, 2.0]), np.array([1.0, 2.0])), 6, seed=1)
    np.testing.assert_array_equal(x[:, 1], 2.0)
    np.testing.assert_array_equal(np.sort(np.floor(x[:, 0] * 6)), np.arange(6))


class _NoBoxGame(nash_jax.AbstractGame):
    """A one-player integrator; `AbstractGame.initial_state_box` is `None` by default."""

    n_players: int = 1
    state_dim: int = 1
    player_states: tuple = ((0,),)
    horizon: float = 1.0
    control_lower: tuple = (-1.0,)
    control_upper: tuple = (1.0,)
    control_law = "quadratic"

    def dynamics(self, x, u):
        return u

    def running_loss(self, x, u):
        return u**2

    def terminal_loss(self, x):
        return x**2


def test_game_without_box():
    with pytest.raises(ValueError, match="no initial-state box"):
        latin_hypercube(_NoBoxGame(), 3)
