"""nash_jax: batched, differentiable open-loop Nash equilibria of differential games.

Float64: the BVP entry points (`intersection`, `solve`) switch JAX to float64
(`jax_enable_x64`) when called; arrays made before that keep their dtype.
"""

from ._equilibria import Equilibria as Equilibria
from ._game import AbstractGame as AbstractGame
from ._guesses import constant_control_guess as constant_control_guess
from ._integrate import RK4 as RK4
from ._pmp import (
    costate_dynamics as costate_dynamics,
    equilibrium_controls as equilibrium_controls,
    hamiltonians as hamiltonians,
    pmp_vector_field as pmp_vector_field,
    terminal_costates as terminal_costates,
)
from ._shooting import (
    MultipleShooting as MultipleShooting,
    ShootingNewton as ShootingNewton,
    ShootingUnknowns as ShootingUnknowns,
)
from ._solve import SolverOptions as SolverOptions, solve as solve
from .games._intersection import (
    IntersectionGame as IntersectionGame,
    intersection as intersection,
)

__version__ = "0.1.0"
