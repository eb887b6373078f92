"""Closed-loop rollouts of learned models and the co-state error (`nash_jax.learn`,
docs/LEARNING.md). Crafted co-state networks with a constant structure output hold
constant controls, so the exact trajectories and collisions are known."""

from __future__ import annotations

import numpy as np
import pytest
from test_learn_models import TIMES, _constant_costate_model, synthetic_split

import nash_jax
from nash_jax import learn
from nash_jax.data import collisions


def _const(game, u1, u2):
    """A model whose controls are `(u1, u2)` at every `(x, t)` (no interaction, `lambda_v
    = 2 u` up to `alpha (T - t)`)."""
    return _constant_costate_model(game, np.array([[2 * u1, 3, 3, 0], [2 * u2, 3, 3, 0]]))


X0 = np.array([
    [20.0, 20.0, 20.0, 20.0],  # both reach the zone together: collision
    [20.0, 20.0, 15.0, 18.0],  # player 1 is through before player 2 arrives
])  # fmt: skip


def test_constant_controls_give_the_exact_double_integrator_and_collisions(game) -> None:
    models = learn.stack_models([_const(game, 0.0, 0.0), _const(game, 4.0, -2.0)])
    r = learn.closed_loop(models, game, X0)
    assert r.times.shape == (101,) and r.states.shape == (2, 2, 101, 4) and r.controls.shape == (2, 2, 100, 2)
    t = np.asarray(r.times, float)
    np.testing.assert_allclose(t[-1], 3.0, rtol=1e-6)
    for m, u in enumerate([(0.0, 0.0), (4.0, -2.0)]):
        np.testing.assert_allclose(r.controls[m], np.broadcast_to(u, (2, 100, 2)), atol=1e-5)
        for n in range(2):
            for i, (d, v) in enumerate(((0, 1), (2, 3))):
                exact_d = X0[n, d] + X0[n, v] * t + 0.5 * u[i] * t**2
                np.testing.assert_allclose(r.states[m, n, :, d], exact_d, rtol=1e-5, atol=1e-3)
                np.testing.assert_allclose(r.states[m, n, :, v], X0[n, v] + u[i] * t, rtol=1e-5, atol=1e-4)
    # collisions: exactly SPEC's box test on the rolled-out states
    for m in range(2):
        np.testing.assert_array_equal(r.collided[m], collisions(game, np.asarray(r.states[m])))
    np.testing.assert_array_equal(r.collided[0], [True, False])
    np.testing.assert_allclose(r.collision_percent[0], 50.0)
    # min gap: 0 iff collided; else the L-inf distance of (d1, d2) to the square
    lo, hi = (float(a) for a in game.collision_zone())
    assert float(r.min_gap[0, 0]) == 0.0
    s = np.asarray(r.states[0, 1], float)
    dist = np.maximum(np.maximum(lo - s[:, [0, 2]], s[:, [0, 2]] - hi), 0.0)
    np.testing.assert_allclose(r.min_gap[0, 1], dist.max(1).min(), rtol=1e-5)
    assert 1.0 < float(r.min_gap[0, 1]) < 2.0  # closest near t = 1 s: about 1.4 m on the grid


def test_stacked_rollout_equals_one_model_at_a_time(game) -> None:
    a, b = _const(game, 1.0, 3.0), _const(game, -5.0, 10.0)
    both = learn.closed_loop(learn.stack_models([a, b]), game, X0)
    for m, model in enumerate((a, b)):
        one = learn.closed_loop(model, game, X0)
        np.testing.assert_allclose(one.states[0], both.states[m], rtol=1e-6)
        np.testing.assert_array_equal(one.collided[0], both.collided[m])


def test_costate_error_against_the_bvp_costates(game) -> None:
    split = synthetic_split(game, 5, seed=2, late=1)
    models = learn.stack_models([_const(game, 1.0, -1.0), _const(game, 0.0, 0.0)])
    err = np.asarray(learn.costate_error(models, split, game, TIMES))
    assert err.shape == (2, 2, 2)
    valid = split["grid_index"] >= 0
    alpha, T = float(game.alpha), float(game.horizon)
    for m, u in enumerate([(1.0, -1.0), (0.0, 0.0)]):
        for i, (d, v) in enumerate(((0, 1), (2, 3))):
            truth = split["grid_costates"][..., i, :][valid]
            t = np.broadcast_to(TIMES, valid.shape)[valid]
            pred_v = 2 * u[i] + alpha * (T - t)
            np.testing.assert_allclose(err[m, i, 1], np.mean((pred_v - truth[:, v]) ** 2), rtol=1e-4)
            np.testing.assert_allclose(err[m, i, 0], np.mean((alpha - truth[:, d]) ** 2), rtol=1e-4)


def test_bad_closed_loop_input_raises(game) -> None:
    m = _const(game, 0.0, 0.0)
    with pytest.raises(ValueError, match="x0"):
        learn.closed_loop(m, game, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="dt"):
        learn.closed_loop(m, game, X0, dt=0.07)
    with pytest.raises(ValueError, match="t0"):
        learn.closed_loop(m, game, X0, t0=3.0)
    with pytest.raises(ValueError, match="grid_index"):
        learn.costate_error(m, {"grid_states": 0, "grid_costates": 0}, game, TIMES)
