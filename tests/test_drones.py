"""The two-drone collision-avoidance game (`nash_jax.games._drones`): its control laws
against brute force, its parameters, collisions, and `solve` on states of its box."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

import nash_jax
from nash_jax.games._drones import DroneAngleGame, DroneAvoidanceGame, two_drones

_controls = jax.jit(jax.vmap(nash_jax.equilibrium_controls, in_axes=(None, 0, 0)))
_hamiltonians = jax.jit(jax.vmap(nash_jax.hamiltonians, in_axes=(None, 0, 0, 0)))

# The authors' initial state and values, typed in from their ground truth
# (dayanbatuofu/Value_Appro_Game: Two_drone_collision_avoidance/examples/vehicle/
# data_test_drone_GT.mat, X[:, 0] and V[:, 0]; V is stored as minus the cost).
AUTHORS_X0 = np.array([
    0.16885252925555586, 0.6106902539159245, 0.03437167929118229, 3.1633392503784714,
    2.536995041157466, 0.021771863108315317, 0.11534117812727424, 0.2162849878714973,
    0.011070810519089314, 2.223223819681559, 2.889679990177167, 0.04993554300252086,
])  # fmt: skip
AUTHORS_COST = np.array([98.80731144641447, 95.49063672019892])


def _random_points(m, seed=0):
    """`m` states around the box and co-states of magnitudes 0.1 to 1e4, so that every
    control entry is inside its box at some points and on either bound at others."""
    rng = np.random.default_rng(seed)
    lo, hi = (np.asarray(b) for b in two_drones().initial_state_box())
    x = rng.uniform(lo, hi, (m, 12)) + rng.normal(size=(m, 12))
    lam = rng.normal(size=(m, 2, 12)) * 10 ** rng.uniform(-1, 4, (m, 2, 12))
    return x, lam


def _closed_form(game, lam):
    """The maximiser of each drone's Hamiltonian by hand: `tan theta = g lam_vx / (2 w)`,
    `tan phi = -g lam_vy / (2 w)`, `tau = g + lam_vz / 2`, clipped (angles: arctan)."""
    g, w = float(game.g), float(game.angle_weight)
    cols = []
    for i in range(2):
        own = lam[:, i, 6 * i : 6 * i + 6]
        cols += [g * own[:, 3] / (2 * w), -g * own[:, 4] / (2 * w), g + own[:, 5] / 2]
    u = np.stack(cols, axis=1)
    if isinstance(game, DroneAngleGame):
        u[:, [0, 1, 3, 4]] = np.arctan(u[:, [0, 1, 3, 4]])
    return np.clip(u, np.asarray(game.control_lower), np.asarray(game.control_upper))


@pytest.mark.parametrize("controls", ["angles", "tangents"])
def test_control_law_is_the_exact_maximiser(controls) -> None:
    """Both laws (projected Newton on the angles, the clipped closed form on their
    tangents) equal the hand-derived maximiser to roundoff, on points with entries inside
    and on both bounds; and no point of a dense grid of each entry, nor scipy's bounded
    search over each drone's whole control box, finds a higher Hamiltonian."""
    game = two_drones(controls=controls)
    x, lam = _random_points(2000)
    u = np.asarray(_controls(game, jnp.asarray(x), jnp.asarray(lam)))
    want = _closed_form(game, lam)
    lo, hi = np.asarray(game.control_lower), np.asarray(game.control_upper)
    on_bound = (want <= lo) | (want >= hi)
    assert 0.2 < on_bound.mean() < 0.9  # both regimes are exercised
    np.testing.assert_allclose(u, want, rtol=0, atol=1e-13)

    # brute force on 8 points: every entry over a dense grid (the others at the law's)
    k = 8
    H0 = np.asarray(_hamiltonians(game, jnp.asarray(x[:k]), jnp.asarray(lam[:k]), jnp.asarray(u[:k])))
    grid = np.linspace(0.0, 1.0, 4001)
    for j in range(6):
        i = j // 3
        uu = np.repeat(u[:k, None], grid.size, 1)
        uu[:, :, j] = lo[j] + grid * (hi[j] - lo[j])
        H = np.asarray(_hamiltonians(
            game, jnp.asarray(np.repeat(x[:k], grid.size, 0)),
            jnp.asarray(np.repeat(lam[:k], grid.size, 0)), jnp.asarray(uu.reshape(-1, 6)),
        ))[:, i].reshape(k, grid.size)  # fmt: skip
        assert np.all(H.max(axis=1) <= H0[:, i] + 1e-12 * np.maximum(np.abs(H0[:, i]), 1.0))
    # and jointly over each drone's three entries, from several starts
    H_one = jax.jit(nash_jax.hamiltonians)
    for p in range(4):
        for i in range(2):
            own = slice(3 * i, 3 * i + 3)

            def minus_h(v, p=p, i=i, own=own):
                w = u[p].copy()
                w[own] = v
                return -float(H_one(game, x[p], lam[p], jnp.asarray(w))[i])

            bounds = list(zip(lo[own], hi[own]))
            for start in (lo[own], hi[own], 0.5 * (lo[own] + hi[own])):
                best = minimize(minus_h, start, method="L-BFGS-B", bounds=bounds)
                assert -best.fun <= H0[p, i] + 1e-9 * max(abs(H0[p, i]), 1.0)


def test_two_parametrisations_have_the_same_vector_field() -> None:
    """Angles or tangents as controls: the same PMP vector field (`tan` maps one control
    box onto the other), so the same equilibria."""
    angles, tangents = two_drones(controls="angles"), two_drones()
    assert isinstance(angles, DroneAngleGame) and isinstance(tangents, DroneAvoidanceGame)
    x, lam = (jnp.asarray(a) for a in _random_points(64, seed=1))
    u_t = np.asarray(_controls(tangents, x, lam))
    u_a = np.asarray(_controls(angles, x, lam))
    np.testing.assert_allclose(tangents.angles(u_t), u_a, rtol=0, atol=1e-13)

    @jax.jit
    def field(game, x, lam, u):  # the PMP vector field at the law's controls
        dx = jax.vmap(game.dynamics)(x, u)
        dlam = jax.vmap(nash_jax.costate_dynamics, in_axes=(None, 0, 0, 0))(game, x, lam, u)
        return dx, dlam, jax.vmap(game.running_loss)(x, u)

    for a, b in zip(field(angles, x, lam, u_a), field(tangents, x, lam, u_t)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize(
    "overrides, field",
    [
        (dict(T=0.0), "T"), (dict(g=-1.0), "g"), (dict(beta=-1.0), "beta"),
        (dict(gamma=-0.5), "gamma"), (dict(threshold=-0.1), "threshold"),
        (dict(angle_weight=0.0), "angle_weight"), (dict(angle_bound=1.6), "angle_bound"),
        (dict(angle_bound=0.0), "angle_bound"), (dict(tau_min=12.0), "tau_min"),
        (dict(alpha=np.nan), "alpha"), (dict(R=[5.0, 5.0]), "R"), (dict(speed=1.0), "speed"),
        (dict(controls="radians"), "controls"),
    ],
)  # fmt: skip
def test_invalid_parameter_raises_naming_it(overrides, field) -> None:
    with pytest.raises(ValueError, match=field):
        two_drones(**overrides)


def test_defaults_are_the_authors() -> None:
    game = two_drones()
    assert game.control_dim == 6 and game.player_controls == ((0, 1, 2), (3, 4, 5))
    np.testing.assert_allclose(game.control_upper, [np.tan(0.05), np.tan(0.05), 11.81] * 2)
    np.testing.assert_allclose(two_drones(controls="angles").control_lower, [-0.05, -0.05, 7.81] * 2)
    assert float(game.horizon) == 4.0 and float(game.beta) == 1e4 and float(game.threshold) == 0.9
    lo, hi = game.initial_state_box()
    np.testing.assert_array_equal(lo[:6], [0, 0, -0.1, 2, 2, 0])
    np.testing.assert_array_equal(hi[6:], [1, 1, 0.1, 4, 4, 0.1])
    # the class is constructible from its fields (no custom __init__)
    fields = {f.name: getattr(game, f.name) for f in dataclasses.fields(game)}
    assert isinstance(DroneAvoidanceGame(**fields), DroneAvoidanceGame)


def test_in_collision_is_distance_at_most_threshold() -> None:
    game = two_drones()
    x = np.zeros(12)
    x[[0, 1]] = 2.0  # drone 1 at (2, 2, 0)
    x[[6, 7]] = 3.0  # drone 2 at (5 - 3, 5 - 3, z_2) in drone 1's frame: (2, 2, z_2)
    hit = jax.jit(lambda x: game.in_collision(x))
    for z2, want in [(0.0, True), (0.89, True), (-0.89, True), (0.91, False), (-2.0, False)]:
        x[8] = z2
        assert bool(hit(jnp.asarray(x))) is want, z2
    far = np.zeros(12)  # both at their own start: 5 sqrt(2) apart
    assert not bool(hit(jnp.asarray(far)))
    assert float(game.separation(jnp.asarray(far))) == pytest.approx(5 * np.sqrt(2))
    # at coinciding drones the penalty's gradient is finite
    x[8] = 0.0
    grad = jax.grad(game.collision_penalty)(jnp.asarray(x))
    assert np.all(np.isfinite(grad))


@pytest.fixture(scope="module")
def solved():
    game = two_drones()
    x0 = np.concatenate([nash_jax.latin_hypercube(game, 3, seed=7), AUTHORS_X0[None]])
    return game, x0, nash_jax.solve(game, x0, batch_size=4)  # tests/test_catalogue.py's programs


def test_solve_converges_on_states_of_the_box(solved) -> None:
    game, x0, eq = solved
    assert bool(np.all(eq.converged))
    assert np.all(np.asarray(eq.residual) < 1e-6)
    assert np.all(np.asarray(eq.discretisation_error) < 1e-3)
    u = np.asarray(eq.controls)
    assert np.all(u >= np.asarray(game.control_lower) - 1e-12)
    assert np.all(u <= np.asarray(game.control_upper) + 1e-12)


def test_as_good_as_the_authors_ground_truth(solved) -> None:
    """On the authors' initial state our lowest-sum equilibrium is within 2 % of theirs.
    (Measured: 196.87 against their stored 194.30; their trajectory re-costed under this
    game's losses, thrust from finite differences of vz, gives 195.28. Their BVP
    tolerance was 5e-3 and their penalty gradient float32: the gap is not resolved.)"""
    _, _, eq = solved
    ours = float(np.asarray(eq.values)[-1].sum())
    assert ours <= AUTHORS_COST.sum() * 1.02
