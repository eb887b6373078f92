"""Two drones crossing paths in 3-D: the collision-avoidance game of the Value_Appro_Game
authors (dayanbatuofu/Value_Appro_Game, `Two_drone_collision_avoidance`)."""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._game import AbstractCollisionGame
from .._x64 import enable_x64


class AbstractDroneGame(AbstractCollisionGame):
    """Two quadrotors, each flying from its corner of a square towards the other's, who
    pay for control effort, for ending away from rest and for coming close to each other.

    State `x = (x_1, y_1, z_1, vx_1, vy_1, vz_1, x_2, ..., vz_2)`: each drone in its own
    frame (both fly towards `+x`, `+y`); drone 2's frame is drone 1's turned by half a
    turn about the vertical through `(R/2, R/2)`, so drone 2 is at `(R - x_2, R - y_2, z_2)`
    in drone 1's frame. Drone `i` steers with pitch, roll and thrust
    `(theta_i, phi_i, tau_i)`, `|theta_i|, |phi_i| <= angle_bound`,
    `tau_min <= tau_i <= tau_max`:

        pos_i' = v_i,  v_i' = (g tan(theta_i), -g tan(phi_i), tau_i - g),
        l_i = (tau_i - g)^2 + w (tan^2 theta_i + tan^2 phi_i)
              + beta sigmoid(-gamma (d - threshold)),
        g_i = -alpha (x_i + y_i) + z_i^2 + |v_i|^2,

    with `d` the distance between the drones (both pay the same penalty). Drone `i` owns
    the control entries `3 i .. 3 i + 2`. The two final classes differ only in what those
    entries are: the angles themselves (`DroneAngleGame`, the authors' variables) or their
    tangents (`DroneAvoidanceGame`); `tan` is increasing on the box, so the two games have
    the same equilibria and values.
    """

    n_players: eqx.AbstractVar[int]
    state_dim: eqx.AbstractVar[int]
    player_states: eqx.AbstractVar[tuple[tuple[int, ...], ...]]
    horizon: eqx.AbstractVar[Float[Array, ""]]
    control_lower: eqx.AbstractVar[Float[Array, " controls"]]
    control_upper: eqx.AbstractVar[Float[Array, " controls"]]
    g: eqx.AbstractVar[Float[Array, ""]]
    beta: eqx.AbstractVar[Float[Array, ""]]
    gamma: eqx.AbstractVar[Float[Array, ""]]
    threshold: eqx.AbstractVar[Float[Array, ""]]
    alpha: eqx.AbstractVar[Float[Array, ""]]
    R: eqx.AbstractVar[Float[Array, ""]]
    angle_weight: eqx.AbstractVar[Float[Array, ""]]

    def tangents(self, c: Float[Array, " 3"]) -> Float[Array, " 2"]:
        """`(tan theta_i, tan phi_i)` of one drone's control entries `c`."""
        raise NotImplementedError

    @property
    def player_controls(self) -> tuple[tuple[int, ...], ...]:
        """Drone `i` owns entries `3 i, 3 i + 1, 3 i + 2` (pitch, roll, thrust)."""
        return ((0, 1, 2), (3, 4, 5))

    def dynamics(self, x, u):
        def one(s, c):
            t = self.tangents(c)
            acc = jnp.stack([self.g * t[0], -self.g * t[1], c[2] - self.g])
            return jnp.concatenate([s[3:6], acc])

        return jnp.concatenate([one(x[:6], u[:3]), one(x[6:], u[3:])])

    def separation(self, x: Float[Array, " state"]) -> Float[Array, ""]:
        """The distance `d` between the two drones (drone 2 at `(R - x_2, R - y_2, z_2)`
        in drone 1's frame)."""
        diff = jnp.stack([self.R - x[6] - x[0], self.R - x[7] - x[1], x[8] - x[2]])
        sq = jnp.sum(diff**2)
        # the norm's gradient is undefined where the drones coincide: 0 there, not NaN
        positive = sq > 0
        return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)

    def collision_penalty(self, x: Float[Array, " state"]) -> Float[Array, ""]:
        """The penalty `beta sigmoid(-gamma (d - threshold))` both drones pay."""
        return self.beta * jax.nn.sigmoid(-self.gamma * (self.separation(x) - self.threshold))

    def running_loss(self, x, u):
        def effort(c):
            t = self.tangents(c)
            return (c[2] - self.g) ** 2 + self.angle_weight * jnp.sum(t**2)

        return jnp.stack([effort(u[:3]), effort(u[3:])]) + self.collision_penalty(x)

    def terminal_loss(self, x):
        def one(s):
            return -self.alpha * (s[0] + s[1]) + s[2] ** 2 + jnp.sum(s[3:6] ** 2)

        return jnp.stack([one(x[:6]), one(x[6:])])

    def in_collision(self, x):
        """The drones at most `threshold` apart (`d <= threshold`): the authors' count of
        collisions (`pointInRect` in their `validation_scripts/trajectory_with_value_*.py`,
        with their threshold 0.9), where the penalty is at half its height."""
        return self.separation(x) <= self.threshold

    def guess_controls(self):
        # One drone climbing and the other descending at full thrust, either way round,
        # both pitched and rolled against their motion (slowing down: the terminal loss
        # wants them at rest) or level; then, only for the states none of those solved,
        # both hovering slowed down, both climbing, both descending. On Latin-hypercube
        # states of X0 the first tier found the lowest-sum equilibrium of all seven on
        # every state; with only its first two rows, on about 80 %. (The authors'
        # four guesses were the thrust pairs, angles at zero.) Newton converged from
        # these at the authors' penalty sharpness, so there is no `continuation()`. The
        # last two rows (pitched only) found the lowest equilibrium on the authors' own
        # initial state, where the others found one 15 % higher.
        lo, hi = self.control_lower, self.control_upper
        slow = jnp.stack([lo[0], hi[1]])  # vx' = g tan(theta) < 0, vy' = -g tan(phi) < 0
        level = jnp.zeros(2, lo.dtype)
        up, down, hover = hi[2], lo[2], jnp.clip(self.g, lo[2], hi[2])

        def row(a1, t1, a2, t2):
            return jnp.concatenate([a1, t1[None], a2, t2[None]])

        pitch = jnp.stack([lo[0], jnp.zeros((), lo.dtype)])  # slowing in x only
        first = jnp.stack([
            row(slow, up, slow, down),
            row(slow, down, slow, up),
            row(level, up, level, down),
            row(level, down, level, up),
            row(pitch, up, pitch, down),
            row(pitch, down, pitch, up),
        ])  # fmt: skip
        rest = jnp.stack([
            row(slow, hover, slow, hover),
            row(slow, up, slow, up),
            row(slow, down, slow, down),
        ])  # fmt: skip
        clip = lambda u: jnp.clip(u, lo, hi).astype(self.horizon.dtype)  # noqa: E731
        return clip(first), clip(rest)

    def initial_state_box(self):
        """The authors' X0 (`X0_lb`, `X0_ub` of their `problem_def_drone_avoidance.py`),
        the same for both drones in their own frames: `x, y in [0, 1]`, `z in [-0.1, 0.1]`,
        `vx, vy in [2, 4]`, `vz in [0, 0.1]`."""
        lo = jnp.tile(jnp.asarray([0.0, 0.0, -0.1, 2.0, 2.0, 0.0]), 2)
        hi = jnp.tile(jnp.asarray([1.0, 1.0, 0.1, 4.0, 4.0, 0.1]), 2)
        return lo, hi


class DroneAvoidanceGame(AbstractDroneGame):
    """`AbstractDroneGame` with the tangents of the angles as controls:
    `u_i = (tan theta_i, tan phi_i, tau_i)` in `[-tan a, tan a]^2 x [tau_min, tau_max]`.

    The dynamics are then control-affine and every loss a sum of concave-quadratic terms
    per entry (`100 t^2`, `(tau - g)^2`), so `control_law = "quadratic"`: the clipped
    maximiser is exact in closed form, `tan theta_i = clip(g lambda_i[vx_i] / (2 w))`,
    `tan phi_i = clip(-g lambda_i[vy_i] / (2 w))`, `tau_i = clip(g + lambda_i[vz_i] / 2)`.
    Same equilibria and values as `DroneAngleGame` (`tan` is a monotone bijection of the
    angle box), at a fraction of its cost in `solve` (one derivative of the Hamiltonians
    per control-law evaluation instead of projected Newton's iterations of second
    derivatives); `angles(u)` gives the authors' variables back.
    """

    n_players: int = eqx.field(static=True)
    state_dim: int = eqx.field(static=True)
    player_states: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    horizon: Float[Array, ""]
    control_lower: Float[Array, " controls"]
    control_upper: Float[Array, " controls"]
    g: Float[Array, ""]
    beta: Float[Array, ""]
    gamma: Float[Array, ""]
    threshold: Float[Array, ""]
    alpha: Float[Array, ""]
    R: Float[Array, ""]
    angle_weight: Float[Array, ""]
    control_law: ClassVar[str] = "quadratic"

    def tangents(self, c):
        return c[:2]

    def angles(self, u: Float[Array, "... controls"]) -> Float[Array, "... controls"]:
        """Controls `u` as `(theta_1, phi_1, tau_1, theta_2, phi_2, tau_2)`: `arctan` of
        the tangent entries."""
        u = jnp.asarray(u)
        tangent = jnp.asarray([True, True, False, True, True, False])
        return jnp.where(tangent, jnp.arctan(u), u)


class DroneAngleGame(AbstractDroneGame):
    """`AbstractDroneGame` with the authors' control variables, the angles:
    `u_i = (theta_i, phi_i, tau_i)` in `[-a, a]^2 x [tau_min, tau_max]`.

    The dynamics are nonlinear in the angles (`tan`), so `control_law = "projected"`.
    Each `H_i` separates into one term per own entry; in `tan theta_i` that term is a
    concave quadratic, so it is unimodal in `theta_i` with the maximiser
    `arctan(g lambda_i[vx_i] / (2 w))` clipped to the box (likewise `phi_i`; `tau_i` is
    quadratic), and projected Newton from the box centre reaches it. It is concave in
    `theta_i` only where `2 tan theta (g lambda - 2 w tan theta) < 2 w sec^2 theta`; where
    not, the gradient points to the bound the maximiser is at, and the entrywise fallback
    step goes there. Slower in `solve` than `DroneAvoidanceGame`, which has the same
    equilibria; `tests/test_drones.py` checks the two control laws against each other and
    brute force.
    """

    n_players: int = eqx.field(static=True)
    state_dim: int = eqx.field(static=True)
    player_states: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    horizon: Float[Array, ""]
    control_lower: Float[Array, " controls"]
    control_upper: Float[Array, " controls"]
    g: Float[Array, ""]
    beta: Float[Array, ""]
    gamma: Float[Array, ""]
    threshold: Float[Array, ""]
    alpha: Float[Array, ""]
    R: Float[Array, ""]
    angle_weight: Float[Array, ""]
    control_law: ClassVar[str] = "projected"

    def tangents(self, c):
        return jnp.tan(c[:2])


_DEFAULTS = dict(
    T=4.0, g=9.81, beta=1e4, gamma=5.0, threshold=0.9, alpha=1e-6, R=5.0,
    angle_weight=100.0, angle_bound=0.05, tau_min=7.81, tau_max=11.81,
)  # fmt: skip
"""The authors' values (`setup_problem` of `problem_def_drone_avoidance.py`, identical in
their `BVP_generation` and `Two_drone_collision_avoidance` copies): horizon `t1 = 4`
(`config_NN.t1 = 3` in the same file is the network's, not the BVP's; their ground
truth runs on `[0, 4]`), gravity, `beta`, the sigmoid's factor 5 and `threshold`,
`alpha`, the road length `R1 = R2 = 5` that places drone 2, the weight 100 on `tan^2` of
each angle, and the clipping bounds of `Theta_star`/`Phi_star` (0.05) and `Thrust_star`
(`g -+ 2`)."""

CONTROLS = ("tangents", "angles")
"""The control variables of `two_drones`: `DroneAvoidanceGame`, `DroneAngleGame`."""


def _concrete(name, value):
    """`value` as a numpy array, or `None` when it is traced (validation is skipped)."""
    if isinstance(value, jax.core.Tracer):
        return None
    arr = np.asarray(value, dtype=float)
    if arr.shape != ():
        raise ValueError(f"two_drones: `{name}` must be a scalar, got shape {arr.shape}")
    if not np.isfinite(arr):
        raise ValueError(f"two_drones: `{name}` must be finite, got {value!r}")
    return arr


def two_drones(*, controls: str = "tangents", **overrides) -> AbstractDroneGame:
    """The authors' two-drone collision-avoidance game, with their values as defaults.

    **Arguments:**
    - `controls`: `"tangents"` (a `DroneAvoidanceGame`: controls `tan theta_i`,
      `tan phi_i`, `tau_i`, the exact closed-form control law; the one to solve) or
      `"angles"` (a `DroneAngleGame`: the authors' `theta_i`, `phi_i`, `tau_i`, projected
      Newton's control law). Same equilibria and values.
    - `**overrides`: any of `T` (horizon, s, > 0), `g` (gravity, m/s^2, > 0), `beta`
      (penalty height, >= 0), `gamma` (penalty sharpness, 1/m, >= 0), `threshold`
      (collision distance, m, >= 0), `alpha` (reward per metre travelled), `R` (the offset
      of drone 2's frame, m), `angle_weight` (weight `w` of `tan^2` of each angle, > 0),
      `angle_bound` (pitch and roll bound `a`, rad, in `(0, pi/2)`), `tau_min`, `tau_max`
      (thrust bounds, m/s^2, `tau_min < tau_max`). Every value is a finite scalar.

    **Returns:** a `DroneAvoidanceGame` or `DroneAngleGame`.

    **Raises:** `ValueError` naming the parameter for an unknown or out-of-range value.
    """
    if controls not in CONTROLS:
        raise ValueError(f"two_drones: `controls` must be one of {CONTROLS}, got {controls!r}")
    unknown = set(overrides) - set(_DEFAULTS)
    if unknown:
        raise ValueError(
            f"two_drones: unknown parameter(s) {sorted(unknown)}; accepted: {sorted(_DEFAULTS)}"
        )
    p = {**_DEFAULTS, **overrides}
    checks = {
        "T": (lambda a: a > 0, "> 0"),
        "g": (lambda a: a > 0, "> 0"),
        "beta": (lambda a: a >= 0, ">= 0"),
        "gamma": (lambda a: a >= 0, ">= 0"),
        "threshold": (lambda a: a >= 0, ">= 0"),
        "angle_weight": (lambda a: a > 0, "> 0"),
        "angle_bound": (lambda a: 0 < a < np.pi / 2, "in (0, pi/2)"),
    }
    concrete = {name: _concrete(name, value) for name, value in p.items()}
    for name, (ok, accepted) in checks.items():
        arr = concrete[name]
        if arr is not None and not ok(arr):
            raise ValueError(f"two_drones: `{name}` must be {accepted}, got {p[name]!r}")
    lo, hi = concrete["tau_min"], concrete["tau_max"]
    if lo is not None and hi is not None and not lo < hi:
        raise ValueError(
            f"two_drones: `tau_min` must be < `tau_max`, got tau_min={p['tau_min']!r}, "
            f"tau_max={p['tau_max']!r}"
        )
    enable_x64()
    dtype = jnp.float64

    def scalar(name):
        return jnp.asarray(p[name], dtype=dtype)

    a = scalar("angle_bound")
    if controls == "tangents":
        a = jnp.tan(a)
    lower = jnp.stack([-a, -a, scalar("tau_min")])
    upper = jnp.stack([a, a, scalar("tau_max")])
    cls = DroneAvoidanceGame if controls == "tangents" else DroneAngleGame
    return cls(
        n_players=2,
        state_dim=12,
        player_states=(tuple(range(6)), tuple(range(6, 12))),
        horizon=scalar("T"),
        control_lower=jnp.tile(lower, 2),
        control_upper=jnp.tile(upper, 2),
        g=scalar("g"),
        beta=scalar("beta"),
        gamma=scalar("gamma"),
        threshold=scalar("threshold"),
        alpha=scalar("alpha"),
        R=scalar("R"),
        angle_weight=scalar("angle_weight"),
    )
