"""`nash_jax.solve`: batched multi-start multiple shooting for open-loop Nash equilibria."""

import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import ArrayLike, Float

from .._equilibria import Equilibria, GuessStatus
from .._game import AbstractGame, check_game
from .._pmp import active_components, jacobian_sparsity
from .._x64 import enable_x64, float64_game
from ._devices import DEVICE_AXIS, device_mesh, map_device_blocks, map_over_devices
from ._guesses import constant_control_guess
from ._newton import ShootingNewton, map_packed, newton_block, newton_steps
from ._shooting import MultipleShooting, ShootingUnknowns


BRANCH_CANDIDATES = 8
"""Nearest states of the batch among which branch completion (`SolverOptions.
branch_neighbours`) looks for ones whose start from a guess converged."""


DISCRETISATION_RTOL = 1e-3
"""`Equilibria.discretisation_error` above which the RK4 grid counts as too coarse for the
game: `solve` refines it there by default (`SolverOptions.discretisation_rtol`) and
`nash-jax solve` prints the count of states still above it. It is the size of the
differences by which the benchmarks rank one equilibrium as better than another."""


class SolverOptions(eqx.Module):
    """Numerical settings of `solve` (all static; the compiled programs are keyed on the
    numerical ones, `program_options()`: changing one of those recompiles).

    - `num_segments`: shooting segments `M` on `[t0, T]`.
    - `steps_per_segment`: fixed RK4 steps per segment: the discretisation every returned
      solution satisfies (its residual, values and dense output).
    - `search_steps_per_segment`: RK4 steps per segment of the globalised Newton search
      (at most `steps_per_segment`; `None`: `steps_per_segment`). A lane converged on this
      coarser system is refined on the `steps_per_segment` one by `refine_iterations`
      plain Newton steps (Newton converges quadratically from there), and only the refined
      solution's residual counts; on the returned system itself those steps polish the
      search's roots. The default 6 (RK4 at 1/60 s on the default 30 segments of a 3 s
      horizon) found every state's lowest-sum equilibrium as well as the search at 10
      did, where 5 found worse ones for some states (docs/SOLVER.md, 'Search on a
      coarser grid, then refine').
    - `refine_iterations`: plain Newton steps of that refinement.
    - `max_iterations`: Newton iterations per guess before it counts as failed.
    - `round_iterations`: Newton iterations per compiled round (see `solve`).
    - `max_step`: largest change of any unknown in one Newton step (step-length control).
    - `backtracking`: trial fractions of that step, longest first; the longest one that
      lowers the squared residual (Armijo) is taken. `(1.0,)` turns backtracking off.
    - `tol`: a guess has converged when its max-abs shooting residual is below `tol`.
    - `stall_iterations`, `stall_factor`: a guess whose residual has not fallen
      `stall_factor`-fold over its last `stall_iterations` Newton iterations (checked after
      each round, so a multiple of `round_iterations`) is stopped as stalled once another
      guess of its state (same tier) has converged; `None` (the default) turns this off:
      the slow guess is often the one heading for a lower equilibrium (docs/SOLVER.md,
      "The search"). Guesses of a state run side by side (they enter the batch together)
      whenever a tier's guesses fit in `batch_size`, so the rule does not depend on the
      schedule; where they do not fit, it is off for that state's tier.
    - `min_converged`: a later guess tier runs for every state with fewer than this many
      converged starts so far (`1`: only where none converged). One converged guess is
      no evidence that a lower equilibrium does not exist.
    - `neighbours`, `neighbour_passes`: after the guesses (and the continuation), each
      state with fewer than `min_converged` converged starts is started from the
      equilibria of its `neighbours` nearest states of the batch (same `t0`), for up to
      `neighbour_passes` passes (a pass after the first only from states the last pass
      solved or improved). Equilibria move continuously with `x0` along a branch, so a
      solved neighbour is a close start. `0` turns it off; a batch of one state has no
      neighbours. Each pass adds `neighbours` columns to the `guess_*` outputs.
    - `improvement_neighbours`: the improvement pass, after those: every solved state is
      started from the winning equilibria of its `improvement_neighbours` nearest states
      of the batch (same `t0`), for up to `neighbour_passes` passes (a pass after the
      first only from states the last one improved), and keeps the lowest. Where a guess
      reaches a state's lowest branch for some states of a region but not for others,
      this carries it across the region; it pays on games with many equilibria per
      state (the three-player intersection) in batches dense enough for neighbours to be
      close, and costs every state those starts' iterations (docs/SOLVER.md,
      "Improvement from the neighbours": measured on the catalogue). `0` (the default)
      turns it off. Each pass adds `improvement_neighbours` columns to the `guess_*`
      outputs; they do not count towards `Equilibria.confident`.
    - `continuation`: run the guesses on the easiest of `game.continuation()` and carry
      every converged start through the others to the game (e.g. the intersection game's
      penalty sharpness, from `gamma = 5` up); `False` solves the game directly.
    - `branch_neighbours`: branch completion, after the guesses (and the continuation):
      a guess that ran for a state and did not converge is started again from the roots
      the same guess reached from up to `branch_neighbours` of the state's nearest states
      (of `BRANCH_CANDIDATES`, same `t0`) where it converged. A guess stands for a kind
      of equilibrium (for the intersection game, which player goes first); where it fails
      for a state, the same kind found next door is the closest start to it. Each
      guess adds `branch_neighbours` columns to the `guess_*` outputs; `0` turns it off.
    - `discretisation_rtol`, `max_refinements`: a state whose returned solution's
      `Equilibria.discretisation_error` is above `discretisation_rtol` (the grid does not
      resolve the game, e.g. a sharp collision penalty) is solved again on a grid with
      twice the RK4 steps per segment, every converged start of it warm-started from its
      root on the coarser grid and the lowest of them kept, up to `max_refinements`
      doublings; `Equilibria.steps_per_segment` says which grid each state's solution
      satisfies. `None` turns this off (every state on `steps_per_segment`). Each finer
      grid compiles its own programs on first use.
    - `warm_start_iterations`: a given warm start (`solve`'s `warm_start`) that
      converged within this many Newton iterations stands for its state: the guess
      tiers skip the state. One that needed more is a start like any other (the tiers
      run for its state and the lowest converged start is kept): warm starts take full
      Newton steps, and one that needed many may have been carried to another
      equilibrium than the one it started next to (docs/SOLVER.md, "Warm starts from
      states solved before"). `None`: every converged warm start stands.
    - `cold_fraction`: solve a batch in two stages: this fraction of its states, spread
      over them (farthest-point sampling in `(x0, t0)`), with the full cold search, then
      the others warm-started from the nearest solved ones of each of two kinds
      (`nearest_warm_starts`; `guess_*` columns after `solve`'s `warm_start`'s). Faster
      where the batch is dense, but a state whose warm start stands is not compared with
      cold starts (docs/SOLVER.md, "A batch in two stages": measured, how much faster
      and how often worse). The first stage has at least 128 states (`_staged.MIN_FIRST`):
      smaller batches are solved in one stage. `None` (default): one stage, every state
      searched cold.
    """

    num_segments: int = eqx.field(static=True, default=30)
    steps_per_segment: int = eqx.field(static=True, default=10)
    search_steps_per_segment: int | None = eqx.field(static=True, default=6)
    refine_iterations: int = eqx.field(static=True, default=3)
    max_iterations: int = eqx.field(static=True, default=40)
    round_iterations: int = eqx.field(static=True, default=5)
    max_step: float = eqx.field(static=True, default=1000.0)
    backtracking: tuple[float, ...] = eqx.field(
        static=True, default=(1.0, 0.5, 0.25, 0.125, 0.0625)
    )
    tol: float = eqx.field(static=True, default=1e-6)
    stall_iterations: int | None = eqx.field(static=True, default=None)
    stall_factor: float = eqx.field(static=True, default=10.0)
    min_converged: int = eqx.field(static=True, default=1)
    neighbours: int = eqx.field(static=True, default=4)
    neighbour_passes: int = eqx.field(static=True, default=2)
    improvement_neighbours: int = eqx.field(static=True, default=0)
    continuation: bool = eqx.field(static=True, default=True)
    branch_neighbours: int = eqx.field(static=True, default=1)
    discretisation_rtol: float | None = eqx.field(static=True, default=DISCRETISATION_RTOL)
    max_refinements: int = eqx.field(static=True, default=2)
    warm_start_iterations: int | None = eqx.field(static=True, default=6)
    cold_fraction: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.num_segments < 1 or self.steps_per_segment < 1:
            raise ValueError("SolverOptions: `num_segments` and `steps_per_segment` must be >= 1")
        if self.search_steps_per_segment is not None and self.search_steps_per_segment < 1:
            raise ValueError(
                "SolverOptions: `search_steps_per_segment` must be None or >= 1, got "
                f"{self.search_steps_per_segment}"
            )
        if self.refine_iterations < 1:
            raise ValueError(
                f"SolverOptions: `refine_iterations` must be >= 1, got {self.refine_iterations}"
            )
        if self.max_iterations < 1 or self.round_iterations < 1:
            raise ValueError("SolverOptions: `max_iterations` and `round_iterations` must be >= 1")
        if not self.max_step > 0:
            raise ValueError(f"SolverOptions: `max_step` must be > 0, got {self.max_step}")
        if not self.backtracking or not all(0 < b <= 1 for b in self.backtracking):
            raise ValueError("SolverOptions: `backtracking` must be fractions in (0, 1]")
        if not self.tol > 0:
            raise ValueError(f"SolverOptions: `tol` must be > 0, got {self.tol}")
        if self.stall_iterations is not None and (
            self.stall_iterations < 1 or self.stall_iterations % self.round_iterations
        ):
            raise ValueError(
                "SolverOptions: `stall_iterations` must be None or a positive multiple of "
                f"`round_iterations` = {self.round_iterations}, got {self.stall_iterations}"
            )
        if not self.stall_factor > 1:
            raise ValueError(f"SolverOptions: `stall_factor` must be > 1, got {self.stall_factor}")
        if self.discretisation_rtol is not None and not self.discretisation_rtol > 0:
            raise ValueError(
                "SolverOptions: `discretisation_rtol` must be None or > 0, got "
                f"{self.discretisation_rtol!r}"
            )
        if self.warm_start_iterations is not None and (
            isinstance(self.warm_start_iterations, bool)
            or not isinstance(self.warm_start_iterations, int)
            or self.warm_start_iterations < 1
        ):
            raise ValueError(
                "SolverOptions: `warm_start_iterations` must be None or an integer >= 1, got "
                f"{self.warm_start_iterations!r}"
            )
        if self.cold_fraction is not None and not (
            isinstance(self.cold_fraction, (int, float)) and not isinstance(self.cold_fraction, bool)
            and 0 < self.cold_fraction < 1
        ):
            raise ValueError(
                f"SolverOptions: `cold_fraction` must be None or in (0, 1), got {self.cold_fraction!r}"
            )
        for name in ("min_converged", "neighbours", "neighbour_passes", "improvement_neighbours",
                     "branch_neighbours", "max_refinements"):  # fmt: skip
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"SolverOptions: `{name}` must be an integer >= 0, got {value!r}")

    @property
    def search_steps(self) -> int:
        """RK4 steps per segment of the Newton search (`search_steps_per_segment`)."""
        if self.search_steps_per_segment is None:
            return self.steps_per_segment
        return min(self.search_steps_per_segment, self.steps_per_segment)

    def shooting(
        self, game: AbstractGame, active=None, jacobian: str = "forward", search=False,
        sparsity=None, steps=None,
    ) -> MultipleShooting:
        """The shooting system of the returned solutions, or with `search=True` the
        (coarser) one of the Newton search. `steps`: traced RK4 step counts
        `(search, returned)` (`grid_steps`) in place of these options' own."""
        static = self.search_steps if search else self.steps_per_segment
        traced = None if steps is None else steps[0 if search else 1]
        return MultipleShooting(game, self.num_segments, static, active, jacobian, sparsity, traced)

    def grid_steps(self) -> np.ndarray:
        """`(search_steps, steps_per_segment)` as an int32 array: the step counts that
        `_newton_round` and `_evaluate` take as an argument, not from their options."""
        return np.asarray([self.search_steps, self.steps_per_segment], np.int32)

    def program_options(self, traced_steps: bool = False) -> "SolverOptions":
        """These options with every field that only the host-side search reads (`HOST_ONLY`:
        iteration budgets, stall rule, tiers, warm starts, neighbours, refinement
        schedule) at its default: what the compiled programs are keyed on, so that
        searches that differ only in how they schedule their starts share programs
        instead of compiling their own. With `traced_steps`, the grids' step counts
        (`TRACED_STEPS`) too: for the programs that take them as an argument
        (`grid_steps`), so that the coarse search, the returned grid and a finer one
        share one program."""
        names = HOST_ONLY + (TRACED_STEPS if traced_steps else ())
        defaults = {f.name: f.default for f in dataclasses.fields(self) if f.name in names}
        return dataclasses.replace(self, **defaults)

    def newton(self) -> ShootingNewton:
        # The residual test is `atol`; ShootingNewton does not use `rtol`.
        return ShootingNewton(
            rtol=0.0, atol=self.tol, max_step=self.max_step, backtracking=self.backtracking
        )


HOST_ONLY = (
    "max_iterations", "stall_iterations", "stall_factor", "min_converged", "neighbours",
    "neighbour_passes", "improvement_neighbours", "continuation", "branch_neighbours",
    "discretisation_rtol", "max_refinements", "warm_start_iterations", "cold_fraction",
)
"""The `SolverOptions` fields no compiled program reads (`SolverOptions.program_options`):
the budget of a lane reaches the Newton rounds as an array."""

TRACED_STEPS = ("steps_per_segment", "search_steps_per_segment")
"""The `SolverOptions` fields that `_newton_round` and `_evaluate` take as a traced argument
(`SolverOptions.grid_steps`) instead of compiling them in (and `_initial_unknowns` does not
read): `program_options(traced_steps=True)` keys those three programs without them."""

MIN_SLOTS = 16
"""Smallest lane batch `solve` compiles for."""


def _bucket(lanes: int, batch_size: int | None) -> int:
    """Slots for `lanes` lanes: the next power of two (at least `MIN_SLOTS`), capped at
    `batch_size`. Small solves of different sizes (dataset shards, active-learning picks)
    then share a few compiled programs instead of compiling one per size; the Newton rounds
    skip the extra slots (`_newton_round`), the other programs recompute live lanes there,
    whose results are dropped."""
    slots = max(MIN_SLOTS, 1 << max(lanes - 1, 0).bit_length())
    return slots if batch_size is None else min(batch_size, slots)


def _round_up(size: int, mesh: Mesh | None) -> int:
    """`size` rounded up to a multiple of the mesh's device count."""
    count = 1 if mesh is None else mesh.size
    return -(-size // count) * count


def _place(mesh: Mesh | None, a):
    """A host array of lanes, on the devices: split over the mesh's lane axis."""
    if mesh is None:
        return jnp.asarray(a)
    return jax.device_put(a, NamedSharding(mesh, PartitionSpec(DEVICE_AXIS)))


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=None)  # counts traces: see tests
def _initial_unknowns(game, options: SolverOptions, active, mesh, x0, t0, controls):
    """Constant-control guesses, restricted to the active components."""
    shooting = options.shooting(game, active)

    def guess(x, t, u):
        y = constant_control_guess(game, x, t, u, options.num_segments)
        return ShootingUnknowns(
            y.costates0[shooting._costate_index()], shooting.reduce(y.nodes)
        )

    return map_over_devices(mesh, guess, x0, t0, controls)


CHUNK = 16
"""Lanes per chunk of a Newton round (and of the refinement): only the chunks holding
lanes that need the work are computed."""


def _chunk(block: int) -> int:
    """The chunk size for a device's block of `block` lanes: `CHUNK`, or the largest power
    of two below it that divides `block`."""
    c = CHUNK
    while block % c:
        c //= 2
    return c


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=None)  # counts traces: see tests
def _newton_round(
    game, options: SolverOptions, active, mesh, x0, t0, y, budget, live, sparsity=None,
    steps=None, full_step=None,
):
    """Up to `options.round_iterations` Newton iterations on the first `live` lanes of
    every device's block of lanes, or the lane's remaining `budget` where that is fewer
    (one compiled program for any number of live lanes).

    Every iteration packs the block's running lanes to the front and computes the Newton
    correction only for them, then each backtracking trial only for the lanes still
    without an accepted step, `_chunk(block)` lanes at a time (`newton_block`): a round
    costs its lanes' own iterations and trials (rounded up to a chunk), not its slots,
    and not `vmap`'s lockstep, where every lane waits for the slowest of its batch. Lanes
    past `live` are returned unchanged, not stopped, with zero steps (the caller ignores
    them).
    `live` has one entry per device (`(1,)` without a mesh); `steps`, if given, one row
    `SolverOptions.grid_steps()` per device, the grids' step counts (traced: one program
    for every grid), else `options`' own; `full_step`, if given, one flag per device:
    where true, full Newton steps without the line search (`newton_block`; traced: one
    program for the starts with and without it).

    Returns per lane: the unknowns, converged, stopped (converged or diverged), Newton
    steps taken, and the residual at the start of the last of them."""
    def block(x0, t0, y, budget, live, steps=None, full_step=None):
        # on the active system the variational segment Jacobians are the faster ones
        shooting = options.shooting(
            game, active, "variational", search=True, sparsity=sparsity,
            steps=None if steps is None else steps[0],
        )  # fmt: skip
        return newton_block(
            shooting, options.newton(), x0, t0, y, budget, live[0],
            options.round_iterations, _chunk(x0.shape[0]),
            None if full_step is None else full_step[0],
        )  # fmt: skip

    if steps is None and full_step is None:
        return map_device_blocks(mesh, block, x0, t0, y, budget, live)
    return map_device_blocks(
        mesh, lambda *a: block(*a[:5], steps=a[5], full_step=a[6]),
        x0, t0, y, budget, live, steps, full_step,
    )  # fmt: skip


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=None)  # counts traces: see tests
def _evaluate(
    game, options: SolverOptions, active, mesh, x0, t0, y, valid, sparsity=None, steps=None
):
    """Every lane's final unknowns of the Newton search, refined where the search
    converged (`options.refine_iterations` plain Newton steps on the returned
    discretisation: from a root of the coarser search system Newton converges
    quadratically; on the same system they polish the root to roundoff), the others kept
    as they are (the refinement runs only on the converged lanes, packed: `map_packed`);
    and their values and residuals on the returned discretisation. `steps`: as
    `_newton_round`'s."""

    def block(x0, t0, y, valid, steps=None):
        steps = None if steps is None else steps[0]
        shooting = options.shooting(game, active, steps=steps)
        search = options.shooting(game, active, search=True, steps=steps)
        # on the active system the variational segment Jacobians are the faster ones
        newton = options.shooting(game, active, "variational", sparsity=sparsity, steps=steps)

        def residual_and_values(shooting, x0, t0, y):
            return jax.vmap(lambda x, t, y: shooting.trajectory(y, x, t, False)[1:])(x0, t0, y)

        _, found = residual_and_values(search, x0, t0, y)

        def refine(lanes):
            return jax.vmap(
                lambda x, t, y: newton_steps(newton, y, (x, t), options.refine_iterations)
            )(x0[lanes], t0[lanes], _take(y, lanes))

        # only the lanes the search solved (the others are kept as they are), not the
        # batch's padding (copies of a lane)
        y = map_packed((found < options.tol) & valid, _chunk(x0.shape[0]), refine, y)
        values, residual = residual_and_values(shooting, x0, t0, y)
        return y, values, residual

    extra = () if steps is None else (steps,)
    return map_device_blocks(mesh, block, x0, t0, y, valid, *extra)


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=None)  # counts traces: see tests
def _dense(game, options: SolverOptions, active, mesh, x0, t0, y):
    """The full system (all co-state entries) from a solution of the active one, and its
    states, co-states and controls at every RK4 step.

    The entries left out of the active system depend on it but not it on them, and
    enter the full system affinely, so one Newton step in them alone (segment Jacobians
    in those directions only, 4 of 12 for two players:
    `MultipleShooting.newton_correction(free=...)`) recovers
    them exactly; the active part comes refined to roundoff (`_evaluate`), so the whole
    residual, which `MultipleShooting.dense_output` then measures, is at roundoff too."""
    reduced = options.shooting(game, active)
    shooting = options.shooting(game)
    halved = MultipleShooting(game, options.num_segments, 2 * options.steps_per_segment)
    n = game.state_dim
    d = n * (1 + game.n_players)
    left_out = () if active is None else tuple(sorted(set(range(n, d)) - set(active)))

    def lane(x0b, t0b, yb):
        costates0 = jnp.zeros(d - n, yb.costates0.dtype)
        costates0 = costates0.at[reduced._costate_index()].set(yb.costates0)
        nodes = reduced.expand(yb.nodes, jnp.zeros((yb.nodes.shape[0], d), yb.nodes.dtype))
        y_full = ShootingUnknowns(costates0, nodes)
        if left_out:
            dy, _, _ = shooting.newton_correction(y_full, (x0b, t0b), free=left_out)
            y_full = jax.tree.map(lambda a, b: a + b, y_full, dy)
        ts, x, lam, u, values, res = shooting.dense_output(y_full, x0b, t0b)
        # the values again with half the RK4 step, from the same nodes: their change
        # estimates the discretisation's error in the values (RK4: the halved step's own
        # error is about 1/16 of it)
        _, fine_values, _ = halved.trajectory(y_full, x0b, t0b, save_steps=False)
        error = jnp.max(jnp.abs(fine_values - values) / jnp.maximum(jnp.abs(values), 1.0))
        return ts, x, lam, u, values, res, error

    return map_over_devices(mesh, lane, x0, t0, y)


def _map_batches(fn, size, mesh, *arrays, valid=False):
    """`fn` over leading-axis batches of exactly `size` (the last padded with copies of
    its last item), placed on the mesh's devices, concatenated. With `valid`, `fn` also
    gets a boolean batch, `False` on the padding."""
    total = jax.tree.leaves(arrays)[0].shape[0]
    outs = []
    for start in range(0, total, size):
        stop = min(start + size, total)
        pad = size - (stop - start)
        batch = jax.tree.map(lambda a: _place(mesh, _pad(a[start:stop], pad)), arrays)
        if valid:
            batch = (*batch, _place(mesh, np.arange(size) < stop - start))
        out = fn(*batch)
        outs.append(jax.tree.map(lambda a: np.asarray(a)[: size - pad], out))
    return jax.tree.map(lambda *a: np.concatenate(a), *outs)


def _place_grid_steps(mesh: Mesh | None, options: SolverOptions):
    """`options.grid_steps()` once per device, on the devices: the `steps` argument of
    `_newton_round` and `_evaluate`."""
    count = 1 if mesh is None else mesh.size
    return _place(mesh, np.tile(options.grid_steps(), (count, 1)))


def _pad(a, pad):
    a = np.asarray(a)
    return a if pad == 0 else np.concatenate([a, np.repeat(a[-1:], pad, axis=0)])


def _take(tree, index):
    return jax.tree.map(lambda a: a[index], tree)


def _put(tree, index, values):
    def put(a, v):
        a[index] = v
    jax.tree.map(put, tree, values)


def _run_newton(
    game, options, active, mesh, x0, t0, y, slots, progress, states, sparsity=None,
    full_step=False,
):
    """Continuous batching: `slots` lanes per compiled round; a lane that converges,
    diverges (non-finite residual), stalls (`SolverOptions.stall_iterations`) or uses up
    `max_iterations` leaves its slot, and pending lanes take it. The lanes of one state
    (`states`: the state of every lane, each state's lanes consecutive) enter together when
    they fit in the slots, so they run side by side, round for round, and the stall rule
    (which looks at the other lanes of a state) sees the same thing whatever the schedule;
    a state with more lanes than slots enters lane by lane, without the rule. The live
    lanes are packed at the front of every device's block, so once fewer lanes are left
    than slots the round runs only their chunks (`_newton_round`): an idle slot costs
    nothing, where a vmapped program would compute it like a live one. `full_step`: full
    Newton steps, without the line search, for every lane (`newton_block`). Returns the
    final unknowns, iteration counts and `GuessStatus` (of the search system) of all
    lanes."""
    total = x0.shape[0]
    y = jax.tree.map(np.array, y)
    iterations = np.zeros(total, dtype=np.int64)
    status = np.full(total, GuessStatus.NOT_RUN, dtype=np.int8)
    states = np.asarray(states)
    pending = list(range(total))[::-1]
    left = np.bincount(states)  # lanes of each state not yet admitted
    side_by_side = left <= slots
    solved = np.zeros(left.shape, bool)  # a lane of the state has converged
    window = options.stall_iterations  # in rounds, below
    if window is not None:
        window //= options.round_iterations
    history = np.full((total, options.max_iterations), np.inf)  # residual after each round
    rounds = np.zeros(total, dtype=np.int64)
    running: list[int] = []
    devices = 1 if mesh is None else mesh.size
    per_device = slots // devices
    finished = 0
    program = options.program_options(traced_steps=True)  # what the rounds are compiled on
    grid = _place_grid_steps(mesh, options)
    full_step = _place(mesh, np.full(devices, full_step))
    while pending or running:
        while pending and len(running) < slots:
            s = states[pending[-1]]
            take = left[s] if side_by_side[s] else 1
            if take > slots - len(running):
                break
            running.extend(pending.pop() for _ in range(take))
            left[s] -= take
        ids = np.asarray(running)
        # running lane k goes to device k % devices, at position k // devices of its block
        k = np.arange(ids.size)
        slot = (k % devices) * per_device + k // devices
        lanes = np.full(slots, ids[0])  # slots past `live` are not computed
        lanes[slot] = ids
        live = np.bincount(k % devices, minlength=devices).astype(np.int32)
        y_new, converged, stopped, steps, residual = _newton_round(
            game, program, active, mesh, _place(mesh, x0[lanes]), _place(mesh, t0[lanes]),
            jax.tree.map(lambda a: _place(mesh, a[lanes]), y),
            _place(mesh, options.max_iterations - iterations[lanes]), _place(mesh, live),
            sparsity, steps=grid, full_step=full_step,
        )
        y_new, converged, stopped, steps, residual = jax.tree.map(
            np.asarray, (y_new, converged, stopped, steps, residual)
        )
        _put(y, ids, _take(y_new, slot))
        iterations[ids] += steps[slot]
        history[ids, rounds[ids]] = residual[slot]
        rounds[ids] += 1
        solved[states[ids[converged[slot]]]] = True
        # a live lane that took no step entered with non-finite unknowns (optimistix's
        # loop stops such an iterate without a step, and without a divergence flag)
        diverged = (stopped[slot] & ~converged[slot]) | (steps[slot] == 0)
        retire = diverged | converged[slot] | (iterations[ids] >= options.max_iterations)
        status[ids] = np.where(
            converged[slot], GuessStatus.CONVERGED,
            np.where(diverged, GuessStatus.DIVERGED, GuessStatus.MAX_ITERATIONS),
        )  # fmt: skip
        if window is not None:
            r = rounds[ids] - 1
            earlier = history[ids, np.maximum(r - window, 0)]
            stalled = (r >= window) & ~(history[ids, r] * options.stall_factor <= earlier)
            stalled &= solved[states[ids]] & side_by_side[states[ids]] & ~retire
            status[ids[stalled]] = GuessStatus.STALLED
            retire |= stalled
        running = ids[~retire].tolist()
        finished += int(np.sum(retire))
        if progress is not None:
            progress(finished, total)
    return y, iterations, status


def _floats(name: str, a) -> np.ndarray:
    try:
        return np.asarray(a, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"solve: `{name}` must be an array of real numbers ({e})") from None


def _check_inputs(game: AbstractGame, x0, t0, guesses):
    traced = [
        name for name, a in (("x0", x0), ("t0", t0), ("guesses", guesses))
        if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(a))
    ]  # fmt: skip
    if traced or any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(game)):
        raise TypeError(
            f"solve: called under a JAX transformation (`jax.grad`, `jax.jit`, `jax.vmap`; "
            f"traced: {', '.join(traced) or 'the game'}). `solve` is a host-side search "
            "(a different number of Newton steps and starts per state) and cannot be traced. "
            "For derivatives of equilibria use `nash_jax.differentiable_equilibria` (warm-"
            "started from `solve`'s result: differentiable in x0, t0 and the game) or "
            "`nash_jax.value_gradients`; call `solve` outside the transformation"
        )
    check_game(game, "solve")
    n = game.state_dim
    x0 = _floats("x0", x0)
    shape = x0.shape
    if x0.ndim == 1:
        x0 = x0[None]
    if x0.ndim != 2 or x0.shape[1] != n:
        raise ValueError(f"solve: `x0` must have shape ({n},) or (N, {n}), got {shape}")
    if x0.shape[0] == 0:
        raise ValueError("solve: `x0` holds no state (N = 0)")
    if not np.all(np.isfinite(x0)):
        raise ValueError("solve: `x0` must be finite (no NaN or inf)")
    T = float(game.horizon)
    t0 = _floats("t0", t0)
    if t0.ndim == 0:
        t0 = np.full(x0.shape[0], float(t0))
    if t0.shape != (x0.shape[0],):
        raise ValueError(
            f"solve: `t0` must be a scalar or have shape ({x0.shape[0]},), got {t0.shape}"
        )
    if not np.all(np.isfinite(t0)) or np.any(t0 < 0) or np.any(t0 >= T):
        raise ValueError(f"solve: `t0` must lie in [0, T) = [0, {T}), got {t0}")
    if guesses is None:
        guesses = game.guess_controls()
    if not isinstance(guesses, (tuple, list)):
        guesses = _floats("guesses", guesses)
        if guesses.ndim != 2:
            raise ValueError(
                f"solve: `guesses` must have shape (G, {game.control_dim}) with G >= 1 (or be a "
                f"sequence of such tiers), got shape {guesses.shape}"
            )
    if len(guesses) == 0:
        raise ValueError(f"solve: `guesses` must hold at least one guess of shape ({game.control_dim},)")
    if not isinstance(guesses, (tuple, list)) or np.ndim(guesses[0]) == 1:
        guesses = (guesses,)  # one array of guesses: a single tier
    tiers = []
    for tier in guesses:
        tier = _floats("guesses", tier)
        if tier.ndim != 2 or tier.shape[1] != game.control_dim or tier.shape[0] == 0:
            raise ValueError(
                f"solve: `guesses` must have shape (G, {game.control_dim}) with G >= 1 (or be "
                f"a sequence of such tiers), got a tier of shape {tier.shape}"
            )
        if not np.all(np.isfinite(tier)):
            raise ValueError("solve: `guesses` must be finite")
        tiers.append(tier)
    return x0, t0, tiers


def solve(
    game: AbstractGame,
    x0: Float[ArrayLike, "N n"] | Float[ArrayLike, " n"],
    t0: Float[ArrayLike, ""] | Float[ArrayLike, " N"] = 0.0,
    *,
    guesses: Float[ArrayLike, "G m"] | None = None,
    warm_start=None,
    options: SolverOptions = SolverOptions(),
    batch_size: int | None = 512,
    progress: Callable[[int, int], None] | None = None,
) -> Equilibria:
    """Open-loop Nash equilibria of `game` from each initial state, by batched multi-start
    multiple shooting.

    Every (state, start) pair is one lane of a compiled, vmapped program: diffrax
    integrates the Pontryagin BVP on each segment (RK4, fixed steps, forward-mode
    Jacobians), a step-limited Newton (the steps of `ShootingNewton`, an `optimistix` root
    finder, run on whole blocks of lanes by `nash_jax._solver._newton.newton_block`) solves
    the condensed shooting system on a coarser grid, plain Newton steps refine the
    converged lanes on the returned one (`SolverOptions`), and per state the converged
    start with the lowest `sum_i V_i` is kept. The starts (docs/SOLVER.md, "The search"):
    the guesses, in tiers, on the easiest game of `game.continuation()`, every converged
    one carried through the continuation to `game` before the next tier is decided on;
    then, for every guess that failed for a state, the roots the same guess reached from
    its nearest states (branch completion); then, for states still unsolved, the
    equilibria of their nearest states; then, if `options.improvement_neighbours`, for
    every solved state the winners of its nearest states; last, a finer grid for the
    states the returned one does not resolve. The continuation's and the neighbours' warm starts run Newton on
    the returned grid directly; given warm starts: see `warm_start`. Enables float64
    (`jax_enable_x64`).

    **Arguments:**
    - `game`: the game, e.g. `nash_jax.intersection()`.
    - `x0`: initial states `(N, n)` or one state `(n,)`.
    - `t0`: initial time(s) in `[0, T)`, a scalar or `(N,)`; the game is played on `[t0, T]`.
    - `guesses`: constant controls `(G, m)` (`m = game.control_dim` entries, one per
      control entry) to start Newton from, or a sequence of such
      tiers: a later tier runs only for the states with fewer than
      `options.min_converged` converged starts. Default `game.guess_controls()`. The
      `guess_*` outputs index the tiers' rows in order, then `warm_start`'s columns (one
      per set of trajectories given), then `options.branch_neighbours` branch
      completions per guess (guess by guess), then the neighbours' warm starts, then the
      improvement starts (`options.improvement_neighbours`); starts never run have
      `guess_iterations == 0` and `GuessStatus.NOT_RUN`.
    - `warm_start`: optional trajectories to start from, one per state: anything with
      `ts (N, K)`, `states (N, K, n)` and `costates (N, K, P, n)` (an `Equilibria`, a
      `DifferentiableEquilibrium`, an earlier solve's result at another `t0` or other
      parameters, `nearest_warm_starts` of states solved before), or a predictor of
      them, an object with a method `warm_start(game, x0, t0)` that returns such
      trajectories (a trained `nash_jax.learn` model: its closed loop,
      `nash_jax.learn.model_warm_start`), or a list of such (several starts per
      state). The shooting unknowns are read off it at this
      solve's segment starts (linear interpolation in time; clamped outside `ts`), and
      Newton runs from them first, on the game itself (no continuation), with full steps
      (no backtracking: a start from a nearby state has an inconsistent first segment,
      whose defect the first full step removes, where a line search would cut the step
      and crawl): a trajectory through the state at `t0` (`WARM_START_XTOL`) on the
      returned grid, one from another state or a predictor's on the coarser search
      grid, then refined, like a cold guess; the guess tiers then run only for the
      states with fewer than `options.min_converged` warm starts converged within
      `options.warm_start_iterations` Newton iterations, i.e. by default where none
      did or none was given (a row with a non-finite entry gives none). They are the
      `guess_*` columns `G, G + 1, ...` (after the guesses' rows), and
      `Equilibria.guess == G + w` where the `w`-th won. Where the tiers do not run, the
      converged warm starts are not compared with cold starts (the lowest of them is
      kept): they are the equilibrium followed from the given ones (what a
      receding-horizon loop or a parameter sweep wants), not necessarily the state's
      lowest-cost one.
    - `options`: `SolverOptions` (segments, RK4 steps, iterations, step limit, tolerance).
    - `batch_size`: lanes (state x guess pairs) per compiled Newton round; `None` for all
      lanes at once. Lanes are continuously batched: every `round_iterations` iterations,
      lanes that converged, stalled or used up `max_iterations` leave and pending lanes
      (a state's lanes together) take their slots, so a batch costs the sum of its lanes'
      iterations (within a round every iteration, and every backtracking trial of it,
      computes only the lanes that need it, in chunks of 16), not the slowest lane's.
      With several local devices (`jax.local_devices()`; on CPU one per core, see the
      package docstring) every batch is split over them along the lane axis
      (`jax.sharding`, `nash_jax._solver._devices.device_mesh`), and the lane count of a batch is
      rounded up to a multiple of the device count; with one device nothing changes.
    - `progress`: optional callback `progress(lanes_done, lanes_total)` after each round.

    **Returns:** an `Equilibria` with a leading axis of `N` (also for one state).

    **Raises:** `ValueError` for a wrong shape, a non-finite entry, `t0` outside `[0, T)`,
    a `warm_start` without one trajectory per state, or a `game.continuation()` whose
    games differ from `game` in structure; `TypeError`
    under `jax.grad` / `jax.jit` / `jax.vmap` (the search runs on the host: see
    `differentiable_equilibria` for derivatives).
    """
    enable_x64()
    if batch_size is not None and (
        isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1
    ):
        raise ValueError(f"solve: `batch_size` must be None or an integer >= 1, got {batch_size!r}")
    x0, t0, tiers = _check_inputs(game, x0, t0, guesses)
    if options.cold_fraction is not None:
        from ._staged import solve_in_stages

        return solve_in_stages(
            solve, game, x0, t0, tiers, sum(t.shape[0] for t in tiers), warm_start, options,
            batch_size=batch_size, progress=progress,
        )  # fmt: skip
    game = float64_game(game)
    levels = _continuation_levels(game, options)
    guesses = np.concatenate(tiers)
    N, G = x0.shape[0], guesses.shape[0]
    k = options.neighbours
    warm_starts = _as_warm_starts(warm_start, game, x0, t0)
    W = len(warm_starts)
    b = options.branch_neighbours
    BC = G + W  # the first branch-completion column; columns G.. are the warm starts
    NB = BC + G * b  # the first neighbour column
    ki = options.improvement_neighbours
    IM = NB + k * options.neighbour_passes  # the first improvement column
    # starts per state: guesses, warm starts, branch completions, neighbours, improvements
    S = IM + ki * options.neighbour_passes
    # slots: enough for the first tier; later (smaller) stages queue through them
    slots = _bucket(N * tiers[0].shape[0], batch_size)
    mesh = device_mesh()
    slots = _round_up(slots, mesh)  # every device gets as many lanes
    active = active_components(game)
    sparsity = jacobian_sparsity(game, active)
    starts = _Starts(N, S, game.n_players)

    fine = dataclasses.replace(options, search_steps_per_segment=None)

    def newton(level, opts, rows, y0, full_step=False):
        """Newton from `y0` for the states `rows` of `level` (`full_step`: without the
        line search), refined and evaluated on the returned discretisation: unknowns,
        values, residuals, iterations, `GuessStatus`."""
        args = (x0[rows], t0[rows])
        y, its, status = _run_newton(
            level, opts, active, mesh, *args, y0, slots, progress, rows, sparsity, full_step
        )
        program = opts.program_options(traced_steps=True)
        grid = _place_grid_steps(mesh, opts)
        y, v, r = _map_batches(
            lambda a, b, c, v: _evaluate(
                level, program, active, mesh, a, b, c, v, sparsity, steps=grid
            ),
            slots, mesh, *args, y, valid=True,
        )  # fmt: skip
        # converged: the residual at the final unknowns is below tol (whether or not
        # Newton saw it before its last step)
        ok = (r < options.tol) & np.all(np.isfinite(v), axis=-1)
        status = np.where(
            ok, GuessStatus.CONVERGED,
            np.where(status == GuessStatus.CONVERGED, GuessStatus.UNREFINED, status),
        )  # fmt: skip
        return y, v, r, its, status, ok

    def run(level, lanes, y0, warm=False, plain=False):
        """Newton from `y0` on the lanes `lanes` (flat `state * S + start`) of `level`.
        Cold starts search on the coarser search system; a lane that converged there but
        not after the refinement (a penalty too sharp for the search grid) goes on with
        the globalised Newton on the returned system itself. Warm starts (`warm`: close
        to a root) run on the returned system from the start; `plain` ones with full
        Newton steps, without the line search (starts from another state's root or a
        prediction: the given warm starts, see `solve`, the branch completions and the
        improvement starts)."""
        rows = lanes // S
        y, v, r, its, status, ok = newton(level, fine if warm else options, rows, y0, plain)
        again = np.flatnonzero(status == GuessStatus.UNREFINED)
        if again.size and not warm and options.search_steps < options.steps_per_segment:
            out = newton(level, fine, rows[again], _take(y, again))
            _put(y, again, out[0])
            v[again], r[again], status[again], ok[again] = out[1], out[2], out[4], out[5]
            its[again] += out[3]
        starts.record(lanes, y, v, r, its, status, ok)

    # 0. the warm starts, on the game itself
    for w, (trajectories, predicted) in enumerate(warm_starts):
        y_warm, given, through_x0 = _warm_unknowns(game, options, active, x0, t0, trajectories)
        # a trajectory of an equilibrium through the state (e.g. this solve's own
        # solution) is next to a root of the returned grid; one from another state, or a
        # predictor's, is a start, searched like a cold one on the coarser grid, then
        # refined (the same roots at less cost)
        through_x0 &= not predicted
        for rows, on_grid in ((np.flatnonzero(given & through_x0), True),
                              (np.flatnonzero(given & ~through_x0), False)):  # fmt: skip
            if rows.size:
                run(game, rows * S + G + w, _take(y_warm, rows), warm=on_grid, plain=True)
    # 1. cold starts on the easiest game, 2. every converged one carried through the
    # harder games (the continuation); a later tier runs for every state with fewer than
    # `min_converged` starts converged on the game itself (also where the continuation
    # lost the ones its first tiers found)
    first = 0
    for tier in tiers:
        cols = np.arange(first, first + tier.shape[0])
        first += tier.shape[0]
        todo = np.flatnonzero(_standing(starts, G, W, NB, options) < options.min_converged)
        if todo.size == 0:
            break
        lanes = (todo[:, None] * S + cols[None, :]).reshape(-1)
        rows, c = np.divmod(lanes, S)
        program = options.program_options(traced_steps=True)  # it reads no step count
        y0 = _map_batches(
            lambda a, b, c: _initial_unknowns(levels[0], program, active, mesh, a, b, c),
            slots, mesh, x0[rows], t0[rows], guesses[c],
        )  # fmt: skip
        run(levels[0], lanes, y0)
        for level in levels[1:]:
            lanes = lanes[starts.ok.reshape(-1)[lanes]]
            if lanes.size:
                run(level, lanes, _take(starts.y, lanes), warm=True)
    # 3. branch completion: a cold start that ran and failed is started again from the
    # roots its guess reached from the nearest states where it converged
    if b and N > 1:
        src = _nearest_states(x0, t0, BRANCH_CANDIDATES)
        failed = (starts.status[:, :G] != GuessStatus.NOT_RUN) & ~starts.ok[:, :G]
        # (state, guess, candidate): the candidate's start from that guess converged
        donor_ok = starts.ok[np.maximum(src, 0)[:, None, :], np.arange(G)[None, :, None]]
        has = (src[:, None, :] >= 0) & donor_ok & failed[:, :, None]
        rank = np.cumsum(has, axis=2) - 1  # the candidates' order among the usable ones
        i, c, j = np.nonzero(has & (rank < b))
        if i.size:
            cols = BC + c * b + rank[i, c, j]
            starts.source[i, cols] = src[i, j]
            # searched like the cold starts, on the coarser grid then refined: a
            # neighbour's root is a start, not a root of this state's system (measured:
            # the same results as on the returned grid, at 6/10 of an iteration's cost);
            # with full Newton steps, like the improvement starts: its first segment is
            # inconsistent with this state's x0, and a line search cuts the step that
            # removes that defect and crawls (measured: on the paper's game half the
            # completions converged, after 22 iterations (median), with the line search,
            # 92 % after 10 without; docs/SOLVER.md, "The search")
            run(game, i * S + cols, _take(starts.y, src[i, j] * S + c), plain=True)
    def from_neighbours(count, first, eligible, **how):
        """Passes of starts from the winners of each `eligible()` state's `count` nearest
        states (columns `first + pass * count + j`), a pass after the first only from
        states the last one solved or improved; `how`: `run`'s mode."""
        src = _nearest_states(x0, t0, count)
        changed = np.ones(N, bool)
        for p in range(options.neighbour_passes):
            best, total = starts.best()
            use = eligible()[:, None] & (src >= 0) & np.isfinite(total)[src] & changed[src]
            # not back from a state whose own winner came from this one
            use &= starts.source[src, best[src]] != np.arange(N)[:, None]
            i, j = np.nonzero(use)
            if i.size == 0:
                break
            cols = first + p * count + j
            starts.source[i, cols] = src[i, j]
            run(game, i * S + cols, _take(starts.y, src[i, j] * S + best[src[i, j]]), **how)
            _, after = starts.best()
            with np.errstate(invalid="ignore"):  # inf - inf where still unsolved
                changed = after < total - 1e-9 * np.abs(total)

    # 4. warm starts from the equilibria of the nearest states, for the states that still
    # have fewer than `min_converged` converged starts, while that solves or improves any
    short = lambda: starts.ok.sum(axis=1) < options.min_converged  # noqa: E731
    if k and N > 1 and np.any(short()):
        from_neighbours(k, NB, short, warm=True)
    # 5. improvement: every solved state started from the equilibria of its nearest
    # states, while that lowers any state's sum (a lower branch found next door is
    # carried across the batch). A neighbour's root is a start, not a root of this
    # state's system: searched on the coarser grid with full Newton steps, like a given
    # warm start (a line search from it cut the step and crawled: fewer lower equilibria
    # found at more iterations, docs/SOLVER.md, "Improvement from the neighbours")
    if ki and N > 1:
        from_neighbours(ki, IM, lambda: np.isfinite(starts.best()[1]), plain=True)
    best, total = starts.best()
    converged = np.isfinite(total)
    best = np.where(converged, best, np.argmin(starts.residual, axis=1))

    def dense(opts, rows):
        """The winners of the states `rows` on `opts`' grid, at the returned grid's points
        (every `opts.steps_per_segment // options.steps_per_segment`-th RK4 step)."""
        y_best = _take(starts.y, rows * S + best[rows])
        program = opts.program_options()
        out = _map_batches(
            lambda a, b, c: _dense(game, program, active, mesh, a, b, c),
            _round_up(min(slots, _bucket(rows.size, batch_size)), mesh), mesh,
            x0[rows], t0[rows], y_best,
        )  # fmt: skip
        every = opts.steps_per_segment // options.steps_per_segment
        return tuple(a[:, ::every] for a in out[:4]) + tuple(out[4:])

    outputs = list(dense(options, np.arange(N)))
    steps = np.full(N, options.steps_per_segment)
    # 6. a finer grid where the returned one does not resolve the game: every converged
    # start of such a state warm-started there; a state none of whose starts converges
    # on the finer grid keeps the coarser one (its `discretisation_error` says so)
    for r in range(1, options.max_refinements + 1) if options.discretisation_rtol else ():
        error = outputs[6]
        flagged = converged & (steps == options.steps_per_segment * 2 ** (r - 1))
        with np.errstate(invalid="ignore"):
            flagged &= error > options.discretisation_rtol
        lanes = (np.flatnonzero(flagged)[:, None] * S + np.arange(S)).reshape(-1)
        lanes = lanes[starts.ok.reshape(-1)[lanes]]
        if lanes.size == 0:
            break
        finer = dataclasses.replace(fine, steps_per_segment=options.steps_per_segment * 2**r)
        y, v, res, its, status, ok = newton(game, finer, lanes // S, _take(starts.y, lanes))
        kept = np.zeros(N, bool)
        np.logical_or.at(kept, lanes // S, ok)
        keep = np.flatnonzero(kept[lanes // S])
        starts.record(lanes[keep], _take(y, keep), v[keep], res[keep], its[keep], status[keep], ok[keep])
        rows = np.flatnonzero(kept)
        if rows.size == 0:
            break
        steps[rows] = finer.steps_per_segment
        best[rows] = starts.best()[0][rows]
        for whole, refined in zip(outputs, dense(finer, rows)):
            whole[rows] = refined
    ts, states, costates, controls, dense_values, res, discretisation = outputs
    # the full system must hold too (this also guards the active-component detection)
    converged = converged & (res < options.tol)
    distinct, confident = search_diagnostics(starts.ok, starts.values, converged, searched=IM)
    # values of the returned (full-system) solution
    best_values = np.where(converged[:, None], dense_values, np.nan)
    eq = Equilibria(
        x0=x0,
        t0=t0,
        values=best_values,
        converged=converged,
        residual=res,
        guess=best,
        ts=ts,
        states=states,
        costates=costates,
        controls=controls,
        distinct=distinct,
        confident=confident,
        discretisation_error=np.where(converged, discretisation, np.nan),
        steps_per_segment=steps,
        guess_values=np.where(starts.ok[..., None], starts.values, np.nan),
        guess_converged=starts.ok,
        guess_residual=starts.residual,
        guess_iterations=starts.iterations,
        guess_status=starts.status,
        guess_source=starts.source,
    )
    return jax.tree.map(jnp.asarray, eq)


WARM_START_XTOL = 1e-8
"""A warm start's trajectory passes through the state solved when its state at `t0`
equals `x0` to this relative tolerance (per entry, relative to `max(|x0|, 1)`)."""

DISTINCT_RTOL = 1e-6
"""Two converged starts of a state found the same equilibrium when their `V_1 + ... + V_P`
agree to this relative tolerance (their residuals are far below it)."""


class _Starts:
    """Per (state, start) results of a search, on the host: the latest unknowns, values,
    residual, status of every start, its Newton iterations summed over the stages it ran
    in, and the state whose equilibrium seeded it (-1: a cold guess)."""

    def __init__(self, N: int, S: int, P: int):
        self.N, self.S = N, S
        self.y = None
        self.ok = np.zeros((N, S), dtype=bool)
        self.values = np.full((N, S, P), np.nan)
        self.residual = np.full((N, S), np.inf)
        self.iterations = np.zeros((N, S), dtype=np.int64)
        self.status = np.full((N, S), GuessStatus.NOT_RUN, dtype=np.int8)
        self.source = np.full((N, S), -1, dtype=np.int64)

    def record(self, lanes, y, values, residual, iterations, status, ok):
        if self.y is None:
            self.y = jax.tree.map(lambda a: np.zeros((self.N * self.S, *a.shape[1:]), a.dtype), y)
        _put(self.y, lanes, y)
        rows, c = np.divmod(lanes, self.S)
        self.values[rows, c] = values
        self.residual[rows, c] = residual
        self.iterations[rows, c] += iterations
        self.status[rows, c] = status
        self.ok[rows, c] = ok

    def totals(self):
        return np.where(self.ok, self.values.sum(-1), np.inf)

    def best(self):
        """Each state's converged start of the lowest `sum_i V_i` (0 where none) and that
        sum (`inf` where none). Of starts whose sums agree with the lowest to
        `DISTINCT_RTOL` (the same equilibrium, reached from several starts) the first
        column wins, not whichever roundoff puts lowest: `Equilibria.guess` then names the
        first start that found the equilibrium, so that guesses of one kind (the
        intersection game's gentle and hard "player 1 goes first") do not split its
        winners at random, which `nearest_warm_starts` reads as kinds of equilibrium."""
        totals = self.totals()
        low = totals.min(axis=1, keepdims=True)
        with np.errstate(invalid="ignore"):  # inf - inf where none converged: all tie
            tie = totals <= low + _same_sum_tolerance(low)
        best = np.argmax(tie, axis=1)  # the first tie
        return best, totals[np.arange(self.N), best]



def _same_sum_tolerance(total: np.ndarray) -> np.ndarray:
    """How far above `total` a sum `V_1 + ... + V_P` may be and still be the same
    equilibrium: `DISTINCT_RTOL` relative to `max(|total|, 1)`."""
    return DISTINCT_RTOL * np.maximum(np.abs(total), 1.0)


def search_diagnostics(guess_converged, guess_values, converged, searched=None):
    """`Equilibria.distinct` and `Equilibria.confident` from the per-start arrays: per
    converged state, the number of distinct sums `V_1 + ... + V_P` (`DISTINCT_RTOL`) among
    its converged starts (0 where unconverged), and whether at least two starts converged,
    counting only the first `searched` columns where given (the improvement starts, seeded
    from the neighbours' winners, land on the state's winner more often than not: they
    are no second search of the state).
    """
    ok = np.asarray(guess_converged, dtype=bool)
    converged = np.asarray(converged, dtype=bool)
    totals = np.sort(np.where(ok, np.asarray(guess_values).sum(-1), np.inf), axis=1)
    finite = np.isfinite(totals)
    with np.errstate(invalid="ignore"):  # inf - inf past the converged ones
        gaps = (np.diff(totals, axis=1) > _same_sum_tolerance(totals[:, :-1])) & finite[:, 1:]
    distinct = np.where(finite[:, 0] & converged, 1 + gaps.sum(axis=1), 0)
    return distinct, converged & (ok[:, :searched].sum(axis=1) >= 2)


def interpolate_rows(ts: np.ndarray, z: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Each row's values `z (N, K, d)` on its own increasing times `ts (N, K)`, linearly
    interpolated at its times `t (N, J)` and clamped at the ends: `(N, J, d)` (on the
    host; a row with a non-finite entry gives non-finite values)."""
    K = ts.shape[1]
    i = np.clip(np.sum(ts[:, None, :] <= t[:, :, None], axis=-1) - 1, 0, K - 2)
    t_lo, t_hi = np.take_along_axis(ts, i, 1), np.take_along_axis(ts, i + 1, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.clip((t - t_lo) / (t_hi - t_lo), 0.0, 1.0)[..., None]
    z_lo = np.take_along_axis(z, i[..., None], 1)
    z_hi = np.take_along_axis(z, (i + 1)[..., None], 1)
    return (1.0 - w) * z_lo + w * z_hi


def _standing(starts: "_Starts", G: int, W: int, NB: int, options: SolverOptions) -> np.ndarray:
    """Per state, the converged starts before the neighbours' columns (`NB`) that count
    against `options.min_converged` before a guess tier: every converged one but the
    warm starts (columns `G .. G + W - 1`) that needed more than
    `options.warm_start_iterations` Newton iterations."""
    ok = starts.ok.copy()
    if options.warm_start_iterations is not None:
        slow = starts.iterations[:, G : G + W] > options.warm_start_iterations
        ok[:, G : G + W] &= ~slow
    return ok[:, :NB].sum(axis=1)


def warm_start_entries(warm_start) -> tuple:
    """`solve`'s `warm_start` as a tuple of its entries (trajectories or predictors; empty
    for `None`)."""
    if warm_start is None:
        return ()
    if isinstance(warm_start, (list, tuple)) and not hasattr(warm_start, "ts"):
        if not warm_start:
            raise ValueError("solve: `warm_start` must be None, trajectories or a non-empty list of them")
        return tuple(warm_start)
    return (warm_start,)


def is_predictor(entry) -> bool:
    """Whether a `warm_start` entry is a predictor (a `warm_start(game, x0, t0)` method,
    no trajectories), e.g. a learned model."""
    return not hasattr(entry, "ts") and callable(getattr(entry, "warm_start", None))


def _as_warm_starts(warm_start, game, x0, t0) -> tuple:
    """`solve`'s `warm_start` as a tuple of `(trajectories, predicted)`: each predictor
    among its entries replaced by its prediction, and flagged so."""
    return tuple(
        (entry.warm_start(game, x0, t0), True) if is_predictor(entry) else (entry, False)
        for entry in warm_start_entries(warm_start)
    )


def _warm_unknowns(game, options: SolverOptions, active, x0, t0, warm):
    """The (active) shooting unknowns of `warm`'s trajectories at each state's segment
    starts, which states have them (every entry finite), and which of those
    trajectories pass through the state's `x0` at its `t0` (`WARM_START_XTOL`)."""
    try:
        ts, states, costates = (np.asarray(getattr(warm, f), dtype=float) for f in ("ts", "states", "costates"))
    except (AttributeError, TypeError, ValueError):
        raise ValueError(
            "solve: `warm_start` must have real arrays `ts`, `states` and `costates` (e.g. an Equilibria)"
        ) from None
    N, n, P = x0.shape[0], game.state_dim, game.n_players
    K = ts.shape[-1] if ts.ndim == 2 else 0
    if ts.shape != (N, K) or K < 2 or states.shape != (N, K, n) or costates.shape != (N, K, P, n):
        raise ValueError(
            f"solve: `warm_start` must hold one trajectory per state: ts (N, K), states (N, K, n), "
            f"costates (N, K, P, n) with N = {N}, n = {n}, P = {P}, K >= 2; got {ts.shape}, "
            f"{states.shape}, {costates.shape}"
        )
    M = options.num_segments
    h = (float(game.horizon) - t0) / M
    tj = t0[:, None] + h[:, None] * np.arange(M)  # (N, M) segment starts
    z = np.concatenate([states, costates.reshape(N, K, P * n)], axis=-1)
    zj = interpolate_rows(ts, z, tj)  # (N, M, n + P n)
    given = np.all(np.isfinite(ts), axis=1) & np.all(np.isfinite(z), axis=(1, 2))
    zj = np.where(given[:, None, None], zj, 0.0)
    through_x0 = np.all(np.abs(zj[:, 0, :n] - x0) <= WARM_START_XTOL * np.maximum(np.abs(x0), 1.0), axis=1)
    shooting = options.shooting(game, active)
    y = ShootingUnknowns(
        zj[:, 0, n:][:, shooting._costate_index()], np.asarray(shooting.reduce(zj[:, 1:]))
    )
    return y, given, through_x0


def _continuation_levels(game: AbstractGame, options: SolverOptions) -> tuple[AbstractGame, ...]:
    """`game.continuation()` then `game` (just `game` with `options.continuation` off),
    each checked to share `game`'s structure (so one set of compiled programs serves)."""
    if not options.continuation:
        return (game,)
    levels = tuple(float64_game(g) for g in game.continuation()) + (game,)
    structure = jax.tree.structure(game)
    for level in levels[:-1]:
        same = type(level) is type(game) and jax.tree.structure(level) == structure
        if not same or any(
            np.shape(a) != np.shape(b) for a, b in zip(jax.tree.leaves(level), jax.tree.leaves(game))
        ):
            raise ValueError(
                f"solve: {type(game).__name__}.continuation() must return games of the same "
                "class, static fields and array shapes as the game itself"
            )
    return levels


def _nearest_states(x0: np.ndarray, t0: np.ndarray, k: int) -> np.ndarray:
    """The `k` nearest other states of each state with the same `t0` (Euclidean, each
    coordinate scaled by its range over the batch), `(N, k)`; -1 where there are fewer."""
    from scipy.spatial import cKDTree

    N = x0.shape[0]
    span = np.ptp(x0, axis=0)
    z = x0 / np.where(span > 0, span, 1.0)
    out = np.full((N, k), -1, dtype=np.int64)
    for t in np.unique(t0):
        idx = np.flatnonzero(t0 == t)
        m = min(k, idx.size - 1)
        if m < 1:
            continue
        _, j = cKDTree(z[idx]).query(z[idx], k=m + 1)
        j = j.reshape(idx.size, m + 1)
        # drop the state itself (not always first where states repeat)
        order = np.argsort(j == np.arange(idx.size)[:, None], axis=1, kind="stable")
        out[idx, :m] = idx[np.take_along_axis(j, order, axis=1)[:, :m]]
    return out
