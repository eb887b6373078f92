"""`nash_jax.solve` on the intersection game: bookkeeping, the Pontryagin conditions of the
returned solutions re-checked independently, symmetry, time consistency, the no-interaction
limit against the closed form, agreement with scipy's `solve_bvp` (`nash_jax._reference._intersection`),
shapes/batching, and input validation.

Cost control: every distinct (lane batch, number of guesses, options) compiles a set of
programs (20-40 s here), so the module solves few batches and shares them through module
fixtures. `batch_size` counts lanes (state x guess pairs) per compiled Newton round.

- `main`: the default game, the 7 states of `STATES` (per-sample t0) x the first guess
  tier (2 guesses; the other 5 run only for unsolved states) in rounds of `BATCH` = 4 lanes
  (padded; the dense pass runs 4 + 3 padded states);
- `restart`: one state `(n,)` at t0 = 1 (reuses `main`'s programs but the dense pass);
- `far`: the R = 1000 game (no interaction, converges in a few Newton steps) with
  `batch_size=BATCH` (reuses `main`'s programs) and `None` (one more set);
- `one_iteration`: one Newton iteration per guess, 3 guesses, the default and the R = 1000
  game (one more set);
- `one_iteration_five_per_round`: `max_iterations=1` with the default 5 iterations per
  round, R = 1000 game (one more set; shows a package bug).

The default guesses come in tiers (`game.guess_controls()`): the second tier runs only for
states the first did not solve; the `guess_*` outputs index all tiers' rows in order.
"""

from __future__ import annotations

import dataclasses
import re

import jax
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import nash_jax
from nash_jax._reference import _intersection as sr

OPTIONS = nash_jax.SolverOptions()  # the defaults, shared so programs are reused
TOL = OPTIONS.tol
BATCH = 4  # lanes per Newton round; N = 7 states is not a multiple of it either
T = 3.0
K = OPTIONS.num_segments * OPTIONS.steps_per_segment + 1  # every RK4 step on [t0, T]
G = 7  # the game's default guesses (SPEC's seven, over all tiers)
# starts: the guesses, their branch completions, the neighbours' warm starts, the
# improvement starts
S = G * (1 + OPTIONS.branch_neighbours) + OPTIONS.neighbour_passes * (
    OPTIONS.neighbours + OPTIONS.improvement_neighbours
)

# (d1, v1, d2, v2) in SPEC's X0 = [15, 20] x [18, 25] per player.
STATES = np.array(
    [
        (15.0, 25.0, 20.0, 18.0),  # 0: interaction; source of the t0 = 1 restart
        (20.0, 18.0, 15.0, 25.0),  # 1: state 0 with the players swapped
        (19.5, 23.5, 15.5, 18.5),  # 2: mild interaction
        (15.5, 18.5, 19.5, 23.5),  # 3: state 2 swapped
        (18.0, 19.0, 17.0, 24.0),  # 4: interaction
        (16.0, 22.0, 19.0, 21.0),  # 5: played from t0 = 1 (remaining horizon 2 s)
        (17.5, 20.0, 17.5, 20.0),  # 6: symmetric: two mirrored equilibria of equal sum
    ]
)
T0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
SWAPS = [(0, 1), (2, 3)]
SCIPY_STATES = [0, 2, 4, 5, 6]  # compared against solve_bvp
SWAP_STATE = [2, 3, 0, 1]  # (d1, v1, d2, v2) -> (d2, v2, d1, v1)


def _numpy(eq: nash_jax.Equilibria) -> nash_jax.Equilibria:
    return jax.tree.map(np.asarray, eq)


def _bvp_y(eq, n):
    """State n's solution as the oracle's (12, K) array y = (x, lambda_1, lambda_2)."""
    return np.concatenate([eq.states[n], eq.costates[n].reshape(eq.ts.shape[1], -1)], axis=1).T


def _tiers(guesses):
    """`guess_controls()` as a tuple of (G_k, P) tiers (a single array is one tier)."""
    return tuple(guesses) if isinstance(guesses, (tuple, list)) else (guesses,)


def _swap_costates(lam):
    """(..., P, n) co-states of the swapped game: rows and joint-state entries swapped."""
    return lam[..., ::-1, :][..., SWAP_STATE]


# ---------------------------------------------------------------------------------------
# Fixtures (each solves once per module)
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def main(game):
    """The default game on STATES / T0 in padded lane batches of 4; records `progress`."""
    calls = []
    eq = nash_jax.solve(
        game, STATES, T0, options=OPTIONS, batch_size=BATCH, progress=lambda d, n: calls.append((d, n))
    )
    return _numpy(eq), calls


@pytest.fixture(scope="module")
def eq(main) -> nash_jax.Equilibria:
    return main[0]


@pytest.fixture(scope="module")
def scipy_ref():
    """solve_bvp from the same 7 guesses (max_nodes 1000: ~1-2 s per state)."""
    return {
        n: sr.solve_state(STATES[n], t0=float(T0[n]), guesses=sr.DEFAULT_GUESSES_7, max_nodes=1000)
        for n in SCIPY_STATES
    }


K_ONE = (K - 1) // 3  # grid index of t = 1 on [0, 3]


@pytest.fixture(scope="module")
def restart(game, eq):
    """State 0's t0 = 0 equilibrium at t = 1, restarted as a game on [1, 3], given as (n,)."""
    assert (K - 1) % 3 == 0 and eq.ts[0, K_ONE] == pytest.approx(1.0, abs=1e-12)
    x1 = eq.states[0, K_ONE]
    return x1, _numpy(nash_jax.solve(game, x1, 1.0, options=OPTIONS, batch_size=BATCH))


@pytest.fixture(scope="module")
def reintegrated(eq):
    """Each output step re-integrated by the oracle: from every grid point y_k, the PMP
    system `nash_jax._reference._intersection.fun` with the running losses appended, over one step, with
    DOP853 (rtol 1e-12). Per state: the step costs int_{t_k}^{t_k+1} l_i dt, (2, K-1)."""
    out = {}
    for n in range(len(STATES)):
        y = _bvp_y(eq, n)
        m = y.shape[1] - 1
        h = eq.ts[n, 1] - eq.ts[n, 0]

        def rhs(t, z, m=m):
            Y = z.reshape(14, m)
            return np.concatenate([sr.fun(t, Y[:12]), sr.running_cost(Y[:12])]).ravel()

        z0 = np.concatenate([y[:, :-1], np.zeros((2, m))]).ravel()
        sol = solve_ivp(rhs, (0.0, h), z0, method="DOP853", rtol=1e-12, atol=1e-12)
        out[n] = sol.y[:, -1].reshape(14, m)[12:]
    return out


FAR_PARAMS = sr.IntersectionParams(R=1000.0)


@pytest.fixture(scope="module")
def far():
    """R = 1000: the box sits near d = 500 m, out of reach, so phi ~ exp(-2000) = 0."""
    g = nash_jax.intersection(R=1000.0)
    return {
        bs: _numpy(nash_jax.solve(g, STATES, T0, options=OPTIONS, batch_size=bs))
        for bs in (BATCH, None)
    }


NO_CONV_GUESSES = np.array([(5.0, -5.0), (-5.0, 5.0), (0.0, 0.0)])
ONE_ITERATION = nash_jax.SolverOptions(max_iterations=1, round_iterations=1)


@pytest.fixture(scope="module")
def one_iteration(game):
    """State 0 with a single Newton iteration per guess (3 custom guesses), in the default
    game (where one step cannot solve it) and the R = 1000 game (where the LQ system is
    linear: a step from a guess whose clip set is right lands on the solution)."""
    far_game = nash_jax.intersection(R=1000.0)
    return {
        name: _numpy(
            nash_jax.solve(g, STATES[0], guesses=NO_CONV_GUESSES, options=ONE_ITERATION, batch_size=BATCH)
        )
        for name, g in (("default", game), ("far", far_game))
    }


FIVE_PER_ROUND = nash_jax.SolverOptions(max_iterations=1)  # round_iterations=5 by default


@pytest.fixture(scope="module")
def one_iteration_five_per_round():
    far_game = nash_jax.intersection(R=1000.0)
    return _numpy(
        nash_jax.solve(far_game, STATES[0], guesses=NO_CONV_GUESSES, options=FIVE_PER_ROUND, batch_size=BATCH)
    )


# ---------------------------------------------------------------------------------------
# Bookkeeping of the main batch
# ---------------------------------------------------------------------------------------


def test_main_batch_shapes_dtypes_and_echoed_inputs(main) -> None:
    """Every Equilibria field has its documented shape (N=7, K=301, S starts: G=7 guesses
    and the warm starts, P=2, n=4) and dtype; x0/t0 echo the inputs; `progress(lanes_done, lanes_total)` counts the lanes of
    each guess tier that runs (the first: 7 states x its guesses) up to their total."""
    eq, calls = main
    N = len(STATES)
    shapes = dict(
        x0=(N, 4), t0=(N,), values=(N, 2), converged=(N,), residual=(N,), guess=(N,), ts=(N, K),
        states=(N, K, 4), costates=(N, K, 2, 4), controls=(N, K, 2), guess_values=(N, S, 2),
        guess_converged=(N, S), guess_residual=(N, S), guess_iterations=(N, S),
        distinct=(N,), confident=(N,), guess_status=(N, S), guess_source=(N, S),
    )  # fmt: skip
    for name, shape in shapes.items():
        assert getattr(eq, name).shape == shape, name
    for name in ("x0", "t0", "values", "residual", "ts", "states", "costates", "controls", "guess_values"):
        assert getattr(eq, name).dtype == np.float64, name
    assert eq.converged.dtype == bool and eq.guess_converged.dtype == bool
    assert eq.confident.dtype == bool
    for name in ("guess", "guess_iterations", "distinct", "guess_status", "guess_source"):
        assert np.issubdtype(getattr(eq, name).dtype, np.integer), name
    np.testing.assert_array_equal(eq.x0, STATES)
    np.testing.assert_array_equal(eq.t0, T0)
    first_tier = len(_tiers(nash_jax.intersection().guess_controls())[0])
    assert calls and calls[0][1] == N * first_tier
    assert all(0 <= d <= total for d, total in calls)
    assert calls[-1][0] == calls[-1][1]
    tier_one = [d for d, total in calls if total == N * first_tier]
    assert tier_one == sorted(tier_one) and tier_one[-1] == N * first_tier


def test_every_state_converges_with_the_best_sum_selected(eq) -> None:
    """All 7 states converge; the reported equilibrium is the converged guess with the
    lowest V1+V2; failed or never-run guesses (later tiers, 0 iterations) carry NaN values,
    converged ones a residual below tol; no guess exceeds max_iterations."""
    assert eq.converged.all()
    n = np.arange(len(STATES))
    assert eq.guess_converged[n, eq.guess].all()
    # `values` are those of the returned full-system solution (after the polish that
    # recovers the passive co-states), the winning guess's to roundoff
    np.testing.assert_allclose(eq.values, eq.guess_values[n, eq.guess], rtol=1e-10)
    totals = np.where(eq.guess_converged, eq.guess_values.sum(-1), np.inf)
    # the winner: the first start whose sum agrees with the lowest to DISTINCT_RTOL
    from nash_jax._solver._solve import DISTINCT_RTOL

    low = totals.min(axis=1, keepdims=True)
    tie = totals <= low + DISTINCT_RTOL * np.maximum(np.abs(low), 1.0)
    np.testing.assert_array_equal(eq.guess, np.argmax(tie, axis=1))
    np.testing.assert_allclose(eq.guess_values[n, eq.guess].sum(-1), low[:, 0], rtol=DISTINCT_RTOL)
    assert np.all(np.isnan(eq.guess_values[~eq.guess_converged]))
    assert np.all(np.isfinite(eq.guess_values[eq.guess_converged]))
    assert np.all(eq.guess_residual[eq.guess_converged] < TOL)
    assert not eq.guess_converged[eq.guess_iterations == 0].any()
    assert np.all((eq.guess_iterations >= 0) & (eq.guess_iterations <= OPTIONS.max_iterations))


def test_search_diagnostics_describe_the_starts(eq) -> None:
    """`distinct` counts the different sums among a state's converged starts, `confident`
    says whether at least two starts converged, `guess_status` is CONVERGED exactly where
    `guess_converged`, NOT_RUN exactly where no iteration ran, and the guesses have no
    source state."""
    totals = np.where(eq.guess_converged, eq.guess_values.sum(-1), np.nan)
    for n in range(len(STATES)):
        found = np.sort(totals[n][np.isfinite(totals[n])])
        want = 1 + int(np.sum(np.diff(found) > 1e-6 * np.maximum(np.abs(found[:-1]), 1.0)))
        assert eq.distinct[n] == want, n
    np.testing.assert_array_equal(eq.confident, eq.guess_converged.sum(axis=1) >= 2)
    np.testing.assert_array_equal(eq.guess_status == nash_jax.GuessStatus.CONVERGED, eq.guess_converged)
    np.testing.assert_array_equal(eq.guess_status == nash_jax.GuessStatus.NOT_RUN, eq.guess_iterations == 0)
    assert np.all(eq.guess_source[:, :G] == -1)
    # the symmetric state 6 has two mirrored equilibria of equal sum: one distinct sum
    assert eq.distinct[6] >= 1


def test_the_default_grid_resolves_the_default_game(eq) -> None:
    """`discretisation_error` (the values' change when the returned solution is
    integrated with half the RK4 step) is finite and below `DISCRETISATION_RTOL` on the
    paper's game; NaN where a state did not converge."""
    from nash_jax._solver._solve import DISCRETISATION_RTOL

    assert np.all(np.isfinite(eq.discretisation_error))
    assert np.all((eq.discretisation_error >= 0) & (eq.discretisation_error < DISCRETISATION_RTOL))
    # so no state was solved again on a finer grid
    assert np.all(eq.steps_per_segment == OPTIONS.steps_per_segment)


def test_returned_residual_is_below_tolerance(eq) -> None:
    """The returned (dense, full-system) solution of every converged state has a shooting
    residual below tol, as has its winning guess."""
    assert np.all(eq.residual < TOL)
    n = np.arange(len(STATES))
    assert np.all(eq.guess_residual[n, eq.guess] < TOL)


# ---------------------------------------------------------------------------------------
# The Pontryagin conditions of the returned solutions, re-checked on the output grid
# ---------------------------------------------------------------------------------------


def test_grid_and_boundary_conditions(eq) -> None:
    """ts is uniform on [t0, T] with K points; states[0] == x0 exactly; at ts[-1] each
    player's co-state is (alpha, -2 (v_i - vbar)) on its own entries and 0 elsewhere, to the
    solver tolerance (the terminal defect is part of the shooting residual)."""
    for n in range(len(STATES)):
        t = eq.ts[n]
        assert t[0] == T0[n] and t[-1] == T
        np.testing.assert_allclose(np.diff(t), (T - T0[n]) / (K - 1), rtol=1e-9)
        np.testing.assert_array_equal(eq.states[n, 0], STATES[n])
        xT = eq.states[n, -1]
        want = np.array([[1e-6, -2 * (xT[1] - 18.0), 0, 0], [0, 0, 1e-6, -2 * (xT[3] - 18.0)]])
        np.testing.assert_allclose(eq.costates[n, -1], want, rtol=0, atol=TOL)


def test_controls_are_the_control_law_of_the_returned_costates(eq) -> None:
    """controls[k, i] == clip(lambda_i[v_i](t_k) / 2, -5, 10) at every grid point."""
    lam_v = np.stack([eq.costates[:, :, 0, 1], eq.costates[:, :, 1, 3]], axis=-1)
    np.testing.assert_allclose(eq.controls, np.clip(lam_v / 2, -5.0, 10.0), rtol=0, atol=1e-13)


def test_states_and_costates_follow_the_dynamics_on_the_grid(eq) -> None:
    """Trapezoid rule on every output step, with error bounds from the returned solution:

    - d_i' = v_i: error <= h^3/12 sup|d_i'''| = h^3/12 sup|u_i'|, and |u_i'| <= |lambda_i[d_i]|/2
      (u_i = clip(lambda_i[v_i]/2), lambda_i[v_i]' = -lambda_i[d_i]);
    - v_i' = u_i: u_i is Lipschitz with that constant, so error <= h^2/4 sup|u_i'|;
    - lambda_i[v_j]' = -lambda_i[d_j]: error <= h^2/4 sup|d phi_i / d d_j| (the oracle's rhs).

    The sups are taken over the grid, with a 50% allowance for RK4's own local error and for
    peaks between grid points. A misaligned grid, or states/controls/co-states of different
    guesses, breaks these by orders of magnitude (h v ~ 0.1 m per step)."""
    params = sr.IntersectionParams()
    for n in range(len(STATES)):
        t, x, u, lam = eq.ts[n], eq.states[n], eq.controls[n], eq.costates[n]
        h = t[1] - t[0]
        F = sr.fun(t, _bvp_y(eq, n), params)  # (12, K)
        for i in range(2):
            lip_u = 0.5 * np.abs(lam[:, i, 2 * i]).max()
            d, v = x[:, 2 * i], x[:, 2 * i + 1]
            err_d = np.abs(np.diff(d) - h * (v[1:] + v[:-1]) / 2)
            err_v = np.abs(np.diff(v) - h * (u[1:, i] + u[:-1, i]) / 2)
            assert err_d.max() <= 1.5 * h**3 / 12 * lip_u + 1e-11, (n, i, err_d.max())
            assert err_v.max() <= 1.5 * h**2 / 4 * lip_u + 1e-11, (n, i, err_v.max())
            for j in range(2):
                lam_d, lam_v = lam[:, i, 2 * j], lam[:, i, 2 * j + 1]
                lip = np.abs(F[4 + 4 * i + 2 * j]).max()
                err = np.abs(np.diff(lam_v) + h * (lam_d[1:] + lam_d[:-1]) / 2)
                assert err.max() <= 1.5 * h**2 / 4 * lip + 1e-11, (n, i, j, err.max())


def test_values_are_the_cost_of_the_returned_trajectory(eq, reintegrated) -> None:
    """V_i = int (u_i^2 + phi_i) dt + g_i(x(T)), re-integrated by the oracle step by step
    from the returned grid points, equals the reported values to 1e-4 relative (distinct
    equilibria of one state differ by more than 1%, mirrored ones swap V1 and V2). A plain
    Simpson rule on the output grid is not accurate enough: the penalty varies on
    1/(gamma v) ~ 0.01 s, the grid step."""
    for n in range(len(STATES)):
        V = reintegrated[n].sum(axis=1) + sr.terminal_cost(eq.states[n, -1])
        np.testing.assert_allclose(eq.values[n], V, rtol=1e-4, err_msg=f"state {n}")


# ---------------------------------------------------------------------------------------
# Symmetry, scipy, time consistency
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(("a", "b"), SWAPS)
def test_swapping_the_players_swaps_the_equilibrium(eq, a, b) -> None:
    """x0 = (d1,v1,d2,v2) and (d2,v2,d1,v1) give swapped values (1e-6 relative), swapped
    state and control trajectories, and swapped co-states."""
    assert np.array_equal(STATES[b], STATES[a][SWAP_STATE])
    np.testing.assert_allclose(eq.values[b], eq.values[a][::-1], rtol=1e-6)
    np.testing.assert_allclose(eq.states[b], eq.states[a][:, SWAP_STATE], rtol=0, atol=1e-6)
    np.testing.assert_allclose(eq.controls[b], eq.controls[a][:, ::-1], rtol=0, atol=1e-6)
    scale = np.abs(eq.costates[a]).max()
    np.testing.assert_allclose(eq.costates[b], _swap_costates(eq.costates[a]), rtol=0, atol=1e-6 * scale)


@pytest.mark.parametrize("n", SCIPY_STATES)
def test_agrees_with_scipy_solve_bvp(eq, scipy_ref, n) -> None:
    """Against solve_bvp (tol 1e-3) from the same seven guesses: the best V1+V2 and each
    V_i within 0.1%, and x(t), u(t) within 0.05 at 13 times on [t0, T]. For the
    symmetric state the two mirrored equilibria tie in V1+V2, so either orientation is
    accepted for the per-player checks."""
    ref = scipy_ref[n]
    assert ref.converged
    V_ref = ref.values
    V = eq.values[n]
    assert abs(V.sum() - V_ref.sum()) <= 1e-3 * abs(V_ref.sum()), (V, V_ref)
    idx = np.linspace(0, K - 1, 13).round().astype(int)
    y_ref = ref.trajectory(eq.ts[n, idx])
    x_ref, u_ref = y_ref[:4].T, np.clip(y_ref[[5, 11]].T / 2, -5.0, 10.0)
    if np.array_equal(STATES[n][:2], STATES[n][2:]) and not np.allclose(V, V_ref, rtol=1e-3):
        V_ref, x_ref, u_ref = V_ref[::-1], x_ref[:, SWAP_STATE], u_ref[:, ::-1]
    np.testing.assert_allclose(V, V_ref, rtol=1e-3)
    np.testing.assert_allclose(eq.states[n, idx], x_ref, rtol=0, atol=0.05)
    np.testing.assert_allclose(eq.controls[n, idx], u_ref, rtol=0, atol=0.05)


def test_state_played_from_t0_1(eq, scipy_ref) -> None:
    """A state solved with t0 = 1 (per-sample t0 in a batch whose other states start at 0)
    is an equilibrium on [1, 3]: ts spans [1, 3], starts at x0, and its values match
    solve_bvp at t0 = 1 within 0.1%."""
    n = 5
    assert eq.ts[n, 0] == 1.0 and eq.ts[n, -1] == 3.0
    np.testing.assert_array_equal(eq.states[n, 0], STATES[n])
    ref = scipy_ref[n]
    assert ref.t0 == 1.0 and ref.converged
    np.testing.assert_allclose(eq.values[n], ref.values, rtol=1e-3)


def test_time_consistency_of_the_restarted_equilibrium(eq, restart, reintegrated) -> None:
    """Restarting state 0's equilibrium at (x*(1), t0 = 1) gives the same remaining
    trajectory (states, co-states) on the grid points the two runs share (t = 1, 1.02, ...,
    3) and values equal to the remaining cost of the t0 = 0 solution (an open-loop Nash
    equilibrium restricts to an equilibrium of the remaining game; the solver selects the
    same one). The RK4 steps differ (0.01 vs 0.0067 s), but after t = 1 the penalty is
    <= 3e-5 on this trajectory, where RK4 is near exact: tolerance 1e-6, measured ~1e-9."""
    x1, rs = restart
    assert rs.converged[0] and rs.residual[0] < TOL
    assert rs.ts[0, 0] == 1.0 and rs.ts[0, -1] == 3.0
    np.testing.assert_array_equal(rs.states[0, 0], x1)
    orig, new = slice(K_ONE, None, 2), slice(None, None, 3)
    np.testing.assert_allclose(rs.ts[0, new], eq.ts[0, orig], rtol=0, atol=1e-12)
    np.testing.assert_allclose(rs.states[0, new], eq.states[0, orig], rtol=0, atol=1e-6)
    scale = np.abs(eq.costates[0, K_ONE:]).max()
    np.testing.assert_allclose(rs.costates[0, new], eq.costates[0, orig], rtol=0, atol=1e-6 * scale)
    remaining = reintegrated[0][:, K_ONE:].sum(axis=1) + sr.terminal_cost(eq.states[0, -1])
    np.testing.assert_allclose(rs.values[0], remaining, rtol=1e-6)


def test_single_state_input_gives_a_batch_of_one(restart) -> None:
    """x0 of shape (n,) returns every field with a leading axis of N = 1."""
    x1, rs = restart
    assert x1.shape == (4,)
    assert rs.x0.shape == (1, 4) and rs.t0.shape == (1,) and rs.values.shape == (1, 2)
    assert rs.converged.shape == (1,) and rs.ts.shape == (1, K)
    assert rs.states.shape == (1, K, 4) and rs.costates.shape == (1, K, 2, 4)
    assert rs.controls.shape == (1, K, 2) and rs.guess_values.shape == (1, S, 2)
    assert rs.guess_converged.shape == (1, S) and rs.guess_iterations.shape == (1, S)
    # one state has no neighbours: no warm start runs
    assert np.all(rs.guess_status[:, G:] == nash_jax.GuessStatus.NOT_RUN)
    assert np.all(rs.guess_source == -1)


def test_a_failed_guess_is_completed_from_its_nearest_success(eq) -> None:
    """Branch completion: for every (state, guess) that ran and failed, the guess's first
    completion column ran, seeded (`guess_source`) by the nearest state of the batch
    (among `BRANCH_CANDIDATES`, same `t0`) whose start from that guess converged; every
    other completion column did not run and names no source."""
    from nash_jax._solver._solve import BRANCH_CANDIDATES, _nearest_states

    b = OPTIONS.branch_neighbours
    assert b == 1
    status, ok, source = eq.guess_status[:, :G], eq.guess_converged[:, :G], eq.guess_source
    near = _nearest_states(STATES, T0, BRANCH_CANDIDATES)
    completions = 0
    for i in range(len(STATES)):
        for c in range(G):
            col = G + c
            donors = [j for j in near[i] if j >= 0 and ok[j, c]]
            if status[i, c] != nash_jax.GuessStatus.NOT_RUN and not ok[i, c] and donors:
                assert source[i, col] == donors[0], (i, c)
                assert eq.guess_status[i, col] != nash_jax.GuessStatus.NOT_RUN
                completions += 1
            else:
                assert source[i, col] == -1 and eq.guess_status[i, col] == nash_jax.GuessStatus.NOT_RUN
    assert completions > 0  # the hand-picked states have failed guesses to complete


def test_branch_completions_take_full_newton_steps(game, eq, monkeypatch) -> None:
    """The branch completions (the only starts from another state's root in a cold solve
    of the default game, with the improvement pass off) run with full Newton steps, the
    cold guesses with the line search; the same results as the module's solve."""
    from nash_jax._solver import _solve

    assert OPTIONS.improvement_neighbours == 0
    calls = []
    original = _solve._run_newton

    def spy(*args, **kwargs):
        out = original(*args, **kwargs)
        full = args[11] if len(args) > 11 else kwargs.get("full_step", False)
        calls.append((bool(full), len(args[4])))
        return out

    monkeypatch.setattr(_solve, "_run_newton", spy)
    again = _numpy(nash_jax.solve(game, STATES, T0, options=OPTIONS, batch_size=BATCH))
    completions = int(np.sum(eq.guess_status[:, G : G * (1 + OPTIONS.branch_neighbours)]
                             != nash_jax.GuessStatus.NOT_RUN))  # fmt: skip
    assert completions > 0
    assert [n for full, n in calls if full] == [completions]
    assert calls[0] == (False, len(STATES) * len(_tiers(game.guess_controls())[0]))
    np.testing.assert_array_equal(again.guess_iterations, eq.guess_iterations)
    np.testing.assert_array_equal(again.values, eq.values)


def test_nearest_states_share_t0_and_exclude_themselves() -> None:
    """`_nearest_states`: the k nearest other states by range-scaled distance among those
    with the same t0; -1 where a t0 group has fewer; repeated states still exclude
    themselves."""
    from nash_jax._solver._solve import _nearest_states

    x0 = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [0.0, 0.0], [0.5, 10.0]])
    t0 = np.array([0.0, 0.0, 0.0, 0.0, 1.0])
    near = _nearest_states(x0, t0, 2)
    # states 0 and 3 repeat each other: equally near to state 1, in either order
    np.testing.assert_array_equal(near[[0, 2, 3]], [[3, 1], [1, 0], [0, 1]])
    assert sorted(near[1]) == [0, 3]
    np.testing.assert_array_equal(near[4], [-1, -1])  # alone at t0 = 1
    assert not np.any(near == np.arange(5)[:, None])


def test_a_state_whose_guesses_fail_is_solved_from_its_neighbour(monkeypatch) -> None:
    """Warm starts from neighbours: in the R = 1000 game, two nearby states whose cold
    starts are made to diverge (NaN unknowns) are solved from a third state's equilibrium,
    with `guess_source` naming it; that is the equilibrium the undisturbed search finds."""
    from nash_jax._solver import _solve

    far_game = nash_jax.intersection(R=1000.0)
    x0 = np.stack([STATES[2], STATES[2] + 0.1, STATES[2] - 0.1])
    original = _solve._initial_unknowns

    def broken_for_two(game, options, active, mesh, x, t, controls):
        y = original(game, options, active, mesh, x, t, controls)
        bad = np.any(np.asarray(x) != x0[0], axis=1)[:, None]
        return nash_jax.ShootingUnknowns(
            np.where(bad, np.nan, np.asarray(y.costates0)), np.asarray(y.nodes)
        )

    undisturbed = _numpy(nash_jax.solve(far_game, x0, options=OPTIONS, batch_size=BATCH))
    monkeypatch.setattr(_solve, "_initial_unknowns", broken_for_two)
    eq = _numpy(nash_jax.solve(far_game, x0, options=OPTIONS, batch_size=BATCH))
    assert eq.converged.all()
    assert not eq.guess_converged[1:, :G].any() and eq.guess_converged[0, :G].any()
    # entered with non-finite unknowns: stopped as diverged without a Newton step
    assert np.all(eq.guess_status[1:, :G] == nash_jax.GuessStatus.DIVERGED)
    assert np.all(eq.guess_iterations[1:, :G] == 0)
    assert np.all(eq.guess[1:] >= G)
    np.testing.assert_array_equal(eq.guess_source[[1, 2], eq.guess[1:]], [0, 0])
    np.testing.assert_allclose(eq.values, undisturbed.values, rtol=1e-9)


def test_a_continuation_of_another_structure_is_refused(monkeypatch, game) -> None:
    """`solve` refuses a `continuation()` whose games differ from the game in a static
    field (here the penalty form), naming the method, before solving anything."""
    other = nash_jax.intersection(penalty="shared")
    monkeypatch.setattr(nash_jax.IntersectionGame, "continuation", lambda self: (other,))
    with pytest.raises(ValueError, match=r"continuation\(\) must return games of the same"):
        nash_jax.solve(game, STATES[0], options=OPTIONS)


# ---------------------------------------------------------------------------------------
# No-interaction limit and batching
# ---------------------------------------------------------------------------------------


def test_no_interaction_limit_matches_lq_closed_form(far) -> None:
    """With R = 1000 each player solves its own LQ problem: values equal
    `lq_closed_form` to 1e-8 relative or 1e-10 absolute (a player already at vbar has
    V = -alpha d(T) ~ -7e-5) -- the trajectory is polynomial (d cubic, v quadratic,
    lambda_v affine) so RK4 is exact, and Newton is exact on the linear system once the clip
    set is settled; every guess that runs finds that unique equilibrium; lambda_i[d_i] =
    alpha and the controls are affine in t with slope -alpha/2."""
    eq = far[BATCH]
    ran = eq.guess_iterations > 0
    assert eq.converged.all() and eq.guess_converged[ran].all() and ran[:, 0].all()
    lq = np.stack([sr.lq_closed_form(x, t, FAR_PARAMS) for x, t in zip(STATES, T0)])
    np.testing.assert_allclose(eq.values, lq, rtol=1e-8, atol=1e-10)
    want = np.broadcast_to(lq[:, None], eq.guess_values.shape)
    np.testing.assert_allclose(eq.guess_values[ran], want[ran], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(eq.costates[:, :, 0, 0], 1e-6, rtol=0, atol=1e-9)
    np.testing.assert_allclose(eq.costates[:, :, 1, 2], 1e-6, rtol=0, atol=1e-9)
    du = np.diff(eq.controls, axis=1) / np.diff(eq.ts, axis=1)[..., None]
    np.testing.assert_allclose(du, -0.5e-6, rtol=0, atol=1e-9)


def test_batch_size_does_not_change_results(far) -> None:
    """Lanes in padded rounds of 4 (7 states in dense batches of 4 + 3 padded) give the
    same shapes, values and trajectories as batch_size=None (all at once), to roundoff."""
    a, b = far[BATCH], far[None]
    for field in dataclasses.fields(a):
        x, y = getattr(a, field.name), getattr(b, field.name)
        assert x.shape == y.shape, field.name
        if x.dtype == np.float64:
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-11, err_msg=field.name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=field.name)


@pytest.mark.parametrize("slots", [64, 48])
def test_rounds_run_only_the_live_lanes_and_lose_no_lane(monkeypatch, slots) -> None:
    """The continuous-batching scheduler (`_run_newton`), with the compiled round replaced
    by a stand-in whose lane `k` needs `need[k]` iterations and which, like the real one,
    computes only the first `live` lanes: every lane runs exactly
    `min(need, max_iterations)` iterations and gets its own result back (none lost or
    duplicated); the live lanes are the first `live` slots, every one a distinct lane, and
    `live` is all slots while lanes are pending, then the lanes left."""
    from nash_jax._solver import _solve

    rng = np.random.default_rng(3)
    total, max_it, per_round = 150, 40, 5
    need = rng.integers(1, 60, size=total)  # some lanes never converge
    lives, done = [], set()

    def round_stand_in(game, options, active, mesh, x0, t0, y, budget, live, sparsity=None, steps=None,
                       full_step=None):
        assert x0.shape[0] == slots and np.asarray(live).shape == (1,)
        n = int(np.asarray(live)[0])
        lives.append(n)
        ids = np.asarray(x0)[:n, 1].astype(int)
        assert np.unique(ids).size == n == min(slots, total - len(done))
        lane_need = np.asarray(x0)[:, 0].astype(int)
        so_far = max_it - np.asarray(budget)
        steps = np.minimum(np.minimum(per_round, lane_need - so_far), np.asarray(budget))
        steps[n:] = 0  # not computed
        stopped = (so_far + steps >= lane_need) & (np.arange(slots) < n)
        done.update(ids[(stopped | (so_far + steps >= max_it))[:n]].tolist())
        y_new = nash_jax.ShootingUnknowns(np.asarray(y.costates0) + steps[:, None], y.nodes)
        return y_new, stopped, stopped, steps, np.ones(slots)  # every lane stalls

    monkeypatch.setattr(_solve, "_newton_round", round_stand_in)
    options = nash_jax.SolverOptions(
        max_iterations=max_it, round_iterations=per_round, stall_iterations=10
    )
    x0 = np.stack([need, np.arange(total)], axis=1).astype(float)
    y0 = nash_jax.ShootingUnknowns(np.zeros((total, 1)), np.arange(total, dtype=float)[:, None, None])
    # every lane its own state: no other lane of its state converges, so none is stopped
    # as stalled although every residual stalls
    states = np.arange(total)
    y, iterations, status = _solve._run_newton(
        None, options, None, None, x0, np.zeros(total), y0, slots, None, states
    )
    want = np.minimum(need, max_it)
    np.testing.assert_array_equal(iterations, want)
    # converged (stopped) where the need was met within the budget, else out of iterations
    np.testing.assert_array_equal(
        status, np.where(need <= max_it, nash_jax.GuessStatus.CONVERGED, nash_jax.GuessStatus.MAX_ITERATIONS)
    )
    np.testing.assert_array_equal(y.costates0[:, 0], want)
    np.testing.assert_array_equal(y.nodes[:, 0, 0], np.arange(total))  # each lane its own
    assert lives[0] == slots and lives[-1] < slots
    assert all(a >= b for a, b in zip(lives, lives[1:]) if b < slots), lives


@pytest.mark.parametrize("slots", [1, 2, 3, 16])
def test_stalled_lanes_stop_once_another_guess_of_their_state_converged(monkeypatch, slots) -> None:
    """The stall rule in the scheduler, with a stand-in round: state `s` has two lanes;
    lane `2s` converges after `need[s]` iterations (or never), lane `2s + 1` has a
    residual that falls `rate[s]`-fold per round. A lane whose residual fell less than
    10-fold over the last 10 iterations stops at that round's end once its sibling has
    converged, and only then; a state's two lanes enter the batch together (so the result
    does not depend on `slots`); with one slot they cannot, and the rule is off."""
    from nash_jax._solver import _solve

    need = np.array([7, 7, 40, 12, 100, 3, 23])  # 100: never
    rate = np.array([1.0, 100.0, 1.0, 2.0, 1.0, 3.0, 1.0])
    max_it, per_round = 40, 5
    states = np.repeat(np.arange(need.size), 2)
    total = states.size
    entered, rounds = {}, []

    def round_stand_in(game, options, active, mesh, x0, t0, y, budget, live, sparsity=None, steps=None,
                       full_step=None):
        n = int(np.asarray(live)[0])
        lane = np.asarray(x0)[:, 0].astype(int)
        so_far = max_it - np.asarray(budget)
        rounds.append(n)
        for i in lane[:n]:
            entered.setdefault(int(i), len(rounds))
        s = lane // 2
        first = lane % 2 == 0
        steps = np.minimum(per_round, np.asarray(budget))
        steps = np.where(first, np.minimum(steps, np.maximum(need[s] - so_far, 1)), steps)
        converged = first & (so_far + steps >= need[s]) & (np.arange(slots) < n)
        residual = np.where(first, 1.0, rate[s] ** -(so_far / per_round))  # at so_far + steps - 1
        steps[n:] = 0
        return y, converged, converged, steps, residual

    monkeypatch.setattr(_solve, "_newton_round", round_stand_in)
    options = nash_jax.SolverOptions(
        max_iterations=max_it, round_iterations=per_round, stall_iterations=10
    )
    x0 = np.stack([np.arange(total), np.zeros(total)], axis=1).astype(float)
    y0 = nash_jax.ShootingUnknowns(np.zeros((total, 1)), np.zeros((total, 1, 1)))
    _, iterations, status = _solve._run_newton(
        None, options, None, None, x0, np.zeros(total), y0, slots, None, states
    )
    first_lane, second_lane = iterations[0::2], iterations[1::2]
    np.testing.assert_array_equal(first_lane, np.minimum(need, max_it))
    # residual after rounds 1, 2, 3 is rate^0, rate^-1, rate^-2: rounds 1 and 3 ten
    # iterations apart, so a lane stalls at iteration 15 unless rate^2 >= 10, and then stops
    # at the first round end (15, 20, ...) at which its sibling has converged
    sibling_done = np.maximum(15, -(-np.minimum(need, max_it) // per_round) * per_round)
    stalls = rate**2 < 10
    want = np.where(stalls & (need <= max_it), sibling_done, max_it)
    np.testing.assert_array_equal(want, [15, 40, 40, 15, 40, 15, 25])  # the cases above
    stalled = status[1::2] == nash_jax.GuessStatus.STALLED
    if slots == 1:
        np.testing.assert_array_equal(second_lane, max_it)
        assert not stalled.any()
        return
    np.testing.assert_array_equal(second_lane, want)
    # a lane stopped before max_iterations is marked stalled, the others out of iterations
    np.testing.assert_array_equal(stalled, want < max_it)
    np.testing.assert_array_equal(status[1::2][~stalled], nash_jax.GuessStatus.MAX_ITERATIONS)
    # the two lanes of a state entered in the same round
    assert all(entered[2 * s] == entered[2 * s + 1] for s in range(need.size)), entered


def test_no_converged_guess_gives_nan_not_a_value(one_iteration) -> None:
    """With one Newton iteration per guess the default game's state 0 cannot converge:
    converged is False, values are NaN, every guess is marked failed with NaN values after
    exactly 1 iteration, and the kept trajectory (guess of the smallest residual) starts at
    x0 and has a residual above tol. Custom guesses set G = 3."""
    eq = one_iteration["default"]
    # the warm-start columns (branch completions of each of the 3 guesses, neighbours,
    # improvements): none run
    warm = 3 * ONE_ITERATION.branch_neighbours + ONE_ITERATION.neighbour_passes * (
        ONE_ITERATION.neighbours + ONE_ITERATION.improvement_neighbours
    )
    assert eq.values.shape == (1, 2) and eq.guess_values.shape == (1, 3 + warm, 2)
    assert not eq.converged[0]
    assert np.all(np.isnan(eq.values))
    assert not eq.guess_converged.any() and not eq.confident.any() and eq.distinct[0] == 0
    assert np.isnan(eq.discretisation_error[0])
    assert np.all(np.isnan(eq.guess_values))
    np.testing.assert_array_equal(eq.guess_iterations, [[1, 1, 1] + [0] * warm])
    np.testing.assert_array_equal(
        eq.guess_status, [[nash_jax.GuessStatus.MAX_ITERATIONS] * 3 + [nash_jax.GuessStatus.NOT_RUN] * warm]
    )
    assert eq.guess[0] == np.argmin(eq.guess_residual[0])
    assert np.all(eq.guess_residual >= TOL) and eq.residual[0] >= TOL
    np.testing.assert_array_equal(eq.states[0, 0], STATES[0])
    np.testing.assert_array_equal(eq.ts[0, [0, -1]], [0.0, T])


def test_converged_means_residual_below_tol(one_iteration) -> None:
    """`guess_converged` is exactly `guess_residual < tol` (finite values), and a state
    converges exactly when its returned solution's residual is below tol."""
    for eq in one_iteration.values():
        np.testing.assert_array_equal(eq.guess_converged, eq.guess_residual < TOL)
        np.testing.assert_array_equal(eq.converged, eq.residual < TOL)


def test_max_iterations_bounds_the_newton_iterations(one_iteration_five_per_round) -> None:
    """No guess runs more Newton iterations than `max_iterations`."""
    assert np.all(one_iteration_five_per_round.guess_iterations <= FIVE_PER_ROUND.max_iterations)


# ---------------------------------------------------------------------------------------
# Input validation (raises before anything is compiled)
# ---------------------------------------------------------------------------------------

_X2 = STATES[:2]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(x0=np.zeros(5)), "x0"),
        (dict(x0=np.zeros((2, 3))), "x0"),
        (dict(x0=np.zeros((2, 4, 1))), "x0"),
        (dict(x0=np.zeros((0, 4))), "x0"),
        (dict(x0=np.zeros(0)), "x0"),
        (dict(x0=np.array([15.0, np.nan, 20.0, 18.0])), "x0"),
        (dict(x0=np.array([[15.0, 25.0, 20.0, 18.0], [15.0, 25.0, np.inf, 18.0]])), "x0"),
        (dict(x0=_X2, t0=3.0), "t0"),
        (dict(x0=_X2, t0=3.5), "t0"),
        (dict(x0=_X2, t0=-0.1), "t0"),
        (dict(x0=_X2, t0=np.nan), "t0"),
        (dict(x0=_X2, t0=np.inf), "t0"),
        (dict(x0=_X2, t0=np.array([0.0, 3.0])), "t0"),
        (dict(x0=_X2, t0=np.array([0.0, np.nan])), "t0"),
        (dict(x0=_X2, t0=np.zeros(3)), "t0"),
        (dict(x0=_X2, t0=np.zeros((2, 1))), "t0"),
        (dict(x0=_X2, guesses=np.zeros(7)), "guesses"),
        (dict(x0=_X2, guesses=np.zeros((7, 3))), "guesses"),
        (dict(x0=_X2, guesses=np.zeros((0, 2))), "guesses"),
        (dict(x0=_X2, guesses=np.array([[0.0, np.nan]])), "guesses"),
    ],
)
def test_invalid_inputs_raise_naming_the_argument(game, kwargs, field) -> None:
    """Wrong shapes, non-finite entries, t0 outside [0, T), or an empty batch raise
    ValueError naming the argument."""
    kwargs = dict(kwargs)
    x0 = kwargs.pop("x0")
    with pytest.raises(ValueError, match=re.escape(f"`{field}`")):
        nash_jax.solve(game, x0, **kwargs)


def test_unknown_segment_jacobian_method_raises_naming_it(game) -> None:
    """`MultipleShooting(jacobian=...)` accepts "forward" and "variational" only."""
    with pytest.raises(ValueError, match=re.escape("`jacobian`")):
        nash_jax.MultipleShooting(game, 30, 10, jacobian="reverse")


@pytest.mark.parametrize("guesses", [[], ()])
def test_empty_guess_sequence_raises_naming_it(game, guesses) -> None:
    """guesses=[] (no tier at all) raises ValueError naming `guesses`."""
    with pytest.raises(ValueError, match=re.escape("`guesses`")):
        nash_jax.solve(game, _X2, guesses=guesses)


@pytest.mark.parametrize("batch_size", [0, -1])
def test_invalid_batch_size_raises_naming_it(game, batch_size) -> None:
    """A non-positive batch_size raises ValueError naming `batch_size`."""
    with pytest.raises(ValueError, match="batch_size"):
        nash_jax.solve(game, _X2, batch_size=batch_size)


def test_x0_shape_error_reports_the_given_shape(game) -> None:
    """The x0 shape error quotes the shape the caller passed."""
    with pytest.raises(ValueError, match=re.escape("got (5,)")):
        nash_jax.solve(game, np.zeros(5))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(num_segments=0), "num_segments"),
        (dict(steps_per_segment=0), "steps_per_segment"),
        (dict(search_steps_per_segment=0), "search_steps_per_segment"),
        (dict(refine_iterations=0), "refine_iterations"),
        (dict(stall_iterations=7), "stall_iterations"),
        (dict(stall_iterations=0), "stall_iterations"),
        (dict(stall_factor=1.0), "stall_factor"),
        (dict(max_iterations=0), "max_iterations"),
        (dict(round_iterations=0), "round_iterations"),
        (dict(max_step=0.0), "max_step"),
        (dict(max_step=float("nan")), "max_step"),
        (dict(backtracking=()), "backtracking"),
        (dict(backtracking=(1.0, 1.5)), "backtracking"),
        (dict(backtracking=(1.0, 0.0)), "backtracking"),
        (dict(tol=0.0), "tol"),
        (dict(tol=float("nan")), "tol"),
        (dict(discretisation_rtol=0.0), "discretisation_rtol"),
        (dict(discretisation_rtol=float("nan")), "discretisation_rtol"),
        (dict(max_refinements=-1), "max_refinements"),
    ],
)
def test_invalid_solver_options_raise_naming_the_field(kwargs, field) -> None:
    """SolverOptions rejects non-positive counts, step limits and tolerances, and step
    fractions outside (0, 1], naming the field."""
    with pytest.raises(ValueError, match=re.escape(f"`{field}`")):
        nash_jax.SolverOptions(**kwargs)


def test_search_steps_are_capped_by_the_returned_discretisation() -> None:
    assert nash_jax.SolverOptions().search_steps == 6
    assert nash_jax.SolverOptions(steps_per_segment=4).search_steps == 4
    assert nash_jax.SolverOptions(search_steps_per_segment=None).search_steps == 10


@pytest.fixture(scope="module")
def fine_search(game):
    """The main batch with the Newton search on the returned discretisation itself."""
    options = nash_jax.SolverOptions(search_steps_per_segment=None)
    return _numpy(nash_jax.solve(game, STATES, T0, options=options, batch_size=BATCH))


def test_coarse_search_refined_finds_the_equilibria_of_the_fine_search(eq, fine_search) -> None:
    """The default search on fewer RK4 steps, refined by plain Newton steps, returns
    solutions of the same discretisation as a search on it, and on these states the same
    lowest-sum equilibria: every state converged, residuals below tol, values equal to
    roundoff (not to the coarse system's discretisation error, ~1e-4 relative)."""
    assert OPTIONS.search_steps < OPTIONS.steps_per_segment
    assert eq.converged.all() and fine_search.converged.all()
    assert np.all(eq.residual < TOL)
    # state 6 is symmetric: its two mirrored equilibria have equal sums, the first start
    # that reached either wins, and the two grids' basins differ; where the winners
    # differ, the fine search's is the mirror image of the coarse one's
    values, states = fine_search.values.copy(), fine_search.states.copy()
    if not np.allclose(eq.values[6], values[6], rtol=1e-9):
        values[6], states[6] = values[6, ::-1], states[6][:, [2, 3, 0, 1]]
    np.testing.assert_allclose(eq.values, values, rtol=1e-9)
    np.testing.assert_allclose(eq.states, states, rtol=1e-8, atol=1e-8)
    # a guess converged in both searches reached the same equilibrium here (the grids'
    # basins can differ: a guess may converge on one grid and not on the other)
    both = eq.guess_converged & fine_search.guess_converged
    assert both.sum() >= 10
    np.testing.assert_allclose(eq.guess_values[both], fine_search.guess_values[both], rtol=1e-9)
    # and every converged guess was refined to roundoff, not merely below tol
    assert np.all(eq.guess_residual[eq.guess_converged] < 1e-9)


def test_new_parameters_and_states_reuse_the_compiled_programs() -> None:
    """Game parameters are traced, not static: solving a game with other parameter values
    (and other states of the same count) compiles nothing new (trace counts of every
    compiled piece of `solve` are unchanged)."""
    import equinox as eqx
    from nash_jax._solver import _solve

    pieces = [_solve._initial_unknowns, _solve._newton_round, _solve._evaluate, _solve._dense]
    x0 = np.array([[17.0, 21.0, 18.0, 20.0], [16.0, 24.0, 19.0, 19.0]])
    nash_jax.solve(nash_jax.intersection(), x0)
    before = [eqx.debug.get_num_traces(p) for p in pieces]
    eq = nash_jax.solve(nash_jax.intersection(b=2e4, theta=[1.0, 5.0], vbar=20.0), x0 + 0.5)
    assert [eqx.debug.get_num_traces(p) for p in pieces] == before
    assert eq.converged.all()
    # nor do search options that only the host reads (budgets, tiers, neighbours)
    host = nash_jax.SolverOptions(max_iterations=60, neighbours=2, branch_neighbours=0,
                                  min_converged=2, discretisation_rtol=None)  # fmt: skip
    eq = nash_jax.solve(nash_jax.intersection(), x0 - 0.5, options=host)
    assert [eqx.debug.get_num_traces(p) for p in pieces] == before
    assert eq.converged.all()
    # nor, but for the dense pass, other grids: the guesses, the Newton rounds and the
    # evaluation take the step counts as arguments
    grid = nash_jax.SolverOptions(steps_per_segment=12, search_steps_per_segment=4,
                                  discretisation_rtol=None)  # fmt: skip
    eq = nash_jax.solve(nash_jax.intersection(), x0, options=grid)
    assert [eqx.debug.get_num_traces(p) for p in pieces[:3]] == before[:3]
    assert eqx.debug.get_num_traces(_solve._dense) == before[3] + 1
    assert eq.converged.all() and (eq.ts.shape[1] - 1) == 30 * 12


def test_program_options_keep_exactly_what_the_programs_read() -> None:
    """`SolverOptions.program_options` resets every host-only field (`HOST_ONLY`) to its
    default and keeps every other one: options differing only in host fields map to one
    key, a numerical field (tolerance, grid, step control) to another."""
    from nash_jax._solver import _solve
    from nash_jax._solver._solve import HOST_ONLY

    default = nash_jax.SolverOptions()
    changed = {"max_iterations": 7, "stall_iterations": 5, "stall_factor": 3.0, "min_converged": 2,
               "neighbours": 1, "neighbour_passes": 1, "improvement_neighbours": 3,
               "continuation": False, "branch_neighbours": 0, "discretisation_rtol": None,
               "max_refinements": 1, "warm_start_iterations": None, "cold_fraction": 0.5}  # fmt: skip
    assert set(changed) == set(HOST_ONLY)
    host = nash_jax.SolverOptions(**changed)
    assert host.program_options() == default.program_options() == default
    for field, value in (("tol", 1e-8), ("num_segments", 20), ("steps_per_segment", 12),
                         ("search_steps_per_segment", None), ("refine_iterations", 2),
                         ("round_iterations", 4), ("max_step", 10.0), ("backtracking", (1.0,))):  # fmt: skip
        other = nash_jax.SolverOptions(**{field: value})
        assert other.program_options() == other != default, field
        # the programs that take the grids' step counts as arguments are keyed without them
        stepless = other.program_options(traced_steps=True)
        assert (stepless == default) == (field in _solve.TRACED_STEPS), field
