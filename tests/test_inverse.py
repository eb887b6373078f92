"""`fit_game`: game parameters recovered from trajectories of their equilibria.

Cost control: the interactions are tests/test_gradients.py's 4 states with 31 observation
times, so both modules share one compiled gradient program (and `solve`'s programs with
tests/test_solve.py, through `batch_size=4`) when they run in one pytest process.
"""

import jax.numpy as jnp
import numpy as np
import optax
import pytest

import nash_jax
from test_gradients import STATES, T0  # the same four states

TRUE_THETA = np.array([1.0, 5.0])
BATCH = 4
STEPS = 60


@pytest.fixture(scope="module")
def data():
    """The true game's equilibria observed at every 10th grid point (31 times)."""
    eq = nash_jax.solve(nash_jax.intersection(theta=TRUE_THETA), STATES, T0, batch_size=BATCH)
    assert eq.converged.all()
    return np.asarray(eq.ts[:, ::10]), np.asarray(eq.states[:, ::10])


def _optimizer():
    return optax.adam(optax.cosine_decay_schedule(0.1, STEPS, 0.01), b1=0.5)


@pytest.fixture(scope="module")
def fit(data):
    times, obs = data
    start = nash_jax.intersection(theta=(2.0, 4.0))
    return nash_jax.fit_game(
        start, times, obs, ("theta",), t0=T0, fit_initial_states=False,
        optimizer=_optimizer(), steps=STEPS, resolve_every=20, batch_size=BATCH,
    )  # fmt: skip


def test_noise_free_trajectories_give_back_theta(fit) -> None:
    """From theta = (2, 4), 60 Adam steps on noise-free trajectories of 4 interactions
    recover the per-player theta = (1, 5) to 1% (player 1 aggressive, player 2 cautious),
    and the state mismatch falls by more than 1000x."""
    np.testing.assert_allclose(np.asarray(fit.game.theta), TRUE_THETA, rtol=1e-2)
    assert fit.loss[-1] < 1e-3 * fit.loss[0]


def test_fit_reports_its_history(fit) -> None:
    """Loss, usable-gradient count, re-solve marks and the parameter history have one
    entry per step plus the final evaluation; re-solves happen at steps 0, 20, 40, 60;
    every interaction kept a usable gradient; the other fields keep their values."""
    assert fit.loss.shape == (STEPS + 1,) and fit.valid.shape == (STEPS + 1,)
    assert fit.history["theta"].shape == (STEPS + 1, 2)
    np.testing.assert_array_equal(fit.history["theta"][0], [2.0, 4.0])
    np.testing.assert_array_equal(fit.history["theta"][-1], fit.game.theta)
    assert list(np.flatnonzero(np.asarray(fit.resolved))) == [0, 20, 40, 60]
    assert np.all(np.asarray(fit.valid) == len(STATES))
    np.testing.assert_array_equal(fit.x0, STATES)
    assert float(fit.game.b) == 1e4
    np.testing.assert_array_equal(fit.game.vbar, [18.0, 18.0])
    assert fit.equilibria.states.shape == (len(STATES), 301, 4)


def test_initial_states_alone_are_fitted(data) -> None:
    """With the game known (`free=()`) and every initial position observed 0.3 m too far,
    fitting the initial states moves them back: the error shrinks by more than 5x in 30
    Adam steps."""
    times, obs = data
    shifted = STATES + np.array([0.3, 0.0, 0.3, 0.0])
    fit = nash_jax.fit_game(
        nash_jax.intersection(theta=TRUE_THETA), times, obs, (), t0=T0, x0=shifted,
        x0_scale=1.0, optimizer=optax.adam(0.05), steps=30, resolve_every=None,
        batch_size=BATCH,
    )  # fmt: skip
    before = np.abs(shifted - STATES).max()
    after = np.abs(np.asarray(fit.x0) - STATES).max()
    assert after < before / 5, (before, after)
    assert fit.history == {} and fit.loss[-1] < fit.loss[0]
    np.testing.assert_array_equal(fit.game.theta, TRUE_THETA)


def test_bad_arguments_raise(data) -> None:
    """Unknown or non-float fields, non-positive fields in log coordinates, and malformed
    observations, times or t0 raise ValueError naming the argument."""
    times, obs = data
    game = nash_jax.intersection()
    with pytest.raises(ValueError, match="`free`.*'speed'"):
        nash_jax.fit_game(game, times, obs, ("speed",), t0=T0)
    with pytest.raises(ValueError, match="nothing to fit"):
        nash_jax.fit_game(game, times, obs, (), t0=T0, fit_initial_states=False)
    with pytest.raises(ValueError, match="log_parameters"):
        nash_jax.fit_game(game, times, obs, ("control_lower",), t0=T0)
    with pytest.raises(ValueError, match="`observations`"):
        nash_jax.fit_game(game, times, obs[..., :3], ("theta",), t0=T0)
    with pytest.raises(ValueError, match="`times`"):
        nash_jax.fit_game(game, times[:, :5], obs, ("theta",), t0=T0)
    with pytest.raises(ValueError, match="`times`"):
        nash_jax.fit_game(game, times + 1.0, obs, ("theta",), t0=T0)
    with pytest.raises(ValueError, match="`t0`"):
        nash_jax.fit_game(game, times, obs, ("theta",), t0=jnp.full(4, 3.0))
    with pytest.raises(ValueError, match="`x0_scale`"):
        nash_jax.fit_game(game, times, obs, ("theta",), t0=T0, x0_scale=0.0)
