"""`solve_small` (nash_jax/_solver/_linear.py), the solver's small dense solve without a
LAPACK call: the solution of random systems (pivoting needed), its derivatives in the
matrix and the right-hand side, batching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nash_jax  # noqa: F401  (first: the CPU backend's settings, x64 by the suite's conftest)
from nash_jax._solver._linear import solve_small


@pytest.mark.parametrize("n", [1, 2, 4, 12])
def test_random_systems_are_solved_to_roundoff(n) -> None:
    rng = np.random.default_rng(n)
    solve = jax.jit(solve_small)
    for _ in range(20):
        a = rng.normal(size=(n, n))
        b = rng.normal(size=n)
        x = np.asarray(solve(jnp.asarray(a), jnp.asarray(b)))
        np.testing.assert_allclose(a @ x, b, atol=1e-10 * np.linalg.cond(a))


def test_a_zero_leading_pivot_is_pivoted_away() -> None:
    a = np.array([[0.0, 2.0, 1.0], [1.0, 0.0, 0.0], [3.0, 1.0, 5.0]])
    b = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(solve_small(jnp.asarray(a), jnp.asarray(b)), np.linalg.solve(a, b), rtol=1e-13)


def test_a_singular_matrix_gives_non_finite_entries() -> None:
    a = jnp.array([[1.0, 2.0], [2.0, 4.0]])
    assert not np.all(np.isfinite(solve_small(a, jnp.array([1.0, 0.0]))))


def test_derivatives_and_batching_match_jnp_linalg_solve() -> None:
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.normal(size=(5, 5)))
    b = jnp.asarray(rng.normal(size=5))
    w = jnp.asarray(rng.normal(size=5))

    def f(solver, a, b):
        return w @ solver(a, b)

    for argnum in (0, 1):
        ours = jax.grad(lambda *ab: f(solve_small, *ab), argnums=argnum)(a, b)
        lapack = jax.grad(lambda *ab: f(jnp.linalg.solve, *ab), argnums=argnum)(a, b)
        np.testing.assert_allclose(ours, lapack, rtol=1e-10, atol=1e-12)
    tangent = jax.jvp(lambda a: solve_small(a, b), (a,), (jnp.ones_like(a),))[1]
    np.testing.assert_allclose(tangent, jax.jvp(lambda a: jnp.linalg.solve(a, b), (a,), (jnp.ones_like(a),))[1], rtol=1e-10)
    As = jnp.asarray(rng.normal(size=(7, 5, 5)))
    Bs = jnp.asarray(rng.normal(size=(7, 5)))
    np.testing.assert_allclose(jax.vmap(solve_small)(As, Bs), np.linalg.solve(np.asarray(As), np.asarray(Bs)[..., None])[..., 0], rtol=1e-10)


def test_the_map_of_the_right_hand_side_transposes_to_the_transposed_solve() -> None:
    rng = np.random.default_rng(1)
    a = jnp.asarray(rng.normal(size=(6, 6)))
    c = jnp.asarray(rng.normal(size=6))
    (transposed,) = jax.linear_transpose(lambda b: solve_small(a, b), jnp.zeros(6))(c)
    np.testing.assert_allclose(transposed, np.linalg.solve(np.asarray(a).T, np.asarray(c)), rtol=1e-10)


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="solve_small"):
        solve_small(jnp.zeros((2, 3)), jnp.zeros(2))
