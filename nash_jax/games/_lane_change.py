"""The two-car double lane change of Zhang et al.'s value-approximation study (the
authors' `Double_lane_change` code, dayanbatuofu/Value_Appro_Game)."""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._game import AbstractCollisionGame
from . import _cars


class LaneChangeGame(AbstractCollisionGame):
    """Two cars on a two-lane road swap lanes; state `(x_1, y_1, th_1, v_1, x_2, y_2, th_2,
    v_2)`, controls `(omega_1, a_1, omega_2, a_2)` (steering rate and acceleration, car
    `i` owns entries `2i, 2i+1`).

    Unicycle dynamics `x' = v cos th`, `y' = v sin th`, `th' = omega`, `v' = a`. Running
    losses `l_i = a_i^2 + omega_weight omega_i^2 + beta sigmoid(-gamma (d - threshold))`
    with `d` the distance between the cars' centres (both cars pay the same penalty, as
    in the authors' code); terminal losses `g_i = (y_i - y_target_i)^2 + heading_weight
    th_i^2 + (v_i - vbar_i)^2 - alpha x_i`. Every `H_i` is concave quadratic in each own
    control entry with no cross terms (control-affine dynamics), so the control law is
    the clipped closed form. Build it with `lane_change` (this module), which validates the
    parameters.
    """

    n_players: int = eqx.field(static=True)
    state_dim: int = eqx.field(static=True)
    player_states: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    horizon: Float[Array, ""]
    control_lower: Float[Array, " 4"]
    control_upper: Float[Array, " 4"]
    beta: Float[Array, ""]
    gamma: Float[Array, ""]
    threshold: Float[Array, ""]
    omega_weight: Float[Array, ""]
    heading_weight: Float[Array, ""]
    alpha: Float[Array, ""]
    vbar: Float[Array, " 2"]
    y_target: Float[Array, " 2"]
    control_law: ClassVar[str] = "quadratic"

    @property
    def player_controls(self) -> tuple[tuple[int, ...], ...]:
        """Car `i` owns `(omega_i, a_i)`: entries `((0, 1), (2, 3))`."""
        return _cars.CAR_CONTROLS

    def dynamics(self, x, u):
        return _cars.unicycle_dynamics(x, u)

    def distance(self, x: Float[Array, " 8"]) -> Float[Array, ""]:
        """The distance between the cars' centres, `sqrt((x_2-x_1)^2 + (y_2-y_1)^2)`."""
        return _cars.safe_norm(x[4] - x[0], x[5] - x[1])

    def collision_penalty(self, x: Float[Array, " 8"]) -> Float[Array, ""]:
        """`beta sigmoid(-gamma (d - threshold))`, paid by both cars."""
        return _cars.distance_penalty(self.distance(x), self.beta, self.gamma, self.threshold)

    def running_loss(self, x, u):
        return _cars.car_losses(self, u, self.collision_penalty(x))

    def terminal_loss(self, x):
        cars = x.reshape(2, 4)
        return (
            (cars[:, 1] - self.y_target) ** 2
            + self.heading_weight * cars[:, 2] ** 2
            + (cars[:, 3] - self.vbar) ** 2
            - self.alpha * cars[:, 0]
        )

    def in_collision(self, x):
        """The authors' collision test: the cars' centres at most `threshold` apart
        (`trajectory_with_value_*.py` counts a trajectory as colliding where
        `d <= 2.5`); a distance test, not overlapping boxes."""
        return self.distance(x) <= self.threshold

    def guess_controls(self):
        """Two tiers: the authors' constant-acceleration starts without steering (and
        both cruising); then, for the states none of those solved, the cars steering
        towards their target lanes (car 1 up, car 2 down) at a few constant rates."""
        return _cars.straight_guesses(self), _cars.swerve_guesses(self, directions=(1.0,))

    def continuation(self):
        """The same game at the penalty sharpnesses `gamma = 5, 10, 20, ...` below its
        own (each twice the last), or `()` for `gamma <= 5` (`CONTINUATION_GAMMA`, the
        authors' value, at which Newton from the guesses converges directly) or a traced
        `gamma`: a sharper penalty steepens the co-state jumps near `d = threshold`
        until Newton from constant controls rarely converges, while the equilibria move
        continuously with `gamma`."""
        return _cars.sharpness_continuation(self, CONTINUATION_GAMMA, CONTINUATION_RATIO)

    def initial_state_box(self):
        """The authors' `X0_lb`, `X0_ub`: `x in [0, 3]`, `y_1 in [32.25, 33.75]`, `y_2 in
        [36.25, 37.75]`, heading within one degree, speed in `[18, 25]`."""
        deg = jnp.pi / 180
        lo = jnp.asarray([0.0, 32.25, -deg, 18.0, 0.0, 36.25, -deg, 18.0])
        hi = jnp.asarray([3.0, 33.75, deg, 25.0, 3.0, 37.75, deg, 25.0])
        return lo, hi


CONTINUATION_GAMMA = 5.0
"""The penalty sharpness `LaneChangeGame.continuation` starts from."""

CONTINUATION_RATIO = 2.0
"""The ratio of consecutive penalty sharpnesses of `LaneChangeGame.continuation`."""

_DEFAULTS = dict(
    beta=1e4, gamma=5.0, threshold=2.5, omega_weight=100.0, heading_weight=100.0,
    alpha=1e-6, vbar=18.0, y_target=(37.0, 33.0), T=4.0, omega_min=-1.0, omega_max=1.0,
    a_min=-5.0, a_max=10.0,
)  # fmt: skip

_CHECKS = {**_cars.COMMON_CHECKS, "heading_weight": (lambda a: a >= 0, ">= 0")}
_PER_PLAYER = ("vbar", "y_target", "omega_min", "omega_max", "a_min", "a_max")


def lane_change(**overrides) -> LaneChangeGame:
    """The authors' double-lane-change game with their values as defaults
    (`Double_lane_change/examples/vehicle/problem_def_lane_change.py`).

    **Arguments:**
    - `**overrides`: any of `beta` (penalty height, >= 0), `gamma` (penalty sharpness,
      1/m, >= 0), `threshold` (distance the penalty is centred on, m, >= 0),
      `omega_weight` (weight of the squared steering rate, > 0), `heading_weight`
      (terminal weight of the squared heading, >= 0), `alpha` (reward per metre
      travelled), `vbar` (target terminal speed, m/s, scalar or one per car), `y_target`
      (target lateral position, m, scalar or one per car), `T` (horizon, s, > 0),
      `omega_min`, `omega_max` (steering-rate bounds, rad/s), `a_min`, `a_max`
      (acceleration bounds, m/s^2; each bound a scalar or one per car, lower < upper).
      Every value must be finite.

    **Returns:** a `LaneChangeGame`.

    **Raises:** `ValueError` naming the parameter for an unknown or invalid value.
    """
    return _cars.build(LaneChangeGame, "lane_change", _DEFAULTS, _CHECKS, _PER_PLAYER, overrides, ("beta", "gamma", "threshold", "omega_weight", "heading_weight", "alpha"))
