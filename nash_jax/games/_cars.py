"""Shared pieces of the two-car games (`LaneChangeGame`, `NarrowRoadGame`): unicycle
dynamics, the distance-sigmoid collision penalty, the guesses, the continuation in the
penalty's sharpness and parameter validation."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._x64 import enable_x64

CAR_STATES = ((0, 1, 2, 3), (4, 5, 6, 7))
"""The state entries of each car: `(x, y, heading, speed)`, position first."""

CAR_CONTROLS = ((0, 1), (2, 3))
"""The control entries of each car: `(steering rate omega, acceleration a)`."""


def unicycle_dynamics(
    x: Float[Array, " 8"], u: Float[Array, " 4"]
) -> Float[Array, " 8"]:
    """Both cars' kinematic unicycles: `x' = v cos(th)`, `y' = v sin(th)`, `th' = omega`,
    `v' = a`, with state `(x, y, th, v)` per car and controls `(omega, a)` per car."""
    cars = x.reshape(2, 4)
    th, v = cars[:, 2], cars[:, 3]
    controls = u.reshape(2, 2)
    return jnp.stack(
        [v * jnp.cos(th), v * jnp.sin(th), controls[:, 0], controls[:, 1]], axis=-1
    ).reshape(-1)


def safe_norm(dx: Float[Array, ""], dy: Float[Array, ""]) -> Float[Array, ""]:
    """`sqrt(dx^2 + dy^2)` with a finite (zero) derivative where both vanish."""
    d2 = dx**2 + dy**2
    positive = d2 > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, d2, 1.0)), 0.0)


def distance_penalty(
    dist: Float[Array, ""], beta, gamma, threshold
) -> Float[Array, ""]:
    """The authors' smoothed collision penalty `beta sigmoid(-gamma (dist - threshold))`."""
    return beta * jax.nn.sigmoid(-gamma * (dist - threshold))


def car_losses(game, u: Float[Array, " 4"], penalty: Float[Array, ""]) -> Float[Array, " 2"]:
    """`l_i = a_i^2 + omega_weight omega_i^2 + penalty`: both cars pay the same penalty."""
    controls = u.reshape(2, 2)
    return controls[:, 1] ** 2 + game.omega_weight * controls[:, 0] ** 2 + penalty


def _rows(game, rows) -> Float[Array, "guesses 4"]:
    """Constant controls `(omega_1, a_1, omega_2, a_2)`, clipped to the game's box."""
    u = jnp.asarray(rows, dtype=game.horizon.dtype)
    return jnp.clip(u, game.control_lower, game.control_upper)


AUTHORS_ACCELERATIONS = ((10.0, -5.0), (-5.0, 10.0), (-5.0, -5.0), (10.0, 10.0))
"""The authors' constant-acceleration starts `(a_1, a_2)` (one car speeds away while the
other brakes, both brake, both speed up), steering rate 0."""

SWERVE_RATES = (0.05, 0.15, 0.3)
"""Constant steering rates (rad/s) of the swerving starts."""


def straight_guesses(game) -> Float[Array, "guesses 4"]:
    """The authors' four constant-acceleration starts, no steering, then both cruising."""
    pairs = AUTHORS_ACCELERATIONS + ((0.0, 0.0),)
    return _rows(game, [(0.0, a1, 0.0, a2) for a1, a2 in pairs])


def swerve_guesses(game, directions=(1.0, -1.0)) -> Float[Array, "guesses 4"]:
    """The cars steering apart at each of `SWERVE_RATES`: car 1 at `+s w`, car 2 at
    `-s w` for each sign `s` in `directions`, each while cruising and while braking
    gently (`a = 0`, `a = -1`)."""
    rows = [
        (s * w, a, -s * w, a)
        for w in SWERVE_RATES
        for a in (0.0, -1.0)
        for s in directions
    ]
    return _rows(game, rows)


def sharpness_continuation(game, start: float, ratio: float) -> tuple:
    """`game` at the penalty sharpnesses `gamma = start, start*ratio, ...` below its own,
    or `()` for `gamma <= start` or a traced `gamma`."""
    if isinstance(game.gamma, jax.core.Tracer):
        return ()
    target = float(np.asarray(game.gamma))
    gammas = []
    g = start
    while g < target * (1 - 1e-12):
        gammas.append(g)
        g *= ratio
    return tuple(
        eqx.tree_at(lambda gm: gm.gamma, game, jnp.asarray(g, game.gamma.dtype))
        for g in gammas
    )


def validate(caller: str, defaults: dict, checks: dict, per_player: tuple, overrides: dict):
    """The parameters `defaults` updated by `overrides`, as numpy arrays (`None` where
    traced), after checking every value is finite, every `checks[name] = (ok, accepted)`
    holds, every name in `per_player` is a scalar or has shape `(2,)`, and each lower
    control bound is below its upper one.

    **Raises:** `ValueError` naming `caller` and the parameter with the accepted range.
    """
    unknown = set(overrides) - set(defaults)
    if unknown:
        raise ValueError(
            f"{caller}: unknown parameter(s) {sorted(unknown)}; accepted: {sorted(defaults)}"
        )
    p = {**defaults, **overrides}
    concrete = {}
    for name, value in p.items():
        if isinstance(value, jax.core.Tracer):
            concrete[name] = None
            continue
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{caller}: `{name}` must be a real number, got {value!r}") from None
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{caller}: `{name}` must be finite, got {value!r}")
        concrete[name] = arr
    for name, arr in concrete.items():
        if arr is None:
            continue
        shapes = ((), (2,)) if name in per_player else ((),)
        if arr.shape not in shapes:
            allowed = "a scalar or have shape (2,)" if name in per_player else "a scalar"
            raise ValueError(f"{caller}: `{name}` must be {allowed}, got shape {arr.shape}")
    for name, (ok, accepted) in checks.items():
        arr = concrete[name]
        if arr is not None and not np.all(ok(arr)):
            raise ValueError(f"{caller}: `{name}` must be {accepted}, got {p[name]!r}")
    for lo_name, hi_name in (("omega_min", "omega_max"), ("a_min", "a_max")):
        lo, hi = concrete[lo_name], concrete[hi_name]
        if lo is not None and hi is not None and not np.all(lo < hi):
            raise ValueError(
                f"{caller}: `{lo_name}` must be < `{hi_name}`, got {lo_name}={p[lo_name]!r}, "
                f"{hi_name}={p[hi_name]!r}"
            )
    return p


def control_bounds(p: dict, dtype) -> tuple[Float[Array, " 4"], Float[Array, " 4"]]:
    """`(omega_1, a_1, omega_2, a_2)` lower and upper bounds from the parameters."""

    def pair(name):
        return jnp.broadcast_to(jnp.asarray(p[name], dtype=dtype), (2,))

    lo = jnp.stack([pair("omega_min"), pair("a_min")], axis=-1).reshape(-1)
    hi = jnp.stack([pair("omega_max"), pair("a_max")], axis=-1).reshape(-1)
    return lo, hi


COMMON_CHECKS = {
    "beta": (lambda a: a >= 0, ">= 0"),
    "gamma": (lambda a: a >= 0, ">= 0"),
    "threshold": (lambda a: a >= 0, ">= 0"),
    "omega_weight": (lambda a: a > 0, "> 0"),
    "T": (lambda a: a > 0, "> 0"),
}
"""Checks shared by both car games' constructors: `(ok, accepted range)` per parameter."""


def build(cls, caller: str, defaults, checks, per_player, overrides, scalars: tuple[str, ...]):
    """A two-car game `cls` from its validated parameters (`validate`): float64 arrays,
    the horizon `T`, the control bounds, the `scalars` named, `vbar` and `y_target` per car."""
    p = validate(caller, defaults, checks, per_player, overrides)
    enable_x64()
    dtype = jnp.float64
    lo, hi = control_bounds(p, dtype)
    pairs = {name: jnp.broadcast_to(jnp.asarray(p[name], dtype=dtype), (2,)) for name in ("vbar", "y_target")}
    return cls(
        n_players=2, state_dim=8, player_states=CAR_STATES, horizon=jnp.asarray(p["T"], dtype=dtype),
        control_lower=lo, control_upper=hi,
        **{name: jnp.asarray(p[name], dtype=dtype) for name in scalars}, **pairs,
    )  # fmt: skip
