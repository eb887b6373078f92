"""`nash_jax._solver._newton.newton_block` (the Newton rounds of `solve`) against
`optimistix.root_find` with `ShootingNewton` lane by lane, and the restricted Newton
correction of `solve`'s dense pass (`MultipleShooting.newton_correction(free=...)`).

A small system (8 segments of 4 RK4 steps) keeps compiling short; the lanes are the
default game's first guess tier on Latin-hypercube states: from such guesses most lanes
backtrack in their first iterations (SolverOptions' five trial lengths; docs/SOLVER.md,
"Packed iterations and trials", counts them on the default grid), and they converge at
different iterations or not at all (asserted below)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import nash_jax
from nash_jax._solver import _solve
from nash_jax._solver._newton import map_packed, newton_block
from nash_jax._solver._newton import solve_shooting
from nash_jax._solver._shooting import ShootingUnknowns

OPTIONS = nash_jax.SolverOptions(num_segments=8, steps_per_segment=4, search_steps_per_segment=None)
LANES = 32
CHUNK = 8


@pytest.fixture(scope="module")
def lanes():
    game = nash_jax.intersection()
    active = nash_jax.active_components(game)
    x0 = np.repeat(np.asarray(nash_jax.latin_hypercube(game, LANES // 2, seed=4)), 2, axis=0)
    t0 = np.zeros(LANES)
    u = np.tile(np.asarray(game.guess_controls()[0])[:2], (LANES // 2, 1))  # each order
    y = _solve._initial_unknowns(game, OPTIONS, active, None, x0, t0, u)
    y = jax.tree.map(np.array, y)
    y.nodes[3] = np.nan  # a non-finite iterate: optimistix stops it without a step
    shooting = OPTIONS.shooting(game, active, jacobian="variational")
    budget = np.arange(LANES) % 11 + 2  # 2..12 iterations
    return shooting, jnp.asarray(x0), jnp.asarray(t0), y, jnp.asarray(budget)


def _root_find(shooting, x0, t0, y, budget, iterations):
    """`solve_shooting` (optimistix.root_find) on every lane, as `solve` ran its rounds
    before `newton_block`."""
    sol = jax.jit(
        jax.vmap(
            lambda x, t, y, b: solve_shooting(shooting, y, x, t, OPTIONS.newton(), iterations, b)
        )
    )(x0, t0, y, budget)
    converged = sol.result == optx.RESULTS.successful
    diverged = sol.result == optx.RESULTS.nonlinear_divergence
    return sol.value, converged, converged | diverged, sol.stats["num_steps"], sol.stats["residual"]


@pytest.mark.parametrize("iterations", [1, 12])
def test_block_runs_the_lanes_as_root_find_does(lanes, iterations) -> None:
    shooting, x0, t0, y, budget = lanes
    live = LANES - 5  # the last 5 lanes are idle
    block = jax.jit(
        lambda x0, t0, y, budget, live: newton_block(
            shooting, OPTIONS.newton(), x0, t0, y, budget, live, iterations, CHUNK
        )
    )
    y_b, conv_b, stop_b, steps_b, res_b = block(x0, t0, y, budget, live)
    y_r, conv_r, stop_r, steps_r, res_r = _root_find(shooting, x0, t0, y, budget, iterations)
    run = slice(0, live)
    np.testing.assert_array_equal(steps_b[run], steps_r[run])
    np.testing.assert_array_equal(conv_b[run], conv_r[run])
    np.testing.assert_array_equal(stop_b[run], stop_r[run])
    np.testing.assert_allclose(res_b[run], res_r[run], rtol=1e-12, atol=0)
    for a, b in zip(jax.tree.leaves(y_b), jax.tree.leaves(y_r)):
        np.testing.assert_allclose(a[run], b[run], rtol=1e-10, atol=1e-10)
    # the idle lanes come back untouched, without a step
    np.testing.assert_array_equal(steps_b[live:], 0)
    for a, b in zip(jax.tree.leaves(y_b), jax.tree.leaves(y)):
        np.testing.assert_array_equal(a[live:], b[live:])
    assert steps_b[3] == 0 and not stop_b[3]  # the non-finite lane
    if iterations == 12:
        # the lanes differ: some converged within their budget, some did not
        assert 0 < int(np.sum(conv_b[run])) < live - 1
        assert len(set(np.asarray(steps_b[run]).tolist())) > 3


def test_full_step_flag_takes_the_unbacktracked_steps(lanes) -> None:
    """`full_step=True` (a traced flag, so `solve`'s starts with and without the line
    search share one program) runs exactly the steps of the solver without backtracking
    (`backtracking=(1.0,)`), bit for bit; `False` those with it; and the two differ here,
    where the line search cuts the first steps."""
    import dataclasses

    shooting, x0, t0, y, budget = lanes
    live = LANES - 5

    @jax.jit
    def block(full_step):
        return newton_block(
            shooting, OPTIONS.newton(), x0, t0, y, budget, live, 12, CHUNK, full_step
        )

    def static(solver):
        return jax.jit(lambda: newton_block(shooting, solver, x0, t0, y, budget, live, 12, CHUNK))()

    plain = static(dataclasses.replace(OPTIONS, backtracking=(1.0,)).newton())
    backtracked = static(OPTIONS.newton())
    for flag, want in ((True, plain), (False, backtracked)):
        for a, b in zip(jax.tree.leaves(block(jnp.asarray(flag))), jax.tree.leaves(want)):
            np.testing.assert_array_equal(a, b)
    assert not np.array_equal(np.asarray(plain[0].nodes), np.asarray(backtracked[0].nodes))


def test_map_packed_computes_only_the_masked_lanes() -> None:
    calls = []
    mask = jnp.asarray(np.arange(20) % 3 == 0)  # 7 lanes

    def compute(index):
        calls.append(index.shape)
        return index.astype(float) * 10

    out = jax.jit(lambda m: map_packed(m, 4, compute, jnp.full(20, -1.0)))(mask)
    expected = np.where(np.arange(20) % 3 == 0, np.arange(20) * 10.0, -1.0)
    np.testing.assert_array_equal(out, expected)
    assert calls == [(4,)]  # one traced chunk computation, looped over the chunks


def test_restricted_correction_recovers_the_left_out_costates(lanes) -> None:
    shooting, x0, t0, y, budget = lanes
    game = shooting.game
    full = OPTIONS.shooting(game)  # all 12 components, forward Jacobians
    n, d = game.state_dim, game.state_dim * (1 + game.n_players)
    left_out = tuple(sorted(set(range(n, d)) - set(shooting.active)))
    assert len(left_out) == 4
    # a solution of the active system: the first lane that converges
    y_all, converged, _, _, _ = _root_find(shooting, x0, t0, y, jnp.full(LANES, 40), 40)
    i = int(np.argmax(converged))
    assert converged[i]
    x, t = x0[i], t0[i]
    y_act = jax.tree.map(lambda a: a[i], y_all)
    costates0 = jnp.zeros(d - n).at[shooting._costate_index()].set(y_act.costates0)
    nodes = shooting.expand(y_act.nodes, jnp.zeros((y_act.nodes.shape[0], d)))
    y_full = ShootingUnknowns(costates0, nodes)

    @jax.jit
    def both(y_full):
        restricted, _, _ = full.newton_correction(y_full, (x, t), free=left_out)
        plain, _, _ = full.newton_correction(y_full, (x, t))
        return restricted, plain

    restricted, plain = both(y_full)
    # only the left-out entries move, by what the full Newton step moves them
    np.testing.assert_array_equal(restricted.costates0[shooting._costate_index()], 0.0)
    np.testing.assert_array_equal(restricted.nodes[:, np.asarray(shooting.active)], 0.0)
    for a, b in zip(jax.tree.leaves(restricted), jax.tree.leaves(plain)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-8 * float(jnp.max(jnp.abs(b))))
    new = jax.tree.map(lambda a, b: a + b, y_full, restricted)
    defects, terminal = jax.jit(lambda y: full.residual(y, (x, t)))(new)
    scale = max(float(jnp.max(jnp.abs(new.nodes))), 1.0)
    assert max(float(jnp.max(jnp.abs(defects))), float(jnp.max(jnp.abs(terminal)))) < 1e-10 * scale


def test_restricted_correction_rejects_state_components(lanes) -> None:
    shooting, x0, t0, y, _ = lanes
    full = OPTIONS.shooting(shooting.game)
    y_full = ShootingUnknowns(jnp.zeros(8), jnp.zeros((OPTIONS.num_segments - 1, 12)))
    with pytest.raises(ValueError, match="free"):
        full.newton_correction(y_full, (x0[0], t0[0]), free=(0, 5))
