"""The linear-quadratic game against its exact open-loop Nash equilibrium: the closed form
satisfies the autodiff-derived Pontryagin conditions, `nash_jax.solve` reproduces it up to
exactly its RK4 grid's error, and the generic `solve_bvp` oracle agrees."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nash_jax
from nash_jax._game import check_game
from nash_jax._reference._generic import solve_bvp_game
from nash_jax.games._linear_quadratic import (
    DEFAULT_CONTROL_BOUND,
    LinearQuadraticGame,
    linear_quadratic,
    lq_control_peak,
    lq_open_loop_nash,
    lq_rk4_open_loop_nash,
)


def _box_states(game, count, seed):
    lo, hi = (np.asarray(a) for a in game.initial_state_box())
    return lo + (hi - lo) * np.random.default_rng(seed).random((count, lo.size))


@pytest.fixture(scope="module")
def game() -> LinearQuadraticGame:
    return linear_quadratic()


def test_default_game_shapes_and_fields(game) -> None:
    """Two planar point masses: 8 states, 2 controls each, float64; the class rebuilds from
    its dataclass fields (as saved games are rebuilt)."""
    check_game(game, "test")
    assert (game.state_dim, game.control_dim) == (8, 4)
    assert game.player_controls == ((0, 1), (2, 3))
    assert game.player_states == ((0, 1, 2, 3), (4, 5, 6, 7))
    assert game.A.dtype == jnp.float64
    fields = {f.name: getattr(game, f.name) for f in dataclasses.fields(game)}
    rebuilt = LinearQuadraticGame(**fields)
    x, u = jnp.arange(8.0), jnp.arange(4.0)
    np.testing.assert_array_equal(rebuilt.running_loss(x, u), game.running_loss(x, u))
    # player i's running loss depends only on its own controls
    d = jax.jacfwd(game.running_loss, argnums=1)(x, u)
    assert np.all(np.asarray(d)[0, 2:] == 0) and np.all(np.asarray(d)[1, :2] == 0)


def test_control_bounds_never_active_on_the_box(game) -> None:
    """The unconstrained equilibrium's largest acceleration over the whole initial-state
    box (exact in `x0`, sampled in time) stays well inside the bounds, at several `t0`: so
    the clipped control law is the closed form there."""
    for t0 in (0.0, 1.0, 2.0, 2.5):
        assert np.max(lq_control_peak(game, t0=t0)) < 0.5 * DEFAULT_CONTROL_BOUND


@pytest.mark.parametrize("n_players", [2, 3])
def test_closed_form_satisfies_pontryagin(n_players) -> None:
    """Along the closed form, the autodiff-derived BVP vector field equals its derivative
    `M z`, the control law its controls, and the terminal co-states hold; its values equal
    a fine Gauss-Legendre quadrature of the game's own running loss (1e-12 relative)."""
    game = linear_quadratic(n_players)
    x0 = _box_states(game, 1, 1)[0]
    t0 = 0.4
    eq = lq_open_loop_nash(game, x0, t0)
    ts = np.linspace(t0, float(game.horizon), 7)
    xs, lams, us = eq.trajectory(ts)
    dz = eq.z(ts) @ eq.M.T
    n, P = game.state_dim, n_players
    field = jax.jit(jax.vmap(lambda x, lam: nash_jax.pmp_vector_field(game, x, lam)))
    dx, dlam = field(jnp.asarray(xs), jnp.asarray(lams))
    scale = np.max(np.abs(dz))
    np.testing.assert_allclose(dx, dz[:, :n], rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(dlam, dz[:, n:-1].reshape(-1, P, n), rtol=0, atol=1e-12 * scale)
    law = jax.jit(jax.vmap(lambda x, lam: nash_jax.equilibrium_controls(game, x, lam)))
    np.testing.assert_allclose(law(jnp.asarray(xs), jnp.asarray(lams)), us, rtol=0, atol=1e-12)
    np.testing.assert_allclose(xs[0], x0, rtol=0, atol=1e-13)
    terminal = jax.jit(nash_jax.terminal_costates)(game, jnp.asarray(eq.x_T))
    np.testing.assert_allclose(lams[-1], terminal, rtol=0, atol=1e-11)
    # the values by quadrature: 8-point Gauss-Legendre on 60 pieces (the integrand is
    # entire; far below 1e-12)
    nodes, weights = np.polynomial.legendre.leggauss(8)
    edges = np.linspace(t0, float(game.horizon), 61)
    half, mid = np.diff(edges) / 2, (edges[1:] + edges[:-1]) / 2
    tq = (mid[:, None] + half[:, None] * nodes).ravel()
    wq = (half[:, None] * weights).ravel()
    xq, _, uq = eq.trajectory(tq)
    running = np.asarray(jax.jit(jax.vmap(game.running_loss))(jnp.asarray(xq), jnp.asarray(uq)))
    quadrature = wq @ running + np.asarray(game.terminal_loss(jnp.asarray(eq.x_T)))
    np.testing.assert_allclose(eq.values, quadrature, rtol=1e-12)


def test_rk4_oracle_error_is_fourth_order(game) -> None:
    """The exact solution of the RK4-discretised BVP differs from the closed form by RK4's
    global error: halving the step divides it by 16 (within 2%), and at the solver's
    default grid (300 steps on [0, 3]) it is about 1e-10 relative."""
    x0 = _box_states(game, 1, 2)[0]
    exact = lq_open_loop_nash(game, x0).values
    errors = [lq_rk4_open_loop_nash(game, x0, steps=k).values - exact for k in (150, 300)]
    np.testing.assert_allclose(errors[0] / errors[1], 16.0, rtol=0.02)
    assert 1e-11 < np.max(np.abs(errors[1] / exact)) < 3e-10


def _check_solve_against_oracles(game, eq, x0, steps):
    """The solver's values equal the exact solution of its own RK4 discretisation to
    roundoff (1e-12 relative), so their distance to the closed form is the grid's error
    and nothing else."""
    assert eq.converged.all() and np.all(eq.residual < 1e-10)
    values = np.asarray(eq.values)
    exact = np.stack([lq_open_loop_nash(game, x).values for x in x0])
    discrete = np.stack([lq_rk4_open_loop_nash(game, x, steps=steps).values for x in x0])
    np.testing.assert_allclose(values, discrete, rtol=1e-12)
    grid_error = np.abs(discrete - exact) / np.abs(exact)
    error = np.abs(values - exact) / np.abs(exact)
    assert np.all(error <= grid_error + 1e-12)
    return error


def test_solve_matches_closed_form_two_players(game) -> None:
    """`solve` with default options converges on box states from every default guess to
    one equilibrium, with values about 1e-10 relative from the closed form: RK4's error on
    the default grid (300 steps), which halving the step would cut 16-fold."""
    x0 = _box_states(game, 4, 0)
    options = nash_jax.SolverOptions()
    eq = nash_jax.solve(game, x0, options=options, batch_size=4)  # tests/test_catalogue.py's programs
    steps = options.num_segments * options.steps_per_segment
    error = _check_solve_against_oracles(game, eq, x0, steps)
    assert np.max(error) < 2e-10
    assert np.all(np.asarray(eq.distinct) == 1)
    G = sum(t.shape[0] for t in game.guess_controls())
    assert np.all(np.asarray(eq.guess_converged)[:, :G])
    # the solver's own estimate of its grid's error has the right size
    ratio = np.asarray(eq.discretisation_error) / np.max(error, axis=1)
    assert np.all((ratio > 0.5) & (ratio < 3.0))


def test_solve_matches_closed_form_three_players() -> None:
    """The same for three players (each tracking the next one round the cycle)."""
    game = linear_quadratic(3)
    x0 = _box_states(game, 2, 3)
    options = nash_jax.SolverOptions()
    eq = nash_jax.solve(game, x0, options=options)
    assert eq.values.shape == (2, 3) and eq.controls.shape[-1] == 6
    error = _check_solve_against_oracles(
        game, eq, x0, options.num_segments * options.steps_per_segment
    )
    assert np.max(error) < 2e-10


def test_solve_bvp_oracle_matches_closed_form(game) -> None:
    """scipy's `solve_bvp` on the autodiff-derived BVP converges from every guess to the
    closed form: values within 1e-8 relative and initial co-states within 1e-7 at
    `tol = 1e-6` (its 4th-order collocation's error is far below its residual's)."""
    guesses = np.stack([np.zeros(4), np.full(4, 5.0)])
    for x0 in _box_states(game, 2, 4):
        res = solve_bvp_game(game, x0, guesses=guesses, tol=1e-6)
        assert res.converged and all(g.converged for g in res.guesses)
        exact = lq_open_loop_nash(game, x0)
        np.testing.assert_allclose(res.values, exact.values, rtol=1e-8)
        lam0 = res.trajectory(np.array([0.0]))[game.state_dim :, 0].reshape(exact.costates0.shape)
        np.testing.assert_allclose(lam0, exact.costates0, rtol=0, atol=1e-7)


def _psd_violations():
    n = 8
    asym = np.zeros((2, n, n))
    asym[0, 0, 1] = 1.0
    indefinite = np.zeros((2, n, n))
    indefinite[1] = np.eye(n)
    indefinite[1, 3, 3] = -0.5
    return asym, indefinite


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_players=0), "n_players"),
        (dict(n_players=2.0), "n_players"),
        (dict(colour=1.0), "unknown"),
        (dict(Q=_psd_violations()[0]), r"Q\[0\]` must be symmetric"),
        (dict(QT=_psd_violations()[1]), r"QT\[1\]` must be positive semi-definite"),
        (dict(Q=np.zeros((2, 8, 7))), "`Q` must have shape"),
        (dict(R=0.0), "`R` must be > 0"),
        (dict(R=np.ones(3)), "`R` must be a scalar or have shape"),
        (dict(control_weight=-1.0), "`control_weight` must be > 0"),
        (dict(track_weight=-0.1), "`track_weight` must be >= 0"),
        (dict(T=0.0), "`T` must be > 0"),
        (dict(u_min=1.0, u_max=1.0), "`u_min` must be < `u_max`"),
        (dict(A=np.eye(8)[:, :7]), "`A` must be a square"),
        (dict(A=np.eye(6)), "player_states"),
        (dict(B=np.ones((8, 3))), "control_sizes"),
        (dict(B=np.ones((8, 3)), control_sizes=(1, 1)), "`B` must have shape"),
        (dict(control_sizes=(2, 0)), "control_sizes"),
        (dict(r=np.full((2, 8), np.nan)), "`r` must be finite"),
        (dict(R=np.ones(4), control_weight=2.0), "not both"),
        (dict(box_lower=np.ones(8), box_upper=np.ones(8)), "box_lower"),
    ],
)
def test_invalid_parameters_raise(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        linear_quadratic(**kwargs)
