"""The catalogue of games: each a final `AbstractGame` with a validating no-argument
constructor (its default variant), a default box of initial states and guess family.

- `intersection(n_players=2, ...)`: the paper's uncontrolled intersection (scalar
  acceleration per player), with the authors' variants (`penalty`, `theta`, `vbar`).
- `linear_quadratic(n_players=2, ...)`: planar point masses with general-sum quadratic
  losses; its open-loop Nash equilibrium in closed form (`lq_open_loop_nash`).
- `lane_change()`, `narrow_road()`: two cars (position, heading, speed; steering rate and
  acceleration), the same research group's double lane change and narrow road.
- `two_drones()`: two drones in 3-D (six states, three controls each), not control-affine.

`CATALOGUE` maps the names `nash-jax solve --game` takes to the constructors;
`game_from_metadata` rebuilds a saved game.
"""

from ._catalogue import (
    CATALOGUE as CATALOGUE,
    GAME_CLASSES as GAME_CLASSES,
    catalogue_game as catalogue_game,
    game_from_metadata as game_from_metadata,
)
from ._drones import (
    DroneAngleGame as DroneAngleGame,
    DroneAvoidanceGame as DroneAvoidanceGame,
    two_drones as two_drones,
)
from ._intersection import IntersectionGame as IntersectionGame, intersection as intersection
from ._lane_change import LaneChangeGame as LaneChangeGame, lane_change as lane_change
from ._linear_quadratic import (
    LinearQuadraticGame as LinearQuadraticGame,
    linear_quadratic as linear_quadratic,
    lq_open_loop_nash as lq_open_loop_nash,
)
from ._narrow_road import NarrowRoadGame as NarrowRoadGame, narrow_road as narrow_road
