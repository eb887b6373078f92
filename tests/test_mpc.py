"""Receding-horizon Nash control (`nash_jax.mpc_closed_loop`): the solver in the loop."""

import numpy as np
import pytest

import nash_jax
from nash_jax.data import collisions

X0 = np.array([[17.0, 20.0, 18.0, 22.0], [19.5, 24.0, 15.5, 19.0]])


@pytest.fixture(scope="module")
def game():
    return nash_jax.intersection()


@pytest.fixture(scope="module")
def open_loop(game):
    return nash_jax.solve(game, X0)


@pytest.fixture(scope="module")
def loops(game):
    return {dt: nash_jax.mpc_closed_loop(game, X0, dt) for dt in (0.15, 0.075)}


def _open_loop_states(eq, times):
    ts, xs = np.asarray(eq.ts), np.asarray(eq.states)
    return np.stack(
        [np.stack([np.interp(times, ts[i], xs[i, :, j]) for j in range(xs.shape[2])], -1) for i in range(len(ts))]
    )


def test_the_closed_loop_follows_the_open_loop_equilibrium(loops, open_loop) -> None:
    """An open-loop Nash equilibrium restricted to `[t, T]` from its own state is an
    equilibrium of that subgame, so re-solving every period and holding the first control
    tracks the open-loop trajectory, the closer the shorter the period (zero-order hold):
    halving the period more than halves the largest deviation."""
    errors = {}
    for dt, r in loops.items():
        times = np.asarray(r.times)
        assert times[0] == 0.0 and times[-1] == pytest.approx(3.0) and len(times) == round(3.0 / dt) + 1
        errors[dt] = np.max(np.abs(np.asarray(r.states) - _open_loop_states(open_loop, times)))
    assert errors[0.075] < 0.6 * errors[0.15]
    assert errors[0.075] < 0.5  # metres / (m/s)
    r = loops[0.075]
    np.testing.assert_allclose(np.asarray(r.values), np.asarray(open_loop.values), rtol=0.05)


def test_every_re_solve_converges_warm_started(loops) -> None:
    """Every period's re-solve converged; after the first (cold) one, each followed the
    previous period's equilibrium (its warm start converged) in a few Newton iterations."""
    for r in loops.values():
        assert np.asarray(r.converged).all()
        assert np.asarray(r.followed)[:, 1:].all() and not np.asarray(r.followed)[:, 0].any()
        assert np.asarray(r.iterations)[:, 1:].max() <= 5
        assert np.asarray(r.iterations)[:, 0].min() > 5  # the cold search


def test_controls_and_collisions(game, loops) -> None:
    """The held controls lie in the control box, and `collided` is the game's collision
    test on the closed loop's states."""
    for r in loops.values():
        u = np.asarray(r.controls)
        assert u.shape == (2, len(r.times) - 1, 2)
        assert np.all((u >= -5.0 - 1e-12) & (u <= 10.0 + 1e-12))
        np.testing.assert_array_equal(np.asarray(r.collided), collisions(game, np.asarray(r.states)))
        assert float(r.collision_percent) == pytest.approx(100 * np.mean(np.asarray(r.collided)))


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(x0=np.zeros((2, 3)), dt=0.1), "x0"),
        (dict(x0=np.full((1, 4), np.nan), dt=0.1), "x0"),
        (dict(x0=X0, dt=0.07), "dt"),
        (dict(x0=X0, dt=-0.1), "dt"),
        (dict(x0=X0, dt=0.1, t0=3.0), "t0"),
        (dict(x0=X0, dt=0.1, plant_steps=0), "plant_steps"),
    ],
)
def test_bad_input_raises_naming_the_argument(game, kwargs, name) -> None:
    with pytest.raises(ValueError, match=f"`{name}`"):
        nash_jax.mpc_closed_loop(game, **kwargs)
