"""Checks of the scipy reference solver itself (numpy/scipy only, fast)."""

from __future__ import annotations

import numpy as np
import pytest

from nash_jax._reference._intersection import (
    IntersectionParams,
    bc_jac,
    bc_residual,
    collision_penalty,
    fun,
    fun_jac,
    lq_closed_form,
    solve_state,
)

# With R = 1000 the collision box sits near d = 500 m, far beyond anything reachable in 3 s
# from d <= 20 m, so phi_i ~ exp(-2000) = 0 and each player solves its own LQ problem.
FAR = IntersectionParams(R=1000.0)


@pytest.mark.parametrize("t0", [0.0, 1.0])
@pytest.mark.parametrize("x0", [(17.5, 20.0, 17.5, 20.0), (15.0, 25.0, 20.0, 18.0)])
def test_far_apart_matches_lq_closed_form(x0: tuple[float, ...], t0: float) -> None:
    res = solve_state(x0, t0=t0, params=FAR, guesses=[(0.0, 0.0), (5.0, -5.0)])
    assert all(g.converged for g in res.guesses)
    expected = lq_closed_form(np.array(x0), t0, FAR)
    for g in res.guesses:
        np.testing.assert_allclose(g.values, expected, rtol=1e-5)
    # independent of lq_closed_form: lambda_v is affine with slope -alpha, lambda_d = alpha
    t = np.linspace(t0, FAR.T, 7)
    lam = res.costates(t)
    np.testing.assert_allclose(lam[0, 0], FAR.alpha, atol=1e-9)
    np.testing.assert_allclose(lam[1, 2], FAR.alpha, atol=1e-9)
    x_T = res.states(np.array([FAR.T]))[:, 0]
    for i, v_idx in enumerate((1, 3)):
        lam_v = lam[i, v_idx]
        lam_v_T = -2.0 * (x_T[v_idx] - FAR.vbar)
        np.testing.assert_allclose(lam_v, lam_v_T + FAR.alpha * (FAR.T - t), atol=1e-6)


def test_lq_closed_form_by_hand() -> None:
    # one player, t0 = 0, tau = 3, alpha = 0: v_T = (v0 + 3 vbar) / 4, u = vbar - v_T constant
    p = IntersectionParams(R=1000.0, alpha=0.0)
    v0 = 22.0
    v_T = (v0 + 3 * p.vbar) / 4
    u = -(v_T - p.vbar)
    expected = u**2 * 3 + (v_T - p.vbar) ** 2
    np.testing.assert_allclose(lq_closed_form(np.array([0.0, v0, 0.0, v0]), 0.0, p), [expected] * 2)


def test_fun_jac_matches_finite_differences() -> None:
    p = IntersectionParams(theta=(5.0, 1.0))
    rng = np.random.default_rng(0)
    m = 40
    y = rng.normal(size=(12, m)) * 3.0
    y[0] = rng.uniform(30.0, 42.0, m)  # inside / around the collision box
    y[2] = rng.uniform(30.0, 42.0, m)
    y[5] = rng.uniform(-14.0, 24.0, m)  # controls on both sides of the bounds
    y[11] = rng.uniform(-14.0, 24.0, m)
    t = np.zeros(m)
    J = fun_jac(t, y, p)
    eps = 1e-6
    J_fd = np.empty_like(J)
    for j in range(12):
        e = np.zeros((12, 1))
        e[j] = eps
        J_fd[:, j] = (fun(t, y + e, p) - fun(t, y - e, p)) / (2 * eps)
    np.testing.assert_allclose(J, J_fd, rtol=1e-5, atol=1e-8 * np.abs(J).max())
    # the co-state rhs is the gradient of the penalty
    f = fun(t, y, p)
    for row, player, col in ((4, 0, 0), (6, 0, 2), (8, 1, 0), (10, 1, 2)):
        e = np.zeros((12, 1))
        e[col] = eps
        grad = (collision_penalty(y + e, p)[player] - collision_penalty(y - e, p)[player]) / (2 * eps)
        np.testing.assert_allclose(f[row], grad, rtol=1e-5, atol=1e-8 * p.b)


def test_bc_jac_matches_finite_differences() -> None:
    rng = np.random.default_rng(1)
    ya, yb, x0 = rng.normal(size=12), rng.normal(size=12), rng.normal(size=4)
    dya, dyb = bc_jac(ya, yb)
    eps = 1e-6
    for M, which in ((dya, 0), (dyb, 1)):
        fd = np.empty((12, 12))
        for j in range(12):
            e = np.zeros(12)
            e[j] = eps
            if which == 0:
                fd[:, j] = (bc_residual(ya + e, yb, x0) - bc_residual(ya - e, yb, x0)) / (2 * eps)
            else:
                fd[:, j] = (bc_residual(ya, yb + e, x0) - bc_residual(ya, yb - e, x0)) / (2 * eps)
        np.testing.assert_allclose(M, fd, atol=1e-7)


def test_symmetric_state_gives_mirrored_equilibria() -> None:
    res = solve_state((17.5, 20.0, 17.5, 20.0), guesses=[(5.0, -5.0), (-5.0, 5.0)])
    a, b = res.guesses
    assert a.converged and b.converged
    np.testing.assert_allclose(a.values, b.values[::-1], rtol=1e-8)
    assert res.best_index in (0, 1)
