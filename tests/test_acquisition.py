"""The PMP-compliance acquisition (nash_jax.learn._acquisition): exact values where the
co-state dynamics are known in closed form, discrimination on solved equilibria,
vectorisation and input checks."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nash_jax
from nash_jax import data
from nash_jax.learn import _acquisition as A

# two players, player 2 far behind: the collision penalty is ~exp(-400), so lambda_d is
# constant along any trajectory and the co-state equation is known exactly
APART = np.array([15.0, 20.0, -100.0, 18.0])


class _Constant(eqx.Module):
    """A predictor returning one fixed structure (stands in for a co-state network)."""

    y: jax.Array

    def __call__(self, x, t):
        del x, t
        return self.y


_score = eqx.filter_jit(A.compliance_score)


def test_compliant_structure_scores_zero(game) -> None:
    # no step (q = 0): lambda_hat_d = alpha, lambda_hat_v linear: exactly PMP's co-state
    # equation wherever phi = 0, whatever lambda_v(T)
    y = jnp.array([[3.0, 3.0, 3.0, 0.0], [-7.0, 3.0, 3.0, 0.0]])
    assert float(_score(game, y, APART, 0.0)) < 1e-9
    assert float(_score(game, y, APART, 1.3)) < 1e-9


def test_step_without_interaction_scores_its_l2_norm(game) -> None:
    # a step q on [0.5, 1.5) where there is no penalty: lambda_tilde_d = alpha, so the
    # difference is q on [0.5, 1.5) in lambda_d and q * max(0, 1.5 - max(t, 0.5)) in
    # lambda_v: a^2 = q^2 (1 + 0.5 + 1/3) on [0, 3]
    q = 40.0
    y = jnp.array([[2.0, 0.5, 1.5, q], [-1.0, 3.0, 3.0, 0.0]])
    expected = q * np.sqrt(1.0 + 0.5 + 1.0 / 3.0)
    for steps in (100, 400):
        a = float(_score(game, y, APART, 0.0, steps=steps))
        # Riemann sum of a discontinuous integrand: error O(dt) relative
        assert a == pytest.approx(expected, rel=2.0 / steps)


def test_affine_costate_field_is_the_games_costate_dynamics(game) -> None:
    # the backward integration uses lambda' = lambda M + b; it must be the game's
    # co-state equation at the controls of lambda_hat, for any co-states, also where the
    # players interact (collision penalty active)
    rng = np.random.default_rng(3)
    inside = [np.array([35.0, 18.0, 36.0, 18.0]), np.array([36.5, 19.0, 35.0, 17.0])]
    for x in [APART] + inside:
        lam_hat = jnp.asarray(rng.normal(size=(2, 4)) * 10)
        lam = jnp.asarray(rng.normal(size=(2, 4)) * 10)
        u = nash_jax.equilibrium_controls(game, jnp.asarray(x), lam_hat)
        m, b = A._affine_costate_field(game, jnp.asarray(x), u)
        expected = nash_jax.costate_dynamics(game, jnp.asarray(x), lam, u)
        np.testing.assert_allclose(np.asarray(lam @ m + b), np.asarray(expected), rtol=1e-12, atol=1e-9)
        # b = grad_x l: zero far apart, the penalty's gradient inside the zone
        assert (np.abs(np.asarray(b)).max() > 1.0) == (x is not APART)


def test_scores_are_vectorised_and_mask_the_horizon(game) -> None:
    y = jnp.array([[2.0, 0.5, 1.5, 40.0], [-1.0, 0.2, 0.9, -15.0]])
    x0 = np.array([APART, [16.0, 19.0, 17.0, 21.0], [18.0, 24.0, 15.5, 18.5]])
    times = np.array([0.0, 0.7, 2.9, 3.0])
    scores = np.asarray(A.acquisition_scores(_Constant(y), game, x0, times))
    assert scores.shape == (3, 4)
    assert np.all(scores[:, 3] == -np.inf)
    for c in range(3):
        for s in range(3):
            single = float(_score(game, y, x0[c], times[s]))
            assert scores[c, s] == pytest.approx(single, rel=1e-12, abs=1e-12)


def test_new_parameters_do_not_recompile(game) -> None:
    x0 = np.array([APART, [16.0, 19.0, 17.0, 21.0]])
    times = np.array([0.0, 0.5])
    A.acquisition_scores(_Constant(jnp.ones((2, 4))), game, x0, times)
    before = eqx.debug.get_num_traces(A._scores)
    A.acquisition_scores(_Constant(2.0 * jnp.ones((2, 4))), game, x0 + 0.1, times)
    assert eqx.debug.get_num_traces(A._scores) == before


@pytest.mark.parametrize(
    "x0, times, steps, match",
    [
        (np.zeros((2, 3)), np.zeros(2), 10, "x0 must have shape"),
        (np.zeros(4), np.zeros(2), 10, r"x0 must have shape \(C, 4\)"),
        (np.zeros((2, 4)), np.zeros((2, 2)), 10, "times must have shape"),
        (np.full((2, 4), np.nan), np.zeros(2), 10, "finite"),
        (np.zeros((2, 4)), np.array([-0.1]), 10, ">= 0"),
        (np.zeros((2, 4)), np.zeros(2), 0, "steps"),
    ],
)
def test_bad_inputs(game, x0, times, steps, match) -> None:
    with pytest.raises(ValueError, match=match):
        A.acquisition_scores(_Constant(jnp.ones((2, 4))), game, x0, times, steps=steps)


def test_solved_equilibria_score_far_below_mismatched_structures(game) -> None:
    # the fitted structure of each state's own equilibrium against the structure of
    # another state's: PMP compliance tells them apart on every state
    x0 = nash_jax.latin_hypercube(game, 6, seed=11)
    eq = jax.tree.map(np.asarray, nash_jax.solve(game, x0))
    assert eq.converged.all()
    y = data.fit_costate_structure(eq.ts, eq.costates, None, game).y
    score = jax.jit(jax.vmap(lambda yy, x: A.compliance_score(game, yy, x, 0.0)))
    own = np.asarray(score(jnp.asarray(y), jnp.asarray(x0)))
    other = np.asarray(score(jnp.asarray(np.roll(y, 1, axis=0)), jnp.asarray(x0)))
    assert np.all(own < other)
    assert np.median(own) < 0.25 * np.median(other)
