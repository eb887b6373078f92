"""The uncontrolled-intersection game of the paper (SPEC.md), for two or more players."""

import itertools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._game import AbstractCollisionGame
from .._x64 import enable_x64


def _zone_factor(d, theta, gamma, R, L, W):
    """`s(d, theta) = sigmoid(gamma (d - R/2 + theta W/2)) sigmoid(-gamma (d - (R+W)/2 - L))`."""
    return jax.nn.sigmoid(gamma * (d - R / 2 + theta * W / 2)) * jax.nn.sigmoid(
        -gamma * (d - (R + W) / 2 - L)
    )


class IntersectionGame(AbstractCollisionGame):
    """Players on roads that cross at one intersection; state `(d_1, v_1, d_2, v_2, ...)`.

    Dynamics `d_i' = v_i`, `v_i' = u_i`. Losses `l_i = u_i^2 + phi_i(x)` with a softened
    collision penalty `phi_i` and `g_i = -alpha d_i(T) + (v_i(T) - vbar_i)^2`. Two forms of
    the penalty (`penalty`):

    - `"per_player"` (the paper's text): `phi_i = b s(d_i, theta_i) sum_{j != i} s(d_j, 1)`
      (pairwise; for two players exactly the paper's `b s(d_i, theta_i) s(d_-i, 1)`);
    - `"shared"` (the authors' released code and datasets): every player pays the same
      `phi = b sum_{i < j} s(d_i, theta_i) s(d_j, theta_j)` (for two players
      `b s(d_1, theta_1) s(d_2, theta_2)`).

    The two agree for `theta = 1`. Build it with `nash_jax.intersection`, which validates
    the parameters.
    """

    n_players: int = eqx.field(static=True)
    state_dim: int = eqx.field(static=True)
    player_states: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    horizon: Float[Array, ""]
    control_lower: Float[Array, " players"]
    control_upper: Float[Array, " players"]
    R: Float[Array, ""]
    L: Float[Array, ""]
    W: Float[Array, ""]
    b: Float[Array, ""]
    gamma: Float[Array, ""]
    theta: Float[Array, " players"]
    alpha: Float[Array, ""]
    vbar: Float[Array, " players"]
    penalty: str = eqx.field(static=True, default="per_player")
    control_law: ClassVar[str] = "quadratic"

    def dynamics(self, x, u):
        v = x[1::2]
        return jnp.stack([v, u], axis=-1).reshape(-1)

    def collision_penalty(self, x: Float[Array, " state"]) -> Float[Array, " players"]:
        """`phi_i(x)` for every player."""
        d = x[0::2]
        P = self.n_players
        own = _zone_factor(d, self.theta, self.gamma, self.R, self.L, self.W)
        if self.penalty == "shared":
            pairs = sum(own[i] * own[j] for i in range(P) for j in range(i + 1, P))
            return jnp.full(P, self.b * pairs)
        other = _zone_factor(d, 1.0, self.gamma, self.R, self.L, self.W)
        # sum over the other players, term by term (a total minus own term would cancel
        # in the penalty's far tails)
        others = jnp.stack([sum(other[j] for j in range(P) if j != i) for i in range(P)])
        return self.b * own * others

    def running_loss(self, x, u):
        return u**2 + self.collision_penalty(x)

    def terminal_loss(self, x):
        d, v = x[0::2], x[1::2]
        return -self.alpha * d + (v - self.vbar) ** 2

    def collision_zone(self) -> tuple[Float[Array, ""], Float[Array, ""]]:
        """The box `[R/2 - W/2, R/2 + W/2 + L]` each position must be in for a collision."""
        return self.R / 2 - self.W / 2, self.R / 2 + self.W / 2 + self.L

    def in_collision(self, x):
        """At least two players' positions `d_i` in `collision_zone()` (SPEC.md)."""
        lo, hi = self.collision_zone()
        d = x[jnp.asarray([ps[0] for ps in self.player_states])]
        return jnp.sum((d >= lo) & (d <= hi)) >= 2

    def guess_controls(self):
        dtype = self.horizon.dtype
        if self.n_players == 2:
            # SPEC.md's seven constant-acceleration guesses, in two tiers. The first: each
            # player going first, gently and hard ((5, -5), (-5, 5), (10, -5), (-5, 10));
            # the other three (both cruise, both speed up, both slow down) run only for
            # the states where none of those converged. The gentle and the hard pass of
            # the same order often land in different equilibria, and either can be the
            # lower: with the gentle pair alone as the first tier, `solve` kept a higher
            # equilibrium than the paper authors' own search on states of their released
            # variants (shared penalty, theta (1, 5) and (5, 1)) where the hard pass finds
            # it (docs/SOLVER.md, "The search"; measured on the robustness catalogue and
            # those files).
            first = jnp.asarray([(5, -5), (-5, 5), (10, -5), (-5, 10)], dtype=dtype)
            rest = jnp.asarray([(0, 0), (5, 5), (-5, -5)], dtype=dtype)
            return first, rest
        # One tier: everyone cruises; for each player, it brakes while the others speed
        # up, it speeds up while the others brake, it brakes while the others cruise, it
        # speeds up hard while the others cruise; and each passing order of the first
        # and the last (the first speeding up hard, the last braking, those between
        # speeding up gently): 1 + 4P + P(P - 1) guesses. With three or more players the
        # soft pairwise penalty lets two of them share the box, so a state has many more
        # equilibria than with two (several of each passing order), and the tier-by-tier
        # split of the two-player game (the second family only where none of the first
        # converged) missed the lowest one on many states of the box where one tier
        # finds most of them. The first three families alone (2P + 1 guesses) missed the
        # lowest equilibrium of an exhaustive grid of constant controls on several times
        # as many 3-player states as all of them (docs/BENCHMARKS.md, "The 3-player
        # intersection's guesses"); `solve`'s improvement pass
        # (`SolverOptions.improvement_neighbours`, off by default) carries the lower
        # branches found next door to the others.
        P = self.n_players
        rows = [np.zeros(P)] + [
            np.where(np.arange(P) == i, own, others)
            for others, own in ((5.0, -5.0), (-5.0, 5.0), (0.0, -5.0), (0.0, 10.0))
            for i in range(P)
        ]
        speeds = (10.0,) + (5.0,) * (P - 2) + (-5.0,)
        rows += [np.asarray(order) for order in sorted(set(itertools.permutations(speeds)))]
        rows = jnp.asarray(np.stack(rows))
        return (jnp.clip(rows, self.control_lower, self.control_upper).astype(dtype),)

    def continuation(self):
        """The same game at the penalty sharpnesses `gamma = 5, 10, 20, ...` below its own
        (each twice the last), or `()` for `gamma <= 5` (`CONTINUATION_GAMMA`).

        The paper chose `gamma = 5` "to enable BVP convergence": sharper penalties steepen
        the co-state jumps at the collision box until Newton from constant controls
        rarely converges (docs/SOLVER.md, "The search"), while the equilibria move
        continuously with `gamma`. A traced `gamma` gives `()`.
        """
        if isinstance(self.gamma, jax.core.Tracer):
            return ()
        target = float(np.asarray(self.gamma))
        gammas = []
        g = CONTINUATION_GAMMA
        while g < target * (1 - 1e-12):
            gammas.append(g)
            g *= CONTINUATION_RATIO
        return tuple(
            eqx.tree_at(lambda game: game.gamma, self, jnp.asarray(g, self.gamma.dtype))
            for g in gammas
        )

    def initial_state_box(self):
        lo = jnp.tile(jnp.asarray([15.0, 18.0]), self.n_players)
        hi = jnp.tile(jnp.asarray([20.0, 25.0]), self.n_players)
        return lo, hi


CONTINUATION_GAMMA = 5.0
"""The penalty sharpness `IntersectionGame.continuation` starts from (the paper's)."""

CONTINUATION_RATIO = 2.0
"""The ratio of consecutive penalty sharpnesses of `IntersectionGame.continuation`."""

_DEFAULTS = dict(
    R=70.0, L=3.0, W=1.5, b=1e4, gamma=5.0, theta=5.0, alpha=1e-6, vbar=18.0, T=3.0,
    u_min=-5.0, u_max=10.0,
)  # fmt: skip


def _concrete(name, value):
    """`value` as a numpy array, or `None` when it is traced (validation is skipped)."""
    if isinstance(value, jax.core.Tracer):
        return None
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"intersection: `{name}` must be finite, got {value!r}")
    return arr


PENALTIES = ("per_player", "shared")
"""The forms of `IntersectionGame.penalty`."""


def intersection(
    n_players: int = 2, *, penalty: str = "per_player", **overrides
) -> IntersectionGame:
    """The paper's uncontrolled-intersection game with SPEC.md's values as defaults.

    **Arguments:**
    - `n_players`: number of players (>= 2), each on its own road through the intersection.
    - `penalty`: `"per_player"` (the paper's `phi_i = b s(d_i, theta_i) s(d_-i, 1)`) or
      `"shared"` (the authors' code: `phi_1 = phi_2 = b s(d_1, theta_1) s(d_2, theta_2)`);
      see `IntersectionGame`.
    - `**overrides`: any of `R` (road length, m, > 0), `L` (car length, m, >= 0), `W`
      (car width, m, >= 0), `b` (penalty height, >= 0), `gamma` (penalty sharpness, >= 0),
      `theta` (safety-buffer factor, scalar or one per player, >= 0), `alpha` (reward per
      metre travelled), `vbar` (target terminal speed, m/s, scalar or one per player), `T`
      (horizon, s, > 0), `u_min`, `u_max` (acceleration bounds, scalar or one per player,
      `u_min < u_max`). Every value must be finite.

    **Returns:** an `IntersectionGame`.

    **Raises:** `ValueError` naming the field for an unknown or inconsistent parameter.
    """
    if not isinstance(n_players, int) or n_players < 2:
        raise ValueError(f"intersection: `n_players` must be an integer >= 2, got {n_players!r}")
    if penalty not in PENALTIES:
        raise ValueError(f"intersection: `penalty` must be one of {PENALTIES}, got {penalty!r}")
    unknown = set(overrides) - set(_DEFAULTS)
    if unknown:
        raise ValueError(
            f"intersection: unknown parameter(s) {sorted(unknown)}; accepted: {sorted(_DEFAULTS)}"
        )
    p = {**_DEFAULTS, **overrides}
    checks = {
        "R": (lambda a: a > 0, "> 0"),
        "L": (lambda a: a >= 0, ">= 0"),
        "W": (lambda a: a >= 0, ">= 0"),
        "b": (lambda a: a >= 0, ">= 0"),
        "gamma": (lambda a: a >= 0, ">= 0"),
        "theta": (lambda a: a >= 0, ">= 0"),
        "T": (lambda a: a > 0, "> 0"),
    }
    concrete = {name: _concrete(name, value) for name, value in p.items()}
    for name, (ok, accepted) in checks.items():
        arr = concrete[name]
        if arr is not None and not np.all(ok(arr)):
            raise ValueError(f"intersection: `{name}` must be {accepted}, got {p[name]!r}")
    for name in ("theta", "vbar", "u_min", "u_max"):
        arr = concrete[name]
        if arr is not None and arr.shape not in ((), (n_players,)):
            raise ValueError(
                f"intersection: `{name}` must be a scalar or have shape ({n_players},), "
                f"got shape {arr.shape}"
            )
    lo, hi = concrete["u_min"], concrete["u_max"]
    if lo is not None and hi is not None and not np.all(lo < hi):
        raise ValueError(
            f"intersection: `u_min` must be < `u_max`, got u_min={p['u_min']!r}, "
            f"u_max={p['u_max']!r}"
        )
    enable_x64()
    dtype = jnp.float64

    def scalar(name):
        return jnp.asarray(p[name], dtype=dtype)

    def per_player(name):
        return jnp.broadcast_to(jnp.asarray(p[name], dtype=dtype), (n_players,))

    return IntersectionGame(
        n_players=n_players,
        state_dim=2 * n_players,
        player_states=tuple((2 * i, 2 * i + 1) for i in range(n_players)),
        horizon=scalar("T"),
        control_lower=per_player("u_min"),
        control_upper=per_player("u_max"),
        R=scalar("R"),
        L=scalar("L"),
        W=scalar("W"),
        b=scalar("b"),
        gamma=scalar("gamma"),
        theta=per_player("theta"),
        alpha=scalar("alpha"),
        vbar=per_player("vbar"),
        penalty=penalty,
    )


def intersection_from_params(params: dict) -> IntersectionGame:
    """The `IntersectionGame` whose fields `nash_jax._io.game_metadata` saved as `params`
    (metadata written before `penalty` existed rebuild the paper's per-player form).

    **Raises:** `ValueError` for missing or invalid parameters.
    """
    try:
        return intersection(
            int(params["n_players"]), penalty=params.get("penalty", "per_player"),
            R=params["R"], L=params["L"], W=params["W"], b=params["b"],
            gamma=params["gamma"], theta=params["theta"], alpha=params["alpha"],
            vbar=params["vbar"], T=params["horizon"], u_min=params["control_lower"],
            u_max=params["control_upper"],
        )  # fmt: skip
    except (KeyError, TypeError) as e:
        raise ValueError(f"intersection: saved game parameters are incomplete ({e!r})") from None


