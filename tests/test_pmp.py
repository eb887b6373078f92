"""The autodiff-derived Pontryagin conditions (`nash_jax._pmp`) of the intersection game,
against SPEC.md's hand rules and the numpy/scipy oracle `nash_jax._reference._intersection`."""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nash_jax
from nash_jax._reference import _intersection as sr

THETA = (5.0, 1.0)  # asymmetric, so a swapped player index would show

# Jitted once (the game is a pytree argument): eager op-by-op dispatch of the autodiff
# helpers costs seconds per call on this machine.
_controls = jax.jit(nash_jax.equilibrium_controls)
_hamiltonians = jax.jit(nash_jax.hamiltonians)
_costate_dynamics = jax.jit(nash_jax.costate_dynamics)
_terminal_costates = jax.jit(nash_jax.terminal_costates)


@pytest.fixture(scope="module")
def game() -> nash_jax.IntersectionGame:
    return nash_jax.intersection(theta=list(THETA))


@pytest.fixture(scope="module")
def params() -> sr.IntersectionParams:
    return sr.IntersectionParams(theta=THETA)


def _random_bvp_states(key: jax.Array, m: int) -> np.ndarray:
    """`m` BVP states y = (x, lambda_1, lambda_2) (12,): positions in and around the
    collision box, co-states O(10-100) with lambda_i[v_i] on both sides of both bounds."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    y = np.array(jax.random.normal(k1, (m, 12))) * 30.0
    y[:, [0, 2]] = np.array(jax.random.uniform(k2, (m, 2), minval=30.0, maxval=42.0))
    y[:, [1, 3]] = np.array(jax.random.uniform(k3, (m, 2), minval=15.0, maxval=25.0))
    y[:, [5, 11]] = np.array(jax.random.uniform(k4, (m, 2), minval=-16.0, maxval=26.0))
    return y


def _split(y):
    """(12,) -> x (4,), costates (2, 4) with row i = lambda_i (the layout of `nash_jax._reference._intersection`)."""
    y = jnp.asarray(y)
    return y[:4], y[4:].reshape(2, 4)


def _phi_np(x, p: sr.IntersectionParams):
    """SPEC.md's penalty by hand (numpy), independent of both implementations."""

    def s(d, th):
        return 1 / (1 + np.exp(-p.gamma * (d - p.R / 2 + th * p.W / 2))) / (
            1 + np.exp(p.gamma * (d - (p.R + p.W) / 2 - p.L))
        )

    d1, d2 = x[0], x[2]
    return np.array([p.b * s(d1, p.theta[0]) * s(d2, 1.0), p.b * s(d2, p.theta[1]) * s(d1, 1.0)])


# ---------------------------------------------------------------------------------------
# Control law
# ---------------------------------------------------------------------------------------


def test_control_law_is_clipped_half_own_velocity_costate(game, key) -> None:
    """u_i = clip(lambda_i[v_i] / 2, -5, 10), inside the box and beyond both bounds, and it
    ignores every other co-state entry and the state."""
    lam_v = np.array([-40.0, -10.5, -10.0, -9.99, -3.0, 0.0, 7.0, 19.9, 20.0, 20.1, 55.0])
    noise = np.array(jax.random.normal(key, (lam_v.size, 2, 4))) * 50.0
    X = np.array(jax.random.uniform(key, (lam_v.size, 4), minval=0.0, maxval=60.0))
    lam = noise.copy()
    lam[:, 0, 1] = lam_v  # lambda_1[v_1]
    lam[:, 1, 3] = -lam_v / 3.0  # lambda_2[v_2]
    u = jax.vmap(_controls, in_axes=(None, 0, 0))(game, jnp.asarray(X), jnp.asarray(lam))
    want = np.clip(np.stack([lam_v, -lam_v / 3.0], axis=1) / 2.0, -5.0, 10.0)
    # the law is one Newton step from the box centre: exact up to eps * box width
    np.testing.assert_allclose(u, want, rtol=0, atol=1e-14)


def test_control_law_respects_custom_per_player_bounds() -> None:
    """With per-player bounds the law clips to each player's own box."""
    g = nash_jax.intersection(u_min=[-1.0, -3.0], u_max=[2.0, 4.0])
    x = jnp.array([17.0, 20.0, 18.0, 21.0])
    for lv1, lv2 in [(0.0, 0.0), (10.0, 10.0), (-10.0, -10.0), (3.0, -5.0), (4.2, 7.8)]:
        lam = jnp.zeros((2, 4)).at[0, 1].set(lv1).at[1, 3].set(lv2)
        u = _controls(g, x, lam)
        want = [np.clip(lv1 / 2, -1.0, 2.0), np.clip(lv2 / 2, -3.0, 4.0)]
        np.testing.assert_allclose(u, want, rtol=1e-14, atol=1e-14)


def test_control_law_maximises_each_hamiltonian(game, key) -> None:
    """u_i* maximises H_i(x, lambda, (u_i, u_-i*)) over a fine grid of the box."""
    y = _random_bvp_states(key, 8)
    grid = jnp.linspace(-5.0, 10.0, 1501)

    @jax.jit
    def check(row):
        x, lam = _split(row)
        u = nash_jax.equilibrium_controls(game, x, lam)
        H_star = nash_jax.hamiltonians(game, x, lam, u)
        H_grid = jnp.stack(
            [
                jax.vmap(lambda ui: nash_jax.hamiltonians(game, x, lam, u.at[i].set(ui))[i])(grid).max()
                for i in range(2)
            ]
        )
        return H_star, H_grid

    H_star, H_grid = jax.vmap(check)(jnp.asarray(y))
    assert np.all(np.asarray(H_star) >= np.asarray(H_grid) - 1e-9)


def test_hamiltonians_by_hand(game, params, key) -> None:
    """H_i = lambda_i . f(x, u) - u_i^2 - phi_i(x) (SPEC's sign), at arbitrary u."""
    y = _random_bvp_states(key, 10)
    u_all = np.array(jax.random.uniform(key, (10, 2), minval=-8.0, maxval=12.0))
    for row, u in zip(y, u_all):
        x, lam = _split(row)
        f = np.array([row[1], u[0], row[3], u[1]])
        phi = _phi_np(row[:4], params)
        want = np.array([row[4:8] @ f - u[0] ** 2 - phi[0], row[8:12] @ f - u[1] ** 2 - phi[1]])
        np.testing.assert_allclose(_hamiltonians(game, x, lam, jnp.asarray(u)), want, rtol=1e-12, atol=1e-9)


# ---------------------------------------------------------------------------------------
# Co-state dynamics and terminal co-states
# ---------------------------------------------------------------------------------------


def test_costate_dynamics_follow_spec_hand_rule(game, params, key) -> None:
    """lambda_i[d_j]' = d phi_i / d d_j and lambda_i[v_j]' = -lambda_i[d_j] for j = i and
    j = -i, at random points around the box and arbitrary u (finite differences of SPEC's
    penalty by hand, and the oracle's analytic `fun`)."""
    y = _random_bvp_states(key, 40)
    u_all = np.array(jax.random.uniform(jax.random.fold_in(key, 1), (40, 2), minval=-5.0, maxval=10.0))
    F = sr.fun(np.zeros(len(y)), y.T, params).T  # (m, 12)
    eps = 1e-5
    DLAM = jax.vmap(_costate_dynamics, in_axes=(None, 0, 0, 0))(
        game, jnp.asarray(y[:, :4]), jnp.asarray(y[:, 4:].reshape(-1, 2, 4)), jnp.asarray(u_all)
    )
    for row, dlam, Fk in zip(y, np.asarray(DLAM), F):
        for i in range(2):
            for j in range(2):
                e = np.zeros(4)
                e[2 * j] = eps
                fd = (_phi_np(row[:4] + e, params)[i] - _phi_np(row[:4] - e, params)[i]) / (2 * eps)
                # central differences: truncation eps^2/6 |phi'''| <= ~3e-6 (|s'''| <=
                # gamma^3 / 8), rounding ~ 1e-16 b / eps = 1e-7
                np.testing.assert_allclose(dlam[i, 2 * j], fd, rtol=1e-6, atol=1e-5)
                np.testing.assert_allclose(dlam[i, 2 * j + 1], -row[4 + 4 * i + 2 * j], rtol=0, atol=1e-12)
        # and against the oracle's analytic right-hand side (same layout: lambda_1 then lambda_2)
        np.testing.assert_allclose(dlam.reshape(-1), Fk[4:], rtol=1e-10, atol=1e-9)


def test_costate_dynamics_do_not_depend_on_controls(game, key) -> None:
    """lambda' = -grad_x H is independent of u for this game (f is linear, l separable)."""
    y = _random_bvp_states(key, 5)
    for row in y:
        x, lam = _split(row)
        a = _costate_dynamics(game, x, lam, jnp.array([-5.0, 10.0]))
        b = _costate_dynamics(game, x, lam, jnp.array([3.0, -1.0]))
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(("alpha", "vbar"), [(1e-6, 18.0), (0.5, 20.0)])
def test_terminal_costates(alpha, vbar, key) -> None:
    """lambda_i(T) = (alpha, -2 (v_i - vbar)) on player i's entries and 0 on the other's."""
    g = nash_jax.intersection(alpha=alpha, vbar=vbar)
    X = np.array(jax.random.uniform(key, (6, 4), minval=10.0, maxval=70.0))
    for x in X:
        lam = np.asarray(_terminal_costates(g, jnp.asarray(x)))
        want = np.array(
            [[alpha, -2 * (x[1] - vbar), 0.0, 0.0], [0.0, 0.0, alpha, -2 * (x[3] - vbar)]]
        )
        np.testing.assert_allclose(lam, want, rtol=1e-14, atol=1e-15)


# ---------------------------------------------------------------------------------------
# The whole vector field
# ---------------------------------------------------------------------------------------


def test_pmp_vector_field_matches_scipy_reference(game, params, key) -> None:
    """pmp_vector_field(x, lambda) == _scipy_reference.fun on random 12-vectors laid out as
    (x, lambda_1, lambda_2) in both, controls on both sides of the bounds included."""
    y = _random_bvp_states(key, 64)
    field = jax.jit(
        jax.vmap(lambda z: jnp.concatenate([a.reshape(-1) for a in nash_jax.pmp_vector_field(game, *_split(z))]))
    )
    got = np.asarray(field(jnp.asarray(y)))
    want = sr.fun(np.zeros(len(y)), y.T, params).T
    # the penalty gradient is O(b gamma) = 5e4: compare relative to 1 + |F|
    np.testing.assert_array_less(np.abs(got - want) / (1.0 + np.abs(want)), 1e-12)
    # the state part is exactly (v1, u1, v2, u2) with the clipped controls
    np.testing.assert_array_equal(got[:, [0, 2]], y[:, [1, 3]])
    # (the law is one Newton step from the box centre: exact up to eps * box width)
    np.testing.assert_allclose(got[:, [1, 3]], np.clip(y[:, [5, 11]] / 2, -5, 10), rtol=0, atol=1e-14)


def test_pmp_vector_field_matches_reference_with_default_game(key) -> None:
    """The same agreement for the SPEC default game (theta = 5 for both players)."""
    g = nash_jax.intersection()
    y = _random_bvp_states(jax.random.fold_in(key, 7), 16)
    field = jax.jit(nash_jax.pmp_vector_field)
    got = np.stack([np.concatenate([a.reshape(-1) for a in field(g, *_split(z))]) for z in y])
    want = sr.fun(np.zeros(len(y)), y.T).T
    np.testing.assert_array_less(np.abs(got - want) / (1.0 + np.abs(want)), 1e-12)


def test_pmp_helpers_jit_and_vmap_over_a_batch(game, params, key) -> None:
    """jit(vmap(...)) of every PMP helper over a batch equals the hand rules / oracle row by
    row, and the first rows equal the unbatched calls."""
    m = 12
    y = _random_bvp_states(key, m)
    X = jnp.asarray(y[:, :4])
    L = jnp.asarray(y[:, 4:].reshape(-1, 2, 4))
    U = jnp.asarray(np.array(jax.random.uniform(key, (m, 2), minval=-5.0, maxval=10.0)))
    ctrl = jax.jit(jax.vmap(nash_jax.equilibrium_controls, in_axes=(None, 0, 0)))(game, X, L)
    ham = jax.jit(jax.vmap(nash_jax.hamiltonians, in_axes=(None, 0, 0, 0)))(game, X, L, U)
    cdyn = jax.jit(jax.vmap(nash_jax.costate_dynamics, in_axes=(None, 0, 0, 0)))(game, X, L, U)
    term = jax.jit(jax.vmap(nash_jax.terminal_costates, in_axes=(None, 0)))(game, X)
    dx, dl = jax.jit(jax.vmap(nash_jax.pmp_vector_field, in_axes=(None, 0, 0)))(game, X, L)
    assert ctrl.shape == (m, 2) and ham.shape == (m, 2) and term.shape == (m, 2, 4)
    assert cdyn.shape == (m, 2, 4) and dx.shape == (m, 4) and dl.shape == (m, 2, 4)

    np.testing.assert_allclose(ctrl, np.clip(y[:, [5, 11]] / 2, -5, 10), rtol=0, atol=1e-14)
    F = sr.fun(np.zeros(m), y.T, params).T
    np.testing.assert_allclose(dx, F[:, :4], rtol=0, atol=1e-14)
    np.testing.assert_allclose(dl.reshape(m, 8), F[:, 4:], rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(cdyn.reshape(m, 8), F[:, 4:], rtol=1e-10, atol=1e-9)
    phi = sr.collision_penalty(y.T, params).T
    u = np.asarray(U)
    f = np.stack([y[:, 1], u[:, 0], y[:, 3], u[:, 1]], axis=1)
    want_h = np.stack([np.sum(y[:, 4:8] * f, 1), np.sum(y[:, 8:12] * f, 1)], axis=1) - u**2 - phi
    np.testing.assert_allclose(ham, want_h, rtol=1e-12, atol=1e-9)
    want_t = np.zeros((m, 2, 4))
    want_t[:, 0, 0] = want_t[:, 1, 2] = params.alpha
    want_t[:, 0, 1] = -2 * (y[:, 1] - params.vbar)
    want_t[:, 1, 3] = -2 * (y[:, 3] - params.vbar)
    np.testing.assert_allclose(term, want_t, rtol=1e-14, atol=1e-15)
    # batching does not mix rows: row 0 and row m-1 equal the unbatched calls
    for k in (0, m - 1):
        np.testing.assert_allclose(ctrl[k], _controls(game, X[k], L[k]), rtol=1e-15)
        np.testing.assert_allclose(cdyn[k], _costate_dynamics(game, X[k], L[k], U[k]), rtol=1e-13, atol=1e-12)


def test_pmp_vector_field_is_differentiable(game, params) -> None:
    """jacfwd of the vector field equals the oracle's analytic Jacobian `fun_jac` (strictly
    inside the control bounds, where the clip is differentiable)."""
    y = np.array([36.0, 20.0, 35.5, 19.0, 3.0, 4.0, -2.0, 1.0, 0.5, -1.0, 6.0, 7.0])

    def F(z):
        return jnp.concatenate([a.reshape(-1) for a in nash_jax.pmp_vector_field(game, *_split(z))])

    J = np.asarray(jax.jit(jax.jacfwd(F))(jnp.asarray(y)))
    J_ref = sr.fun_jac(np.zeros(1), y[:, None], params)[:, :, 0]
    np.testing.assert_allclose(J, J_ref, rtol=1e-10, atol=1e-8)


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("active", [None, "detected"])
def test_segment_jacobian_by_variational_equation_is_the_flows_jacobian(
    game, key, active, sparse
) -> None:
    """`segment_flow_and_jacobian` (RK4 on the variational equation, what Newton uses)
    returns the end point of `segment_flow` and its forward-mode Jacobian, for segments that
    start in, and pass through, the collision zone (where the penalty's Hessian moves the
    co-states) and with the controls on and off their bounds; also with the field's
    Jacobian taken from its sparsity pattern (compressed tangents, what `solve` uses)."""
    from nash_jax._solver._integrate import segment_flow, segment_flow_and_jacobian

    act = nash_jax.active_components(game) if active == "detected" else None
    pattern = nash_jax.jacobian_sparsity(game, act) if sparse else None
    z = np.asarray(_random_bvp_states(key, 6))
    z[:3, [0, 2]] = np.array([[30.0, 31.0], [34.0, 36.5], [36.0, 37.0]])  # into the box
    if act is not None:
        z = z[:, np.asarray(act)]
    duration = 0.3

    @jax.jit
    @jax.vmap
    def both(w):
        end, jac = segment_flow_and_jacobian(game, w, duration, 10, act, pattern)
        ref_jac = jax.jacfwd(lambda v: segment_flow(game, v, duration, 10, act))(w)
        return end, jac, segment_flow(game, w, duration, 10, act), ref_jac

    end, jac, ref_end, ref_jac = map(np.asarray, both(jnp.asarray(z)))
    np.testing.assert_array_equal(end, ref_end)
    scale = np.max(np.abs(ref_jac), axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(jac / scale, ref_jac / scale, rtol=0, atol=1e-13)
    assert np.max(np.abs(ref_jac - np.eye(z.shape[1]))) > 1e-2  # a non-trivial Jacobian


def test_traced_step_counts_give_the_static_counts_flows(game, key) -> None:
    """A traced RK4 step count (one compiled program for every grid, as `solve`'s Newton
    rounds and evaluation use) gives the same flows and Jacobians, bit for bit, as the
    count compiled in; saving every step needs a static count."""
    from nash_jax._solver._integrate import integrate_fixed, segment_flow, segment_flow_and_jacobian

    act = nash_jax.active_components(game)
    pattern = nash_jax.jacobian_sparsity(game, act)
    z = np.asarray(_random_bvp_states(key, 4))[:, np.asarray(act)]
    z[:2, [0, 2]] = np.array([[30.0, 31.0], [34.0, 36.5]])  # into the box

    @jax.jit
    def traced(w, steps):
        return jax.vmap(lambda v: (segment_flow(game, v, 0.3, steps, act),
                                   segment_flow_and_jacobian(game, v, 0.3, steps, act, pattern)))(w)

    for steps in (6, 10):
        static = jax.jit(jax.vmap(lambda v: (segment_flow(game, v, 0.3, steps, act),
                                             segment_flow_and_jacobian(game, v, 0.3, steps, act, pattern))))
        for a, b in zip(jax.tree.leaves(static(jnp.asarray(z))),
                        jax.tree.leaves(traced(jnp.asarray(z), jnp.asarray(steps, jnp.int32)))):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="save_steps"):
        jax.jit(lambda s: integrate_fixed(
            diffrax.ODETerm(lambda t, y, a: -y), nash_jax.RK4(), jnp.ones(2), 0.0, 1.0, s,
            save_steps=True,
        ))(jnp.asarray(4))


def test_jacobian_sparsity_is_spec_hand_rules_and_colours_apart(game) -> None:
    """On the active components `(d1, v1, d2, v2, lambda_1[d1], lambda_1[v1],
    lambda_2[d2], lambda_2[v2])`: `d_i' = v_i`, `v_i' = u_i(lambda_i[v_i])`,
    `lambda_i[d_i]' = dphi_i/dd_i (d1, d2)`, `lambda_i[v_i]' = -lambda_i[d_i]` (SPEC.md);
    the column colouring puts no two columns of one row in one colour, here 2 colours
    (tangents) instead of 8."""
    from nash_jax._solver._integrate import _column_colouring

    act = nash_jax.active_components(game)
    pattern = nash_jax.jacobian_sparsity(game, act)
    assert pattern == ((1,), (5,), (3,), (7,), (0, 2), (4,), (0, 2), (6,))
    colour = _column_colouring(pattern)
    for row in pattern:
        assert len({int(colour[c]) for c in row}) == len(row)
    assert colour.max() + 1 == 2
    # on the full system: 12 rows, each player's co-state on the other's state included
    full = nash_jax.jacobian_sparsity(game)
    assert len(full) == 12 and full[8] == (0, 2)  # lambda_2[d1]' = dphi_2/dd1
