"""Implicit derivatives of equilibria (`differentiable_equilibrium`, `value_gradients`)
against central finite differences, the envelope identity, flagged samples.

Cost control: three compiled programs, shared through module fixtures and with
tests/test_inverse.py (same shapes, so in one pytest process they compile once):
`nash_jax.solve` on the 4 states of `STATES` (default options); `value_gradients`
(forward mode, `jax.jacfwd`) on a batch of 4; and `_inverse._mismatch_and_grad` (reverse
mode, `jax.grad`, of a state-mismatch loss) on a batch of 4 with 31 observation times.
Finite differences re-run the reverse-mode program at perturbed inputs (the polished
equilibrium comes back as its auxiliary output), so they compile nothing new.

Relative error of an implicit derivative `g` (a vector over outputs, e.g. the players'
values) against its finite difference `fd`: `max |g - fd| / max(max |fd|, FLOOR * scale)`,
`scale` the size of the quantity differentiated (`max(1, max |V_i|)` for values): the
tolerance is then `RTOL` relative for derivatives that move the quantity by more than
1e-5 of its size per unit of the input, and `1e-9 * scale` absolute below that. The floor
is what central differences resolve: a polished solution carries a roundoff of ~30 ulp
(3e-12 on V = 756), which a step of 1e-5 turns into ~2e-7 per unit.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nash_jax
from nash_jax._autodiff import _inverse
from nash_jax import differentiable_equilibrium, value_gradients

# (d1, v1, d2, v2): a gentle interaction (player 1 yields a little), player 2 brakes hard
# (its control sits at the lower bound for ~80 grid points), player 1 brakes at the lower
# bound while player 2 accelerates at the upper bound, and a state played from t0 = 0.5.
STATES = np.array(
    [
        (16.4, 18.6, 16.9, 22.4),
        (19.1, 22.6, 17.8, 18.5),
        (16.7, 19.7, 15.4, 18.3),
        (19.2, 23.2, 16.5, 19.3),
    ]
)
T0 = np.array([0.0, 0.0, 0.0, 0.5])
THETA = (1.0, 5.0)  # per player: player 1 aggressive, player 2 cautious
SETTINGS = dict(options=nash_jax.SolverOptions(), tol=1e-10, max_iterations=10)
RTOL = 1e-4
FLOOR = 1e-5
K_OBS = 31
BATCH = 4  # lanes per Newton round, as tests/test_solve.py: the suite compiles solve once

# (field, entry or None, central-difference step): about 1e-5 of the field's size. Where a
# control sits at its bound the discrete solution is only piecewise smooth (a kink each
# time an RK4 stage's control crosses the bound, some 1e-3 apart in R); a step this small
# rarely straddles one, while the polished solution's roundoff (~1e-13 relative) stays
# far below the tolerance
PARAMETERS = [
    ("b", None, 0.1),
    ("gamma", None, 5e-5),
    ("theta", 0, 1e-5),
    ("theta", 1, 5e-5),
    ("alpha", None, 1e-8),
    ("vbar", 0, 2e-4),
    ("vbar", 1, 2e-4),
    ("R", None, 7e-4),
    ("L", None, 3e-5),
    ("W", None, 1.5e-5),
    ("control_lower", 0, 5e-5),
    ("control_lower", 1, 5e-5),
    ("control_upper", 1, 1e-4),
    ("horizon", None, 3e-5),
]
X0_STEP, T0_STEP = 1e-5, 1e-5


def _rel(g, fd, scale):
    """Per state: the relative error of `g` against `fd` (both `(N, ...)`), with the floor
    `FLOOR * max(1, max |scale|)` (scale `(N, ...)`: the quantity differentiated)."""
    flat = lambda a: np.asarray(a).reshape(len(STATES), -1)  # noqa: E731
    g, fd, scale = flat(g), flat(fd), flat(scale)
    floor = FLOOR * np.maximum(1.0, np.max(np.abs(scale), axis=1))
    return np.max(np.abs(g - fd), axis=1) / np.maximum(np.max(np.abs(fd), axis=1), floor)


def _with(game, name, entry, delta):
    value = np.array(getattr(game, name))
    if entry is None:
        value = value + delta
    else:
        value[entry] += delta
    return eqx.tree_at(lambda g: getattr(g, name), game, jnp.asarray(value))


@pytest.fixture(scope="module")
def game():
    return nash_jax.intersection(theta=THETA)


@pytest.fixture(scope="module")
def eq(game):
    eq = nash_jax.solve(game, STATES, T0, batch_size=BATCH)
    assert eq.converged.all()
    return eq


@pytest.fixture(scope="module")
def vg(game, eq):
    return jax.tree.map(np.asarray, value_gradients(game, STATES, T0, eq))


@pytest.fixture(scope="module")
def mismatch(eq):
    """The reverse-mode program: `(loss, equilibria, (d/dgame, d/dx0, d/dt0))` of the mean
    squared mismatch against a target a fixed distance from the equilibria, observed at 31
    times, each at the midpoint of a grid interval: linear interpolation is piecewise
    smooth in the grid, which moves with t0 and the horizon, with a kink where an
    observation time meets a grid point (or an end of the grid)."""
    K = nash_jax.SolverOptions().num_segments * nash_jax.SolverOptions().steps_per_segment
    frac = (np.round(np.linspace(6, K - 6, K_OBS)) + 0.5) / K
    times = jnp.asarray(T0[:, None] + frac[None] * (3.0 - T0[:, None]))
    grid = _inverse._Grid.of(eq)
    states = np.stack([
        np.stack([np.interp(times[b], eq.ts[b], eq.states[b, :, k]) for k in range(4)], -1)
        for b in range(len(STATES))
    ])  # fmt: skip
    target = jnp.asarray(states + np.array([0.3, -0.2, 0.1, 0.2]))
    weights = jnp.asarray([1.0, 0.5, 1.0, 2.0])

    def run(g, x0=STATES, t0=T0, warm=grid):
        loss, deq, grads, _ = _inverse._mismatch_and_grad(
            g, jnp.asarray(x0), jnp.asarray(t0), times, target, weights, warm, SETTINGS
        )
        return jax.tree.map(np.asarray, (loss, deq, grads))

    return run


@pytest.fixture(scope="module")
def central(game, mismatch):
    """Central differences of (loss, values, co-states at t0) for every input."""

    def diff(plus, minus, h):
        (lp, ep, _), (lm, em, _) = plus, minus
        return (
            (lp - lm) / (2 * h),
            (ep.values - em.values) / (2 * h),
            (ep.costates[:, 0] - em.costates[:, 0]) / (2 * h),
        )

    out = {}
    for k in range(4):
        h = X0_STEP
        e = np.zeros(4)
        e[k] = h
        out["x0", k] = diff(mismatch(game, STATES + e), mismatch(game, STATES - e), h)
    h = T0_STEP
    out["t0", None] = diff(mismatch(game, t0=T0 + h), mismatch(game, t0=T0 - h), h)
    for name, entry, h in PARAMETERS:
        plus = mismatch(_with(game, name, entry, h))
        minus = mismatch(_with(game, name, entry, -h))
        out[name, entry] = diff(plus, minus, h)
    return out


def _entry(tree_leaf, entry):
    """`dV/dfield` `(N, P, *field)` at one entry of the field: `(N, P)`."""
    return tree_leaf if entry is None else tree_leaf[..., entry]


# ---------------------------------------------------------------------------------------


def test_polish_keeps_the_equilibrium_of_solve(eq, vg, mismatch, game) -> None:
    """The polished equilibrium is `solve`'s (values to 1e-9 relative, states and
    co-states on the grid to 1e-6), with a residual below the polish tolerance and a
    usable gradient everywhere."""
    _, deq, _ = mismatch(game)
    assert deq.gradient_ok.all() and vg.gradient_ok.all()
    assert np.all(deq.residual < SETTINGS["tol"])
    np.testing.assert_allclose(vg.values, eq.values, rtol=1e-9)
    np.testing.assert_allclose(deq.states, eq.states, rtol=0, atol=1e-6)
    np.testing.assert_allclose(deq.costates, eq.costates, rtol=0, atol=1e-6)
    np.testing.assert_allclose(deq.ts, eq.ts, rtol=0, atol=1e-12)


def test_forward_mode_value_derivatives_match_central_differences(vg, central) -> None:
    """`value_gradients` (jax.jacfwd through the implicit rule, the values' RK4 quadrature
    included): dV/dx0 (4 entries), dV/dt0 and dV/dp for 14 game parameters (penalty, both
    thetas, terminal loss with both target speeds, geometry, both bounds, horizon) agree
    with central differences to 1e-4 relative on every state."""
    bad = {}
    for (name, entry), (_, fd_values, _) in central.items():
        if name == "x0":
            g = vg.x0[:, :, entry]
        elif name == "t0":
            g = vg.t0
        else:
            g = _entry(getattr(vg.game, name), entry)
        rel = _rel(g, fd_values, vg.values)
        if np.any(rel > RTOL):
            bad[name, entry] = rel
    assert not bad, bad


def test_forward_mode_costate_derivatives_match_central_differences(vg, central) -> None:
    """d lambda_i(t0) / d x0 (`ValueGradients.costates0_x0`) agrees with central
    differences of the polished co-states to 1e-4 relative."""
    for k in range(4):
        rel = _rel(vg.costates0_x0[..., k], central["x0", k][2], vg.costates0)
        assert np.all(rel <= RTOL), (k, rel)


def test_reverse_mode_gradient_matches_central_differences(mismatch, central, game) -> None:
    """jax.grad of a weighted state-mismatch loss (states interpolated at observation
    times) in every game field, x0 and t0 agrees with central differences of the loss to
    1e-4 relative."""
    loss, _, (d_game, d_x0, d_t0) = mismatch(game)
    for (name, entry), (fd_loss, _, _) in central.items():
        if name == "x0":
            g = d_x0[:, entry].sum()  # the same shift on every state
        elif name == "t0":
            g = d_t0.sum()
        else:
            g = _entry(getattr(d_game, name), entry)
        floor = FLOOR * max(1.0, float(loss))
        assert abs(g - fd_loss) <= RTOL * max(abs(fd_loss), floor), (name, entry, g, fd_loss)


def test_parameters_that_act_have_nonzero_derivatives(vg) -> None:
    """The checks above are not vacuous: both thetas, both lower bounds and the upper bound
    of player 2 move some value by more than 1e-3 per unit."""
    acting = [("theta", 0), ("theta", 1), ("control_lower", 0), ("control_lower", 1),
              ("control_upper", 1)]  # fmt: skip
    for name, entry in acting:
        assert np.abs(_entry(getattr(vg.game, name), entry)).max() > 1e-3, (name, entry)


def test_envelope_identity_without_interaction(vg) -> None:
    """R = 1000 puts the collision box out of reach: each player solves its own optimal
    control problem, and dV_i/dx0 = -lambda_i(t0), dV_i/dt0 = H_i(t0) hold (to 1e-7
    relative; the discrete RK4 solution is exact for this polynomial LQ trajectory)."""
    far = nash_jax.intersection(theta=THETA, R=1000.0)
    eq_far = nash_jax.solve(far, STATES, T0, batch_size=BATCH)
    assert eq_far.converged.all()
    g = jax.tree.map(np.asarray, value_gradients(far, STATES, T0, eq_far))
    assert g.gradient_ok.all()
    scale = np.abs(g.costates0).max()
    np.testing.assert_allclose(g.x0, -g.costates0, rtol=0, atol=1e-7 * scale)
    np.testing.assert_allclose(g.t0, g.hamiltonians0, rtol=1e-7, atol=1e-7 * np.abs(g.t0).max())
    # and the identity is no coincidence of the interacting fixture
    assert np.abs(vg.x0 + vg.costates0).max() > 1e-2 * np.abs(vg.costates0).max()


def test_envelope_gap_where_the_players_interact(vg) -> None:
    """In the two hard interactions (player 2 brakes while player 1 passes), player 1's
    value gradient is its co-state to 1% of the co-state's size (its own speed entry to
    1e-3 relative), while player 2's differs by more than 5%: player 2's value moves with
    player 1's equilibrium control as well (docs/GRADIENTS.md)."""
    for b in (1, 3):
        gap = vg.x0[b] + vg.costates0[b]  # (P, n): dV_i/dx0 - (-lambda_i(t0))
        size = np.abs(vg.costates0[b]).max(axis=1)
        assert np.abs(gap[0]).max() < 1e-2 * size[0], (b, gap[0])
        assert abs(gap[0, 1]) < 1e-3 * abs(vg.costates0[b, 0, 1]), (b, gap[0, 1])
        assert np.abs(gap[1]).max() > 5e-2 * size[1], (b, gap[1])


def test_a_failed_polish_is_flagged_with_zero_not_nan_derivatives(game, eq, mismatch) -> None:
    """A NaN warm start on one state: its polish cannot converge, it is flagged
    (`converged` and `gradient_ok` False), its forward-mode derivatives are exactly zero,
    every derivative of the batch is finite, and the other states' loss terms and
    derivatives are unchanged."""
    bad = jax.tree.map(np.array, eq)
    bad.costates[2] = np.nan
    g = jax.tree.map(np.asarray, value_gradients(game, STATES, T0, bad))
    assert list(g.gradient_ok) == [True, True, False, True]
    leaves = [g.x0, g.t0, g.costates0_x0, *jax.tree.leaves(g.game)]
    assert all(np.all(np.isfinite(a)) for a in leaves)
    assert all(np.all(a[2] == 0) for a in leaves)
    clean = jax.tree.map(np.asarray, value_gradients(game, STATES, T0, eq))
    np.testing.assert_allclose(g.x0[[0, 1, 3]], clean.x0[[0, 1, 3]], rtol=1e-12)
    _, deq, (d_game, d_x0, d_t0) = mismatch(game, warm=_inverse._Grid.of(bad))
    assert not deq.converged[2] and not deq.gradient_ok[2]
    assert np.all(d_x0[2] == 0) and d_t0[2] == 0
    assert all(np.all(np.isfinite(a)) for a in jax.tree.leaves((d_game, d_x0, d_t0)))


def test_single_state_call_validates_shapes(game, eq) -> None:
    """Bad shapes or settings raise ValueError naming the argument."""
    row = jax.tree.map(lambda a: a[0], eq)
    with pytest.raises(ValueError, match="`x0`"):
        differentiable_equilibrium(game, jnp.zeros(3), 0.0, row)
    with pytest.raises(ValueError, match="`t0`"):
        differentiable_equilibrium(game, jnp.zeros(4), jnp.zeros(2), row)
    with pytest.raises(ValueError, match="`warm_start`"):
        differentiable_equilibrium(game, jnp.zeros(4), 0.0, object())
    with pytest.raises(ValueError, match="`tol`"):
        differentiable_equilibrium(game, jnp.zeros(4), 0.0, row, tol=0.0)
    with pytest.raises(ValueError, match="`t0`"):
        value_gradients(game, STATES, 3.0, eq)
    with pytest.raises(ValueError, match="`warm_start`"):
        value_gradients(game, STATES, T0, jax.tree.map(lambda a: a[:2], eq))
