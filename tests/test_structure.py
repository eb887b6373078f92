"""The co-state structure fit (`nash_jax.data._structure`, SPEC.md: Co-state structure).

Synthetic co-states built from known structures `y` must be recovered exactly; on a few
solved equilibria (one `nash_jax.solve` of four states, module fixture) the reconstructed
controls must match the BVP controls within 0.2 m/s^2 on >= 95 % of the grid samples.
"""

from __future__ import annotations

import itertools

import jax
import numpy as np
import pytest

import nash_jax
from nash_jax.data import _structure as S

K = 301
T = 3.0
TS = np.linspace(0.0, T, K)
# tests/test_dataset.py's two interacting states (player 1 passes first), state 5 of
# latin_hypercube(game, 64, seed=5) rounded (player 2 passes first) and a state outside X0
# where player 2 starts 15 m behind (no close call).
REAL_STATES = np.array(
    [
        (15.0, 25.0, 20.0, 18.0),
        (19.5, 23.5, 15.5, 18.5),
        (16.14, 18.98, 17.1, 18.17),
        (20.0, 25.0, 5.0, 18.0),
    ]
)


def _synthetic(game, ys):
    """Co-states `(N, K, 2, 4)` and controls `(N, K, 2)` of the structures `ys (N, 2, 4)`
    on `TS` (player i's co-state on the joint state: its own entries filled)."""
    ys = np.asarray(ys, float)
    N = ys.shape[0]
    ts = np.broadcast_to(TS, (N, K)).copy()
    lam_d, lam_v = S.reconstruct_costate(ys, ts, game)
    costates = np.zeros((N, K, 2, 4))
    for i, (di, vi) in enumerate(game.player_states):
        costates[:, :, i, di] = lam_d[..., i]
        costates[:, :, i, vi] = lam_v[..., i]
        costates[:, :, i, 2 - 2 * i] = 7.0  # the other player's entries: ignored
    return ts, costates, S.reconstruct_controls(ys, ts, game)


def _y(lam_T, k_in, k_out, q):
    """A structure row with the times at grid points `k_in`, `k_out`."""
    return (lam_T, TS[k_in], TS[k_out], q)


NONE = (0.5, T, T, 0.0)
SYNTHETIC = [
    # (player 1, player 2)
    [_y(-6.5, 0, 87, -32.0), _y(2.0, 0, 71, 235.0)],  # one-sided both, opposite signs
    [NONE, NONE],  # no close call
    [_y(3.0, 40, 90, -12.0), NONE],  # player 1 two-sided
    [NONE, _y(-1.0, 55, 120, -8.0)],  # player 2 two-sided
    [_y(-2.75, 0, 85, 9.0), NONE],  # one interacting, one-sided
    [_y(1.0, 30, 300, 4.0), _y(-4.0, 0, 300, -2.5)],  # windows open until T
    [_y(0.2, 299, 300, 50.0), _y(0.0, 1, 2, -60.0)],  # one-step windows
    [_y(-20.0, 10, 11, 3.0), _y(15.0, 150, 299, 0.7)],
]


def test_exact_recovery_of_synthetic_structures(game) -> None:
    # 8 + 8 trajectories -> 32 rows, three chunks of the pair search (11 rows each)
    ys = np.array(SYNTHETIC + SYNTHETIC[::-1])
    ts, costates, controls = _synthetic(game, ys)
    fit = S.fit_costate_structure(ts, costates, controls, game)
    assert fit.y.shape == (16, 2, 4)
    np.testing.assert_array_equal(fit.t_in, ys[..., 1])
    np.testing.assert_array_equal(fit.t_out, ys[..., 2])
    np.testing.assert_allclose(fit.q, ys[..., 3], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fit.terminal, ys[..., 0], rtol=1e-9, atol=1e-9)
    assert np.all(fit.relative_error < 1e-10)
    assert np.all(fit.control_error < 1e-9)
    np.testing.assert_array_equal(fit.t0, 0.0)
    # with lambda_v(T) taken from the last grid point instead of fitted: the same
    observed = S.fit_costate_structure(ts, costates, controls, game, terminal="observed")
    np.testing.assert_array_equal(observed.y[..., 1:3], ys[..., 1:3])
    np.testing.assert_allclose(observed.y, ys, rtol=1e-9, atol=1e-9)


def test_no_interaction_convention_and_tolerance(game) -> None:
    ys = np.array([[NONE, _y(-1.0, 0, 100, 1e-4)]])  # effect 1e-4 <= AMPLITUDE_TOL
    ts, costates, controls = _synthetic(game, ys)
    fit = S.fit_costate_structure(ts, costates, controls, game)
    np.testing.assert_array_equal(fit.y[0, :, 1:3], T)
    np.testing.assert_array_equal(fit.q, 0.0)
    np.testing.assert_allclose(fit.terminal[0, 0], 0.5, atol=1e-12)
    # with a smaller tolerance the small step is found
    fit = S.fit_costate_structure(ts, costates, controls, game, tol=1e-6)
    np.testing.assert_allclose(fit.y[0, 1], ys[0, 1], rtol=1e-8, atol=1e-12)


def _brute_force_rss(t, v, alpha):
    """Least squares of the model over every pair of grid points, by lstsq."""
    best = np.sum((v - alpha * (T - t) - np.mean(v - alpha * (T - t))) ** 2)
    r = v - alpha * (T - t)
    for a, b in itertools.combinations_with_replacement(range(len(t)), 2):
        g = np.where(np.arange(len(t)) <= b, t[b] - np.maximum(t, t[a]), 0.0)
        X = np.stack([np.ones_like(t), g], axis=1)
        coef, *_ = np.linalg.lstsq(X, r, rcond=None)
        best = min(best, np.sum((X @ coef - r) ** 2))
    return best


def test_fit_is_the_least_squares_optimum_on_noisy_data(game) -> None:
    """On noisy co-states of a short grid the pair search finds the brute-force optimum."""
    rng = np.random.default_rng(0)
    k = 21
    t = np.linspace(0.0, T, k)
    alpha = float(game.alpha)
    N = 6
    costates = np.zeros((N, k, 2, 4))
    for n in range(N):
        for i, (_, vi) in enumerate(game.player_states):
            y = (rng.normal(), t[rng.integers(0, 8)], t[rng.integers(8, k)], rng.normal() * 10)
            _, lv = S.reconstruct_costate(np.array([y, y]), t, game)
            costates[n, :, i, vi] = lv[:, 0] + rng.normal(size=k) * 0.3
    fit = S.fit_costate_structure(np.broadcast_to(t, (N, k)), costates, None, game, tol=0.0)
    assert np.all(np.isnan(fit.control_error))
    for n in range(N):
        for i, (_, vi) in enumerate(game.player_states):
            want = _brute_force_rss(t, costates[n, :, i, vi], alpha)
            np.testing.assert_allclose(fit.rss[n, i], want, rtol=1e-9, atol=1e-12)


def test_reconstruction_formulas_and_controls(game) -> None:
    y = np.array([_y(4.0, 50, 100, 30.0), _y(30.0, 0, 200, -2.0)])  # one trajectory (2, 4)
    lam_d, lam_v = S.reconstruct_costate(y, TS, game)
    assert lam_d.shape == lam_v.shape == (K, 2)
    alpha = float(game.alpha)
    np.testing.assert_allclose(lam_d[:50, 0], alpha)
    np.testing.assert_allclose(lam_d[50:100, 0], alpha - 30.0)
    np.testing.assert_allclose(lam_d[100:, 0], alpha)
    np.testing.assert_allclose(lam_d[:200, 1], alpha + 2.0)
    np.testing.assert_allclose(lam_v[-1], [4.0, 30.0])
    # lambda_v' = -lambda_d: with the steps at grid points lambda_d is constant on each
    # [t_k, t_k+1), so the left Riemann sum from t to T is exact
    steps = lam_d[:-1] * np.diff(TS)[:, None]
    integral = np.concatenate([np.cumsum(steps[::-1], axis=0)[::-1], np.zeros((1, 2))])
    np.testing.assert_allclose(lam_v - lam_v[-1], integral, atol=1e-12)
    u = S.reconstruct_controls(y, TS, game)
    np.testing.assert_allclose(u, np.clip(lam_v / 2, -5.0, 10.0))
    assert u[:, 1].max() == 10.0 and u[:, 0].min() == -5.0  # both bounds hit
    # the game's bounds are used
    narrow = nash_jax.intersection(u_min=-1.0, u_max=2.0)
    assert S.reconstruct_controls(y, TS, narrow).min() == -1.0
    assert S.reconstruct_controls(y, TS, narrow).max() == 2.0


def test_interaction_types_of_synthetic_structures() -> None:
    types = S.interaction_type(np.array(SYNTHETIC))
    assert types.tolist() == [
        S.TWO_TOWARD_ONE,  # q1 < 0 (1 pushed forward), q2 > 0 (2 pushed back)
        S.NO_CLOSE_CALL,
        S.ONE_OVERTAKES_TWO,  # only 1, two-sided, pushed forward
        S.TWO_OVERTAKES_ONE,
        S.ONE_TOWARD_TWO,  # only 1 interacts, pushed back: 2 passes first
        S.ONE_TOWARD_TWO,  # q1 > 0, q2 < 0
        S.ONE_TOWARD_TWO,
        S.TWO_TOWARD_ONE,  # same sign: player 2's effect (0.7 * 1.49) > player 1's (3 * 0.01); 2 pushed back
    ]
    # one-sided, pushed forward alone: that player passes first
    assert S.interaction_type(np.array([_y(0, 0, 80, -5.0), NONE])) == S.TWO_TOWARD_ONE
    assert S.interaction_type(np.array([NONE, _y(0, 0, 80, -5.0)])) == S.ONE_TOWARD_TWO
    assert S.interaction_type(np.array([NONE, _y(0, 0, 80, 5.0)])) == S.TWO_TOWARD_ONE
    # two-sided but pushed back: yielding, not overtaking
    assert S.interaction_type(np.array([_y(0, 20, 80, 5.0), NONE])) == S.ONE_TOWARD_TWO
    # t0 shifts what one-sided means
    y = np.array([_y(0, 100, 200, -5.0), NONE])
    assert S.interaction_type(y, t0=0.0) == S.ONE_OVERTAKES_TWO
    assert S.interaction_type(y, t0=TS[100]) == S.TWO_TOWARD_ONE
    assert S.interaction_type(np.full((2, 4), np.nan)) == S.NO_CLOSE_CALL
    with pytest.raises(ValueError, match="two-player"):
        S.interaction_type(np.zeros((3, 4)))


def test_bad_inputs(game) -> None:
    with pytest.raises(ValueError, match="costates"):
        S.fit_costate_structure(TS[None], np.zeros((1, K, 2)), None, game)
    with pytest.raises(ValueError, match="terminal"):
        S.fit_costate_structure(TS[None], np.zeros((1, K, 2, 4)), None, game, terminal="x")
    with pytest.raises(ValueError, match="players"):
        S.fit_costate_structure(TS[None], np.zeros((1, K, 3, 6)), None, game)
    costates = np.zeros((2, K, 2, 4))
    costates[1, 5, 0, 1] = np.nan
    fit = S.fit_costate_structure(np.broadcast_to(TS, (2, K)), costates, None, game)
    assert np.all(np.isnan(fit.y[1, 0])) and np.all(np.isfinite(fit.y[1, 1]))
    np.testing.assert_array_equal(fit.q[0], 0.0)


# ---------------------------------------------------------------------------------------
# Solved equilibria
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def solved(game):
    eq = jax.tree.map(np.asarray, nash_jax.solve(game, REAL_STATES))
    assert eq.converged.all()
    return eq, S.fit_costate_structure(eq.ts, eq.costates, eq.controls, game)


def test_solved_controls_match_within_tolerance(solved) -> None:
    eq, fit = solved
    report = S.structure_report(fit)
    assert report["control_match"] >= 0.95, report
    per_state = np.mean(np.all(fit.control_error <= 0.2, axis=-1), axis=1)
    assert np.all(per_state >= 0.95), per_state
    assert report["median_relative_error"] < 0.01, report
    # on the paper's T0 (every 10th grid point) as well
    assert S.structure_report(fit, sample_index=np.arange(0, K, 10))["control_match"] >= 0.95


def test_solved_structure_agrees_with_the_costates(solved, game) -> None:
    eq, fit = solved
    alpha = float(game.alpha)
    for n in range(len(REAL_STATES)):
        for i, (di, vi) in enumerate(game.player_states):
            lam_d = eq.costates[n, :, i, di]
            t_in, t_out, q = fit.t_in[n, i], fit.t_out[n, i], fit.q[n, i]
            # terminal co-state -2 (v_i(T) - vbar): fitted with q, it absorbs some of the
            # soft step's misfit (up to 0.34 on 64 Latin-hypercube states)
            np.testing.assert_allclose(fit.terminal[n, i], eq.costates[n, -1, i, vi], atol=0.5)
            if q != 0:
                # observed lambda_d before the step is alpha - q (one-sided steps here)
                assert t_in == eq.ts[n, 0]
                np.testing.assert_allclose(lam_d[0], alpha - q, rtol=0.02)
            np.testing.assert_allclose(lam_d[-1], alpha, rtol=1e-6)


def test_solved_fit_with_the_observed_terminal_costate(solved, game) -> None:
    eq, _ = solved
    fit = S.fit_costate_structure(eq.ts, eq.costates, eq.controls, game, terminal="observed")
    v = [ps[1] for ps in game.player_states]
    np.testing.assert_array_equal(fit.terminal, eq.costates[:, -1, [0, 1], v])
    assert S.structure_report(fit)["control_match"] >= 0.95


def test_solved_signs_and_types(solved, game) -> None:
    """The player who leaves the collision zone first is pushed forward (q <= 0), the other
    back (q >= 0); the interaction type says who passes first."""
    eq, fit = solved
    _, hi = (float(np.asarray(a)) for a in game.collision_zone())
    d = eq.states[:, :, [ps[0] for ps in game.player_states]]
    exit_time = np.array([[eq.ts[n, np.argmax(d[n, :, i] > hi)] for i in range(2)] for n in range(len(d))])
    first = np.argmin(exit_time, axis=1)
    types = fit.interaction_types()
    for n in range(len(d)):
        if types[n] == S.NO_CLOSE_CALL:
            continue
        assert fit.q[n, first[n]] <= 0 and fit.q[n, 1 - first[n]] >= 0, (n, fit.y[n])
        assert types[n] == (S.TWO_TOWARD_ONE if first[n] == 0 else S.ONE_TOWARD_TWO)
    assert set(types.tolist()) == {S.NO_CLOSE_CALL, S.ONE_TOWARD_TWO, S.TWO_TOWARD_ONE}
