"""nash_jax: batched, differentiable open-loop Nash equilibria of differential games.

Float64: the BVP entry points (the game constructors of `nash_jax.games`, `solve`) switch
JAX to float64 (`jax_enable_x64`) when called; arrays made before that keep their dtype.

XLA:CPU: jaxlib 0.10's YNNPACK reduction fusion runs the small reductions of the
autodiff-derived vector fields several times slower (jax-ml/jax#37465, and a wrong-result bug
in that path, jax-ml/jax#39103). Importing nash_jax before JAX starts its CPU backend adds
`--xla_cpu_experimental_ynn_fusion_type=` to `XLA_FLAGS` to turn that fusion off; set
`NASH_JAX_KEEP_XLA_FLAGS=1` to leave `XLA_FLAGS` alone.

CPU devices: XLA:CPU runs the solver's small per-lane arithmetic on one thread per
device, so importing nash_jax before JAX starts its CPU backend asks for one CPU device
per usable core (`jax_num_cpu_devices`), and `solve` and `learn.closed_loop` split their
batches over them (training stays on one device). Set
`NASH_JAX_CPU_DEVICES=N` to choose the count (`1`: one device, as plain JAX); a count
the user already set (`jax_num_cpu_devices`, or `--xla_force_host_platform_device_count`
in `XLA_FLAGS`) is left alone. Results depend on the count only through roundoff
(docs/SOLVER.md).

Compilation cache: importing nash_jax leaves JAX's persistent compilation cache as it is;
`nash_jax.enable_compilation_cache()` turns it on (the `nash-jax` command line does, in
`~/.cache/nash_jax/jax` unless `NASH_JAX_COMPILATION_CACHE` names another directory or
`off`).
"""

from ._solver._cpu_backend import disable_ynn_fusion as _disable_ynn_fusion
from ._solver._cpu_backend import split_cpu_into_devices as _split_cpu_into_devices

_disable_ynn_fusion()
_split_cpu_into_devices()

from ._solver._compilation_cache import enable_compilation_cache as enable_compilation_cache
from ._equilibria import Equilibria as Equilibria, GuessStatus as GuessStatus
from ._game import AbstractCollisionGame as AbstractCollisionGame, AbstractGame as AbstractGame
from ._solver._guesses import constant_control_guess as constant_control_guess
from ._solver._integrate import RK4 as RK4
from ._pmp import (
    active_components as active_components,
    costate_dynamics as costate_dynamics,
    equilibrium_controls as equilibrium_controls,
    hamiltonians as hamiltonians,
    jacobian_sparsity as jacobian_sparsity,
    pmp_vector_field as pmp_vector_field,
    terminal_costates as terminal_costates,
)
from ._autodiff._differentiable import (
    DifferentiableEquilibrium as DifferentiableEquilibrium,
    ValueGradients as ValueGradients,
    differentiable_equilibria as differentiable_equilibria,
    differentiable_equilibrium as differentiable_equilibrium,
    value_gradients as value_gradients,
)
from ._autodiff._inverse import GameFit as GameFit, fit_game as fit_game
from ._solver._newton import ShootingNewton as ShootingNewton
from ._solver._shooting import (
    MultipleShooting as MultipleShooting,
    ShootingLinearisation as ShootingLinearisation,
    ShootingUnknowns as ShootingUnknowns,
)
from ._solver._solve import SolverOptions as SolverOptions, solve as solve
from ._solver._warm_starts import WarmStart as WarmStart, nearest_warm_starts as nearest_warm_starts
from ._mpc import MPCResult as MPCResult, mpc_closed_loop as mpc_closed_loop
from .games._intersection import (
    IntersectionGame as IntersectionGame,
    intersection as intersection,
)
from . import games as games
from ._sampling import latin_hypercube as latin_hypercube
from .data import (
    equilibria_on_grid as equilibria_on_grid,
    generate_dataset as generate_dataset,
    load_dataset as load_dataset,
)
from . import learn as learn
from .learn import (
    CostateNetwork as CostateNetwork,
    ValueNetwork as ValueNetwork,
    closed_loop as closed_loop,
    train as train,
    train_many as train_many,
)
from .learn._acquisition import acquisition_scores as acquisition_scores

__version__ = "0.1.0"
