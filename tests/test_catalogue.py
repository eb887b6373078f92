"""Every catalogue game (`nash_jax.games.CATALOGUE`) through the same checks, so that a
new game gets them by being added to the catalogue (as optimistix's tests run every solver
over a catalogue of problems):

- its declared sizes agree (`check_game`), its initial-state box and Latin-hypercube draw;
- the control law maximises each player's Hamiltonian over its own box, against a brute
  force over random controls of the box (bounds active or not);
- the autodiff-derived co-state dynamics and terminal co-states against central
  differences of the Hamiltonians and terminal losses;
- `solve` on states of the default box: converged, the controls inside the box, the
  returned values those recomputed from the trajectory, and the saved game rebuilt from
  its metadata;
- implicit derivatives of the values (`value_gradients`) in the initial state and in all
  the game's float parameters at once, along random directions, against central
  differences of warm-started equilibria (`differentiable_equilibria`).

Game-specific oracles (the LQ closed form, the authors' numbers) are in the games' own
test files.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nash_jax
from nash_jax import games
from nash_jax._game import check_game
from nash_jax._io import _jsonable, game_metadata
from nash_jax._pmp import control_owners

NAMES = tuple(games.CATALOGUE)
N_STATES = 4  # with batch_size 4, as tests/test_solve.py: the intersection compiles once
SEED = 3


@pytest.fixture(scope="module", params=NAMES)
def case(request):
    """`(name, game, x0, eq)`: the game's default variant solved on `N_STATES`
    Latin-hypercube states of its box."""
    game = games.catalogue_game(request.param)
    x0 = np.asarray(nash_jax.latin_hypercube(game, N_STATES, seed=SEED))
    eq = jax.tree.map(np.asarray, nash_jax.solve(game, x0, 0.0, batch_size=N_STATES))
    return request.param, game, x0, eq


def _random_points(game, key, count):
    """States of the box and co-states scaled so that the controls they set spread over
    the box (some on its bounds, some inside)."""
    lo, hi = (np.asarray(a) for a in game.initial_state_box())
    kx, kl = jax.random.split(key)
    xs = lo + (hi - lo) * np.asarray(jax.random.uniform(kx, (count, game.state_dim)))
    lam0 = np.asarray(jax.vmap(lambda x: nash_jax.terminal_costates(game, x))(jnp.asarray(xs)))
    scale = np.maximum(np.abs(lam0), 1.0)
    lams = lam0 + 3.0 * scale * np.asarray(jax.random.normal(kl, lam0.shape))
    return xs, lams


def test_declared_sizes_agree_and_the_box_is_drawn_from() -> None:
    for name in NAMES:
        game = games.catalogue_game(name)
        check_game(game, name)
        lo, hi = (np.asarray(a) for a in game.initial_state_box())
        assert lo.shape == hi.shape == (game.state_dim,) and np.all(lo <= hi), name
        x0 = np.asarray(nash_jax.latin_hypercube(game, 8, seed=0))
        assert x0.shape == (8, game.state_dim) and np.all((x0 >= lo) & (x0 <= hi)), name
        for tier in game.guess_controls():
            assert np.asarray(tier).shape[1] == game.control_dim, name
    with pytest.raises(ValueError, match="unknown game 'nope'"):
        games.catalogue_game("nope")


@pytest.mark.parametrize("name", NAMES)
def test_control_law_maximises_each_hamiltonian(name) -> None:
    """At random `(x, lambda)`: no control of a player's box (others at their law) gives
    its Hamiltonian a higher value than the law's, over 4000 random controls and the
    box's corners of each entry; and the law's control lies in the box."""
    game = games.catalogue_game(name)
    xs, lams = _random_points(game, jax.random.PRNGKey(1), 16)
    lo, hi = (np.asarray(a) for a in (game.control_lower, game.control_upper))
    law = jax.jit(jax.vmap(lambda x, lam: nash_jax.equilibrium_controls(game, x, lam)))
    H = jax.jit(jax.vmap(lambda x, lam, u: nash_jax.hamiltonians(game, x, lam, u), (None, None, 0)))
    us = np.asarray(law(jnp.asarray(xs), jnp.asarray(lams)))
    assert np.all((us >= lo - 1e-12) & (us <= hi + 1e-12))
    rng = np.random.default_rng(0)
    for x, lam, u in zip(xs, lams, us):
        best = np.asarray(H(jnp.asarray(x), jnp.asarray(lam), jnp.asarray(u[None])))[0]
        for i, own in enumerate(game.player_controls):
            own = np.asarray(own)
            trials = np.repeat(u[None], 4000, axis=0)
            trials[:, own] = lo[own] + (hi[own] - lo[own]) * rng.random((4000, own.size))
            # each entry alone at either bound, the others at the law's value
            for j in own:
                for bound in (lo[j], hi[j]):
                    row = u.copy()
                    row[j] = bound
                    trials = np.vstack([trials, row])
            values = np.asarray(H(jnp.asarray(x), jnp.asarray(lam), jnp.asarray(trials)))[:, i]
            scale = max(1.0, abs(best[i]))
            assert values.max() <= best[i] + 1e-9 * scale, (name, i, values.max() - best[i])


@pytest.mark.parametrize("name", NAMES)
def test_costate_dynamics_and_terminal_costates_are_derivatives(name) -> None:
    """`lambda_i' = -dH_i/dx` at fixed controls and `lambda_i(T) = -dg_i/dx`, against
    central differences (step 1e-6 of the box's size per entry)."""
    game = games.catalogue_game(name)
    xs, lams = _random_points(game, jax.random.PRNGKey(2), 3)
    lo, hi = (np.asarray(a) for a in game.initial_state_box())
    steps = 1e-6 * np.maximum(hi - lo, 1.0)

    @jax.jit
    def both(x, lam):
        u = nash_jax.equilibrium_controls(game, x, lam)
        E = jnp.diag(jnp.asarray(steps))
        H = jax.vmap(lambda e: nash_jax.hamiltonians(game, x + e, lam, u) - nash_jax.hamiltonians(game, x - e, lam, u))
        g = jax.vmap(lambda e: game.terminal_loss(x + e) - game.terminal_loss(x - e))
        fd_h = (H(E) / (2 * jnp.asarray(steps))[:, None]).T  # (P, n)
        fd_g = (g(E) / (2 * jnp.asarray(steps))[:, None]).T
        return (nash_jax.costate_dynamics(game, x, lam, u), nash_jax.terminal_costates(game, x), fd_h, fd_g)

    for x, lam in zip(xs, lams):
        dlam, term, fd_h, fd_g = (np.asarray(a) for a in both(jnp.asarray(x), jnp.asarray(lam)))
        np.testing.assert_allclose(dlam, -fd_h, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(fd_h).max()))
        np.testing.assert_allclose(term, -fd_g, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(fd_g).max()))


def test_solve_converges_with_controls_in_the_box(case) -> None:
    name, game, x0, eq = case
    assert eq.converged.all(), (name, eq.residual)
    assert np.all(eq.residual < nash_jax.SolverOptions().tol), name
    lo, hi = (np.asarray(a) for a in (game.control_lower, game.control_upper))
    assert eq.controls.shape[-1] == game.control_dim
    assert np.all((eq.controls >= lo - 1e-12) & (eq.controls <= hi + 1e-12)), name
    # the controls are the law's at the returned states and co-states
    owners = control_owners(game)
    assert owners.shape == (game.control_dim,)
    law = jax.vmap(jax.vmap(lambda x, lam: nash_jax.equilibrium_controls(game, x, lam)))
    np.testing.assert_allclose(law(eq.states, eq.costates), eq.controls, rtol=1e-10, atol=1e-10)


def test_values_are_the_losses_along_the_trajectory(case) -> None:
    """`V_i` = the running loss integrated over the returned grid (trapezoidal in time,
    whose error the RK4 grid's fine spacing keeps small) plus the terminal loss."""
    name, game, x0, eq = case
    run = jax.vmap(jax.vmap(game.running_loss))(eq.states, eq.controls)  # (N, K, P)
    dt = np.diff(eq.ts, axis=1)[..., None]
    integral = np.sum(0.5 * (run[:, 1:] + run[:, :-1]) * dt, axis=1)
    total = integral + np.asarray(jax.vmap(game.terminal_loss)(eq.states[:, -1]))
    scale = np.maximum(np.abs(eq.values), 1.0)
    # trapezoid vs RK4 quadrature of the same grid: second order in the step
    assert np.all(np.abs(total - eq.values) <= 2e-3 * scale), (name, total, eq.values)


def test_saved_game_is_rebuilt_from_its_metadata(case) -> None:
    name, game, _, _ = case
    meta = _jsonable(game_metadata(game))
    rebuilt = games.game_from_metadata(meta)
    assert type(rebuilt) is type(game)
    for f in dataclasses.fields(game):
        a, b = getattr(game, f.name), getattr(rebuilt, f.name)
        if f.metadata.get("static", False):
            assert a == b, (name, f.name)
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"{name} {f.name}")


def test_value_derivatives_match_central_differences(case) -> None:
    """Implicit derivatives of the values in the initial state and in every float
    parameter of the game at once, each along a random direction (forward mode through
    `differentiable_equilibria`), against central differences of the same warm-started
    equilibria (the one compiled program evaluated at perturbed inputs)."""
    name, game, x0, eq = case
    rng = np.random.default_rng(5)
    lo, hi = (np.asarray(a) for a in game.initial_state_box())
    params, static = eqx.partition(game, eqx.is_inexact_array)
    dx = jnp.asarray((hi - lo) * rng.standard_normal(x0.shape))
    dparams = jax.tree.map(lambda a: jnp.abs(a) * jnp.asarray(rng.standard_normal(a.shape)), params)
    zero_x = jnp.zeros_like(dx)
    zero_p = jax.tree.map(jnp.zeros_like, params)

    @eqx.filter_jit
    def along(x, p, tx, tp):
        def values(x, p):
            out = nash_jax.differentiable_equilibria(eqx.combine(p, static), x, 0.0, eq)
            return out.values, out.gradient_ok

        (v, ok), (dv, _) = jax.jvp(values, (x, p), (tx, tp))
        return v, ok, dv

    def moved(h):
        return jax.tree.map(lambda a, d: a + h * d, params, dparams)

    x = jnp.asarray(x0)
    v, ok, ddx = along(x, params, dx, zero_p)
    _, _, ddg = along(x, params, zero_x, dparams)
    assert np.all(np.asarray(ok)), name
    np.testing.assert_allclose(v, eq.values, rtol=1e-9)
    h = 1e-6
    fd_x = (along(x + h * dx, params, dx, zero_p)[0] - along(x - h * dx, params, dx, zero_p)[0]) / (2 * h)
    fd_g = (along(x, moved(h), dx, zero_p)[0] - along(x, moved(-h), dx, zero_p)[0]) / (2 * h)
    floor = 1e-5 * np.maximum(1.0, np.abs(eq.values))
    for got, fd in ((ddx, fd_x), (ddg, fd_g)):
        got, fd = np.asarray(got), np.asarray(fd)
        err = np.abs(got - fd) / np.maximum(np.abs(fd), floor)
        assert np.all(err < 1e-4), (name, got, fd)


def test_dataset_of_a_vector_control_game(tmp_path) -> None:
    """The data layer on a game other than the intersection: a split of the lane change
    with collisions rejected, stored, loaded and its game rebuilt; no co-state structure
    (the intersection's), `data inspect` prints the splits."""
    from nash_jax.cli import main
    from nash_jax.data import SplitSpec, collisions

    game = games.lane_change()
    split = SplitSpec("validation", N_STATES, SEED, reject_collisions=True)
    manifest = nash_jax.generate_dataset(tmp_path / "ds", game, [split], batch_size=N_STATES, shard_size=N_STATES)
    assert manifest["config"]["structure"] is None
    ds = nash_jax.load_dataset(tmp_path / "ds")
    assert type(ds.game()) is type(game) and not ds.has_structure
    kept = ds.splits["validation"]
    assert kept["controls"].shape[-1] == game.control_dim
    assert not collisions(game, kept["states"]).any()
    assert len(kept["x0"]) + manifest["splits"]["validation"]["collided"] + manifest["splits"]["validation"]["failed"] == N_STATES
    assert main(["data", "inspect", str(tmp_path / "ds")]) == 0


def test_learning_layer_refuses_other_games() -> None:
    """The networks, closed loop and acquisition are the intersection's (docs/GAMES.md):
    another game is refused with a ValueError that says so, not an AttributeError."""
    game = games.linear_quadratic()
    with pytest.raises(ValueError, match="intersection game's structure"):
        nash_jax.learn.make_model("value", game, None, jax.random.PRNGKey(0))
    model = nash_jax.learn.make_model("value", nash_jax.intersection(), None, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="closed_loop: the learning layer"):
        nash_jax.closed_loop(model, game, np.zeros((1, game.state_dim)))


def test_cli_solves_and_plots_a_catalogue_game(tmp_path, capsys) -> None:
    from nash_jax.cli import main

    out = tmp_path / "lq.npz"
    argv = ["solve", "--game", "linear_quadratic", "--n", str(N_STATES), "--seed", str(SEED),
            "--batch-size", str(N_STATES), "--out", str(out), "--plot", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    assert out.exists() and out.with_suffix(".png").stat().st_size > 0
    assert f"converged: {N_STATES} / {N_STATES}" in capsys.readouterr().out
    eq, meta = nash_jax._io.load_equilibria(out)
    assert meta["game"]["class"] == "LinearQuadraticGame" and meta["catalogue_name"] == "linear_quadratic"
    assert main(["plot", str(out), "--out", str(tmp_path / "again.png")]) == 0
    assert "against time" in capsys.readouterr().out
    assert main(["solve", "--game", "nope", "--n", "1", "--out", str(out)]) == 2


# (game, field, factor the start is off by): fit_game on a vector-control game, linear and
# nonlinear (the intersection's is tests/test_inverse.py). Not every game: each compiles
# its own reverse-mode program.
FITS = [("linear_quadratic", "R", 1.5), ("lane_change", "vbar", 1.15)]


@pytest.mark.parametrize("name, field, factor", FITS)
def test_fit_game_recovers_a_parameter(name, field, factor) -> None:
    """From a parameter off by `factor`, 40 Adam steps on noise-free trajectories of four
    interactions (every 10th grid point) bring it at least 5x closer to the truth."""
    import optax

    game = games.catalogue_game(name)
    x0 = np.asarray(nash_jax.latin_hypercube(game, N_STATES, seed=SEED))
    eq = nash_jax.solve(game, x0, 0.0, batch_size=N_STATES)
    assert np.all(np.asarray(eq.converged))
    times, obs = np.asarray(eq.ts[:, ::10]), np.asarray(eq.states[:, ::10])
    truth = np.asarray(getattr(game, field))
    start = eqx.tree_at(lambda g: getattr(g, field), game, jnp.asarray(truth * factor))
    fit = nash_jax.fit_game(
        start, times, obs, (field,), fit_initial_states=False, optimizer=optax.adam(0.05),
        steps=40, resolve_every=None, batch_size=N_STATES,
    )  # fmt: skip
    before = np.max(np.abs(truth * factor - truth) / np.abs(truth))
    after = np.max(np.abs(np.asarray(getattr(fit.game, field)) - truth) / np.abs(truth))
    assert after < before / 5, (name, before, after)


def test_inconsistent_sizes_are_refused_by_solve() -> None:
    """Control bounds that do not match `player_controls`, and a `player_controls` that is
    not a partition, give a ValueError naming the member before any work."""
    lane = games.lane_change()
    x0 = np.asarray(nash_jax.latin_hypercube(lane, 1, seed=0))
    short = eqx.tree_at(lambda g: g.control_lower, lane, lane.control_lower[:3])
    with pytest.raises(ValueError, match="`control_lower` and `control_upper` must have shape \\(4,\\)"):
        nash_jax.solve(short, x0)

    class Overlapping(type(lane)):
        @property
        def player_controls(self):
            return ((0, 1), (1, 2, 3))

    bad = Overlapping(**{f.name: getattr(lane, f.name) for f in dataclasses.fields(lane)})
    with pytest.raises(ValueError, match="must partition the control entries"):
        nash_jax.solve(bad, x0)
