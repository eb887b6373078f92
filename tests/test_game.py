"""`nash_jax.intersection`: SPEC.md defaults, overrides, validation, and the game's functions
(dynamics, losses, collision penalty) checked by hand in numpy."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nash_jax

SPEC = dict(
    R=70.0, L=3.0, W=1.5, b=1e4, gamma=5.0, theta=5.0, alpha=1e-6, vbar=18.0, T=3.0,
    u_min=-5.0, u_max=10.0,
)  # fmt: skip


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-z))


def _s(d, th, p=SPEC):
    """SPEC.md: s(d, th) = sigmoid(gamma (d - R/2 + th W/2)) sigmoid(-gamma (d - (R+W)/2 - L))."""
    g, R, L, W = p["gamma"], p["R"], p["L"], p["W"]
    return _sigmoid(g * (d - R / 2 + th * W / 2)) * _sigmoid(-g * (d - (R + W) / 2 - L))


def _phi_by_hand(x, theta, p=SPEC):
    """phi_i = b s(d_i, theta_i) sum_{j != i} s(d_j, 1) (for two players: SPEC's formula)."""
    d = np.asarray(x, dtype=float)[0::2]
    P = d.size
    theta = np.broadcast_to(np.asarray(theta, dtype=float), (P,))
    return np.array(
        [
            p["b"] * _s(d[i], theta[i], p) * sum(_s(d[j], 1.0, p) for j in range(P) if j != i)
            for i in range(P)
        ]
    )


# ---------------------------------------------------------------------------------------
# Defaults and overrides
# ---------------------------------------------------------------------------------------


def test_defaults_equal_spec() -> None:
    """Every default parameter, shape and dtype is SPEC.md's two-player game."""
    g = nash_jax.intersection()
    assert isinstance(g, nash_jax.IntersectionGame)
    assert g.n_players == 2 and g.state_dim == 4
    assert g.player_states == ((0, 1), (2, 3))
    assert g.control_law == "quadratic"
    for name in ("R", "L", "W", "b", "gamma", "alpha"):
        val = getattr(g, name)
        assert val.shape == () and val.dtype == jnp.float64, name
        assert float(val) == SPEC[name], name
    assert float(g.horizon) == 3.0
    assert g.penalty == "per_player"
    np.testing.assert_array_equal(g.theta, [5.0, 5.0])
    np.testing.assert_array_equal(g.vbar, [SPEC["vbar"]] * 2)
    assert g.vbar.dtype == jnp.float64
    np.testing.assert_array_equal(g.control_lower, [-5.0, -5.0])
    np.testing.assert_array_equal(g.control_upper, [10.0, 10.0])
    for arr in (g.theta, g.control_lower, g.control_upper, g.horizon):
        assert arr.dtype == jnp.float64
    lo, hi = g.collision_zone()
    np.testing.assert_allclose([lo, hi], [34.25, 38.75], rtol=0, atol=1e-12)


def _tiers(guesses):
    """`guess_controls()` as a tuple of (G_k, P) tiers (a single array is one tier)."""
    return tuple(guesses) if isinstance(guesses, (tuple, list)) else (guesses,)


def test_default_guesses_and_state_box_equal_spec() -> None:
    """The guesses are SPEC's seven constant accelerations (each exactly once, over all
    tiers; the game puts the four "one player goes first" guesses, gently (5,-5), (-5,5)
    and hard (10,-5), (-5,10), in the first tier) and X0 = [15,20] x [18,25] per player."""
    from nash_jax._reference._intersection import DEFAULT_GUESSES_7

    g = nash_jax.intersection()
    tiers = _tiers(g.guess_controls())
    assert all(np.ndim(t) == 2 and np.shape(t)[1] == 2 for t in tiers)
    flat = np.concatenate([np.asarray(t) for t in tiers])
    assert flat.shape == (7, 2)
    assert sorted(map(tuple, flat.tolist())) == sorted(DEFAULT_GUESSES_7)
    assert sorted(map(tuple, np.asarray(tiers[0]).tolist())) == [
        (-5.0, 5.0), (-5.0, 10.0), (5.0, -5.0), (10.0, -5.0)
    ]  # fmt: skip
    lo, hi = g.initial_state_box()
    np.testing.assert_array_equal(lo, [15.0, 18.0, 15.0, 18.0])
    np.testing.assert_array_equal(hi, [20.0, 25.0, 20.0, 25.0])


def test_overrides_scalar_and_per_player() -> None:
    """Scalar overrides replace the default; per-player theta and bounds keep their order;
    a scalar theta / bound is broadcast to every player."""
    g = nash_jax.intersection(
        R=80.0, L=4.0, W=2.0, b=50.0, gamma=2.0, alpha=0.1, vbar=[20.0, 17.0], T=2.5,
        theta=[5.0, 1.0], u_min=[-3.0, -4.0], u_max=[4.0, 6.0],
    )  # fmt: skip
    for name, want in dict(R=80.0, L=4.0, W=2.0, b=50.0, gamma=2.0, alpha=0.1).items():
        assert float(getattr(g, name)) == want, name
    assert float(g.horizon) == 2.5
    np.testing.assert_array_equal(g.vbar, [20.0, 17.0])
    np.testing.assert_array_equal(g.theta, [5.0, 1.0])
    np.testing.assert_array_equal(g.control_lower, [-3.0, -4.0])
    np.testing.assert_array_equal(g.control_upper, [4.0, 6.0])

    g2 = nash_jax.intersection(theta=2.0, u_min=-1.0, u_max=1.0, vbar=19.0)
    np.testing.assert_array_equal(g2.theta, [2.0, 2.0])
    np.testing.assert_array_equal(g2.vbar, [19.0, 19.0])
    np.testing.assert_array_equal(g2.control_lower, [-1.0, -1.0])
    np.testing.assert_array_equal(g2.control_upper, [1.0, 1.0])
    # Untouched parameters keep their defaults.
    assert float(g2.R) == 70.0 and float(g2.horizon) == 3.0


def test_zero_penalty_parameters_are_accepted() -> None:
    """b = 0, gamma = 0, theta = 0, L = W = 0 are allowed (>= 0) and give a game."""
    g = nash_jax.intersection(b=0.0, gamma=0.0, theta=0.0, L=0.0, W=0.0)
    np.testing.assert_array_equal(g.collision_penalty(jnp.array([36.0, 20.0, 36.0, 20.0])), [0.0, 0.0])


# ---------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------


def _field(name: str) -> str:
    return re.escape(f"`{name}`")


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        (dict(T=0.0), "T"),
        (dict(T=-1.0), "T"),
        (dict(R=0.0), "R"),
        (dict(R=-70.0), "R"),
        (dict(b=-1.0), "b"),
        (dict(gamma=-5.0), "gamma"),
        (dict(theta=-1.0), "theta"),
        (dict(theta=[5.0, -1.0]), "theta"),
        (dict(L=-3.0), "L"),
        (dict(W=-1.5), "W"),
        (dict(R=float("nan")), "R"),
        (dict(alpha=float("inf")), "alpha"),
        (dict(vbar=-float("inf")), "vbar"),
        (dict(theta=[5.0, float("nan")]), "theta"),
        (dict(u_max=float("nan")), "u_max"),
        (dict(theta=[1.0, 2.0, 3.0]), "theta"),
        (dict(theta=[[5.0, 5.0]]), "theta"),
        (dict(u_min=[-5.0, -5.0, -5.0]), "u_min"),
        (dict(u_max=[[10.0, 10.0]]), "u_max"),
        (dict(u_min=10.0, u_max=10.0), "u_min"),
        (dict(u_min=11.0, u_max=10.0), "u_min"),
        (dict(u_min=[-5.0, 3.0], u_max=[10.0, 2.0]), "u_min"),
        (dict(vbar=[18.0, 18.0, 18.0]), "vbar"),
        (dict(vbar=[18.0, float("nan")]), "vbar"),
        (dict(penalty="both"), "penalty"),
        (dict(penalty=None), "penalty"),
    ],
)
def test_invalid_parameter_raises_naming_the_field(overrides: dict, field: str) -> None:
    """Each inconsistent parameter raises ValueError whose message names that parameter."""
    with pytest.raises(ValueError, match=_field(field)):
        nash_jax.intersection(**overrides)


def test_unknown_keyword_raises_naming_it() -> None:
    """An unknown keyword raises ValueError naming the keyword."""
    with pytest.raises(ValueError, match="unknown.*rho"):
        nash_jax.intersection(rho=1.0)
    with pytest.raises(ValueError, match="horizon"):
        nash_jax.intersection(horizon=3.0)  # the parameter is `T`


@pytest.mark.parametrize("n", [1, 0, -2, 2.0, "2"])
def test_bad_n_players_raises(n) -> None:
    """n_players must be an integer >= 2."""
    with pytest.raises(ValueError, match=_field("n_players")):
        nash_jax.intersection(n_players=n)


# ---------------------------------------------------------------------------------------
# The game's functions, by hand
# ---------------------------------------------------------------------------------------

# The package forms the pairwise sum as `sum_j s_j - s_i`, which cancels to within one
# rounding of s_i ~ 1: phi is accurate to about eps * b = 2e-12 absolutely (its scale is
# b = 1e4), not relatively in its 1e-27 tails (see the tail test below).
_PHI_ATOL = 1e-11

# Positions inside, at the edges of, and outside the collision box [34.25, 38.75].
_PENALTY_POINTS = [
    (36.5, 36.5),
    (34.25, 36.5),
    (38.75, 35.0),
    (33.0, 37.0),
    (36.0, 40.0),
    (31.0, 32.0),
    (36.5, 20.0),
    (41.0, 41.0),
]


@pytest.mark.parametrize("theta", [(5.0, 5.0), (5.0, 1.0), (0.0, 3.0)])
def test_collision_penalty_matches_spec_formula(theta) -> None:
    """phi_i(x) = b s(d_i, theta_i) s(d_-i, 1), by hand in numpy, at points around the box;
    velocities do not enter."""
    g = nash_jax.intersection(theta=list(theta))
    for d1, d2 in _PENALTY_POINTS:
        for v1, v2 in ((20.0, 20.0), (-3.0, 40.0)):
            x = np.array([d1, v1, d2, v2])
            np.testing.assert_allclose(
                g.collision_penalty(jnp.asarray(x)), _phi_by_hand(x, theta), rtol=1e-12, atol=_PHI_ATOL
            )
    # At the box centre both factors are ~1 (for theta >= 1: s >= sigmoid(11.25)^2), so
    # both players pay ~b.
    if min(theta) >= 1.0:
        centre = g.collision_penalty(jnp.array([36.5, 0.0, 36.5, 0.0]))
        np.testing.assert_allclose(centre, [1e4, 1e4], rtol=1e-4)


@pytest.mark.parametrize("theta", [(5.0, 5.0), (1.0, 5.0), (1.0, 1.0)])
def test_shared_penalty_is_the_authors_product(theta) -> None:
    """`penalty="shared"`: both players pay b s(d_1, theta_1) s(d_2, theta_2) (the
    authors' code); at theta = (1, 1) it equals the paper's per-player form, elsewhere
    it does not."""
    g = nash_jax.intersection(penalty="shared", theta=list(theta))
    per_player = nash_jax.intersection(theta=list(theta))
    for d1, d2 in _PENALTY_POINTS:
        x = np.array([d1, 20.0, d2, 20.0])
        want = SPEC["b"] * _s(d1, theta[0]) * _s(d2, theta[1])
        np.testing.assert_allclose(g.collision_penalty(jnp.asarray(x)), [want, want], rtol=1e-12, atol=_PHI_ATOL)
    x = jnp.array([34.0, 20.0, 36.5, 20.0])  # player 1 at the box edge, where theta acts
    same = np.allclose(g.collision_penalty(x), per_player.collision_penalty(x), rtol=1e-9)
    assert same == (theta == (1.0, 1.0))


def test_shared_penalty_of_three_players_sums_the_pairs() -> None:
    """Three players, shared form: each pays b sum_{i<j} s(d_i, theta_i) s(d_j, theta_j)."""
    theta = (1.0, 5.0, 2.0)
    g = nash_jax.intersection(3, penalty="shared", theta=list(theta))
    d = np.array([35.0, 36.0, 37.5])
    x = jnp.asarray(np.stack([d, np.full(3, 20.0)], axis=1).reshape(-1))
    s = [_s(d[i], theta[i]) for i in range(3)]
    want = SPEC["b"] * (s[0] * s[1] + s[0] * s[2] + s[1] * s[2])
    np.testing.assert_allclose(g.collision_penalty(x), [want] * 3, rtol=1e-12)


def test_continuation_doubles_gamma_from_five_up_to_the_game() -> None:
    """`continuation()`: the same game at gamma = 5, 10, 20 below a target of 40 (nothing
    else changed), none at the paper's gamma = 5 or below."""
    g = nash_jax.intersection(gamma=40.0, theta=[1.0, 5.0], penalty="shared")
    levels = g.continuation()
    assert [float(h.gamma) for h in levels] == [5.0, 10.0, 20.0]
    for h in levels:
        assert h.penalty == "shared"
        np.testing.assert_array_equal(h.theta, g.theta)
        assert float(h.b) == float(g.b)
    assert [float(h.gamma) for h in nash_jax.intersection(gamma=12.0).continuation()] == [5.0, 10.0]
    assert nash_jax.intersection().continuation() == ()
    assert nash_jax.intersection(gamma=2.0).continuation() == ()


def test_games_rebuild_from_their_saved_parameters() -> None:
    """`intersection_from_params` of `game_metadata(...)["params"]` gives the same game
    (penalty form, per-player theta and vbar); metadata without `penalty` (written before
    it existed) rebuild the paper's per-player form."""
    from nash_jax._io import game_metadata
    from nash_jax.games._intersection import intersection_from_params

    g = nash_jax.intersection(penalty="shared", theta=[1.0, 5.0], vbar=[17.0, 19.0], gamma=7.0)
    params = game_metadata(g)["params"]
    h = intersection_from_params(params)
    assert h.penalty == "shared"
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(h)):
        np.testing.assert_array_equal(a, b)
    old = {k: v for k, v in game_metadata(nash_jax.intersection())["params"].items() if k != "penalty"}
    old["vbar"] = 18.0  # saved as a scalar then
    assert intersection_from_params(old).penalty == "per_player"
    np.testing.assert_array_equal(intersection_from_params(old).vbar, [18.0, 18.0])
    with pytest.raises(ValueError, match="incomplete"):
        intersection_from_params({"n_players": 2})


def test_two_player_penalty_is_the_exact_product_in_its_tails() -> None:
    """For two players phi_i = b s(d_i, theta_i) s(d_-i, 1) to full relative precision,
    also where one factor is tiny (player -i far from the box, player i inside it)."""
    g = nash_jax.intersection()
    x = np.array([36.5, 20.0, 20.0, 20.0])
    want = _phi_by_hand(x, (5.0, 5.0))
    assert want[0] > 1e-28
    np.testing.assert_allclose(g.collision_penalty(jnp.asarray(x)), want, rtol=1e-10)


def test_collision_penalty_vanishes_far_from_the_box() -> None:
    """Far before or after the box (or with either player far away) phi is ~0."""
    g = nash_jax.intersection()
    for d1, d2 in [(0.0, 0.0), (15.0, 20.0), (100.0, 36.5), (36.5, 100.0), (36.5, 15.0), (60.0, 60.0)]:
        phi = np.asarray(g.collision_penalty(jnp.array([d1, 20.0, d2, 20.0])))
        assert np.all(phi >= 0.0)
        assert np.all(phi < 1e-20), (d1, d2, phi)


def test_dynamics_and_losses_by_hand() -> None:
    """f(x,u) = (v1,u1,v2,u2); l_i = u_i^2 + phi_i; g_i = -alpha d_i + (v_i - vbar)^2."""
    g = nash_jax.intersection(theta=[5.0, 1.0], alpha=0.5, vbar=17.0)
    x = np.array([35.0, 21.0, 36.0, 19.0])
    u = np.array([3.0, -4.0])
    np.testing.assert_array_equal(g.dynamics(jnp.asarray(x), jnp.asarray(u)), [21.0, 3.0, 19.0, -4.0])
    p = {**SPEC, "alpha": 0.5, "vbar": 17.0}
    phi = _phi_by_hand(x, (5.0, 1.0), p)
    np.testing.assert_allclose(g.running_loss(jnp.asarray(x), jnp.asarray(u)), u**2 + phi, rtol=1e-12)
    np.testing.assert_allclose(
        g.terminal_loss(jnp.asarray(x)),
        [-0.5 * 35.0 + (21.0 - 17.0) ** 2, -0.5 * 36.0 + (19.0 - 17.0) ** 2],
        rtol=1e-14,
    )


def test_three_players_build_and_penalty_is_pairwise() -> None:
    """n_players=3: shapes, per-player theta, and phi_i = b s(d_i, th_i) sum_{j!=i} s(d_j, 1);
    with player 3 far away, players 1 and 2 pay exactly the two-player game's penalty."""
    theta = (5.0, 1.0, 3.0)
    g = nash_jax.intersection(n_players=3, theta=list(theta))
    assert g.n_players == 3 and g.state_dim == 6
    assert g.player_states == ((0, 1), (2, 3), (4, 5))
    assert g.control_lower.shape == (3,) and g.theta.shape == (3,)
    x = jnp.array([36.0, 20.0, 35.0, 19.0, 37.5, 22.0])
    u = jnp.array([1.0, -2.0, 3.0])
    np.testing.assert_array_equal(g.dynamics(x, u), [20.0, 1.0, 19.0, -2.0, 22.0, 3.0])
    np.testing.assert_allclose(g.collision_penalty(x), _phi_by_hand(np.asarray(x), theta), rtol=1e-12)
    # The penalty is pairwise: a third player in the box adds its pair term to each.
    phi = np.asarray(g.collision_penalty(x))
    assert np.all(phi > 1.5e4)  # each player overlaps two others, each pair ~b
    far3 = x.at[4].set(0.0)
    g2 = nash_jax.intersection(theta=list(theta[:2]))
    np.testing.assert_allclose(g.collision_penalty(far3)[:2], g2.collision_penalty(far3[:4]), rtol=1e-12)
    guesses = np.concatenate([np.asarray(t) for t in _tiers(g.guess_controls())])
    assert guesses.ndim == 2 and guesses.shape[1] == 3 and guesses.shape[0] >= 3
    assert np.all(guesses >= -5.0) and np.all(guesses <= 10.0)
    assert g.terminal_loss(x).shape == (3,)


def test_game_functions_are_jittable_and_vmappable() -> None:
    """The penalty can be jitted and vmapped over a batch with the same result."""
    g = nash_jax.intersection(theta=[5.0, 1.0])
    X = jnp.array([[36.0, 20.0, 35.0, 19.0], [10.0, 20.0, 36.0, 19.0], [34.0, 1.0, 39.0, 2.0]])
    batched = jax.jit(jax.vmap(g.collision_penalty))(X)
    want = np.stack([_phi_by_hand(np.asarray(x), (5.0, 1.0)) for x in X])
    np.testing.assert_allclose(batched, want, rtol=1e-12, atol=_PHI_ATOL)
