"""`nash_jax.solve`: batched multi-start multiple shooting for open-loop Nash equilibria."""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import ArrayLike, Float

from ._devices import DEVICE_AXIS, device_mesh, map_device_blocks, map_over_devices
from ._equilibria import Equilibria
from ._game import AbstractGame
from ._guesses import constant_control_guess
from ._integrate import segment_trajectory, unpack
from ._pmp import active_components, equilibrium_controls, jacobian_sparsity
from ._batched_newton import map_packed, newton_block
from ._shooting import MultipleShooting, ShootingNewton, ShootingUnknowns
from ._x64 import enable_x64, float64_game


class SolverOptions(eqx.Module):
    """Numerical settings of `solve` (all static: changing one recompiles).

    - `num_segments`: shooting segments `M` on `[t0, T]`.
    - `steps_per_segment`: fixed RK4 steps per segment: the discretisation every returned
      solution satisfies (its residual, values and dense output).
    - `search_steps_per_segment`: RK4 steps per segment of the globalised Newton search
      (at most `steps_per_segment`; `None`: `steps_per_segment`). A lane converged on this
      coarser system is refined on the `steps_per_segment` one by `refine_iterations`
      plain Newton steps (Newton converges quadratically from there), and only the refined
      solution's residual counts; on the returned system itself those steps polish the
      search's roots. The default 6 (RK4 at 1/60 s on the default 30 segments of a 3 s
      horizon) found no state's lowest-sum equilibrium worse than the search at 10 on
      1434 states; 5 found 3 of them worse by 11-64 % (docs/SOLVER.md).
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
      guess of its state (same tier) has converged; `None` turns this off. Guesses of a
      state run side by side (they enter the batch together) whenever a tier's guesses
      fit in `batch_size`, so the rule does not depend on the schedule; where they do not
      fit, it is off for that state's tier.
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
    stall_iterations: int | None = eqx.field(static=True, default=10)
    stall_factor: float = eqx.field(static=True, default=10.0)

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

    @property
    def search_steps(self) -> int:
        """RK4 steps per segment of the Newton search (`search_steps_per_segment`)."""
        if self.search_steps_per_segment is None:
            return self.steps_per_segment
        return min(self.search_steps_per_segment, self.steps_per_segment)

    def shooting(
        self, game: AbstractGame, active=None, jacobian: str = "forward", search=False,
        sparsity=None,
    ) -> MultipleShooting:
        """The shooting system of the returned solutions, or with `search=True` the
        (coarser) one of the Newton search."""
        steps = self.search_steps if search else self.steps_per_segment
        return MultipleShooting(game, self.num_segments, steps, active, jacobian, sparsity)

    def newton(self) -> ShootingNewton:
        # The residual test is `atol`; ShootingNewton does not use `rtol`.
        return ShootingNewton(
            rtol=0.0, atol=self.tol, max_step=self.max_step, backtracking=self.backtracking
        )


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
    game, options: SolverOptions, active, mesh, x0, t0, y, budget, live, sparsity=None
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
    `live` has one entry per device (`(1,)` without a mesh).

    Returns per lane: the unknowns, converged, stopped (converged or diverged), Newton
    steps taken, and the residual at the start of the last of them."""
    # on the active system the variational segment Jacobians are the faster ones
    shooting = options.shooting(game, active, "variational", search=True, sparsity=sparsity)

    def block(x0, t0, y, budget, live):
        return newton_block(
            shooting, options.newton(), x0, t0, y, budget, live[0],
            options.round_iterations, _chunk(x0.shape[0]),
        )  # fmt: skip

    return map_device_blocks(mesh, block, x0, t0, y, budget, live)


def _trajectory(shooting: MultipleShooting, y: ShootingUnknowns, x0, t0, save_steps):
    zs0 = shooting.node_states(y, x0)
    h = shooting.segment_duration(t0)
    zs, costs = jax.vmap(
        lambda z: segment_trajectory(
            shooting.game, z, h, shooting.steps_per_segment, save_steps, shooting.active
        )
    )(zs0)
    defects = zs[:-1, -1] - zs0[1:]
    terminal = shooting.terminal_residual(zs[-1, -1])
    residual = jnp.maximum(jnp.max(jnp.abs(defects)), jnp.max(jnp.abs(terminal)))
    residual = jnp.where(jnp.isfinite(residual), residual, jnp.inf)
    x_end = zs[-1, -1, : shooting.game.state_dim]
    values = jnp.sum(costs, axis=0) + shooting.game.terminal_loss(x_end)
    return zs, values, residual


def _plain_newton(shooting: MultipleShooting, y: ShootingUnknowns, x0, t0, iterations):
    """`iterations` full Newton steps on one lane's shooting system (no step control:
    for a start close to the root)."""

    def step(_, y):
        dy, _, _ = shooting.newton_correction(y, (x0, t0))
        return jax.tree.map(lambda a, b: a + b, y, dy)

    return jax.lax.fori_loop(0, iterations, step, y)


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=None)  # counts traces: see tests
def _evaluate(game, options: SolverOptions, active, mesh, x0, t0, y, valid, sparsity=None):
    """Every lane's final unknowns of the Newton search, refined where the search
    converged (`options.refine_iterations` plain Newton steps on the returned
    discretisation: from a root of the coarser search system Newton converges
    quadratically; on the same system they polish the root to roundoff), the others kept
    as they are (the refinement runs only on the converged lanes, packed: `map_packed`);
    and their values and residuals on the returned discretisation."""
    shooting = options.shooting(game, active)
    search = options.shooting(game, active, search=True)
    # on the active system the variational segment Jacobians are the faster ones
    newton = options.shooting(game, active, "variational", sparsity=sparsity)

    def block(x0, t0, y, valid):
        def residual_and_values(shooting, x0, t0, y):
            return jax.vmap(lambda x, t, y: _trajectory(shooting, y, x, t, False)[1:])(x0, t0, y)

        _, found = residual_and_values(search, x0, t0, y)

        def refine(lanes):
            return jax.vmap(
                lambda x, t, y: _plain_newton(newton, y, x, t, options.refine_iterations)
            )(x0[lanes], t0[lanes], _take(y, lanes))

        # only the lanes the search solved (the others are kept as they are), not the
        # batch's padding (copies of a lane)
        y = map_packed((found < options.tol) & valid, _chunk(x0.shape[0]), refine, y)
        values, residual = residual_and_values(shooting, x0, t0, y)
        return y, values, residual

    return map_device_blocks(mesh, block, x0, t0, y, valid)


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
    residual, which `_trajectory` then measures, is at roundoff too."""
    reduced = options.shooting(game, active)
    shooting = options.shooting(game)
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
        zs, values, res = _trajectory(shooting, y_full, x0b, t0b, save_steps=True)
        # each segment's last point repeats the next segment's first; keep the final one
        z = jnp.concatenate([zs[:, :-1].reshape(-1, zs.shape[-1]), zs[-1, -1:]])
        x, lam = unpack(game, z)
        u = jax.vmap(lambda xi, li: equilibrium_controls(game, xi, li))(x, lam)
        ts = jnp.linspace(t0b, game.horizon, z.shape[0])
        return ts, x, lam, u, values, res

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


def _pad(a, pad):
    a = np.asarray(a)
    return a if pad == 0 else np.concatenate([a, np.repeat(a[-1:], pad, axis=0)])


def _take(tree, index):
    return jax.tree.map(lambda a: a[index], tree)


def _put(tree, index, values):
    def put(a, v):
        a[index] = v
    jax.tree.map(put, tree, values)


def _run_newton(game, options, active, mesh, x0, t0, y, slots, progress, states, sparsity=None):
    """Continuous batching: `slots` lanes per compiled round; a lane that converges,
    diverges (non-finite residual), stalls (`SolverOptions.stall_iterations`) or uses up
    `max_iterations` leaves its slot, and pending lanes take it. The lanes of one state
    (`states`: the state of every lane, each state's lanes consecutive) enter together when
    they fit in the slots, so they run side by side, round for round, and the stall rule
    (which looks at the other lanes of a state) sees the same thing whatever the schedule;
    a state with more lanes than slots enters lane by lane, without the rule. The live
    lanes are packed at the front of every device's block, so once fewer lanes are left
    than slots the round runs only their chunks (`_newton_round`): an idle slot costs
    nothing, where a vmapped program would compute it like a live one. Returns the final
    unknowns and iteration counts of all lanes."""
    total = x0.shape[0]
    y = jax.tree.map(np.array, y)
    iterations = np.zeros(total, dtype=np.int64)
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
            game, options, active, mesh, _place(mesh, x0[lanes]), _place(mesh, t0[lanes]),
            jax.tree.map(lambda a: _place(mesh, a[lanes]), y),
            _place(mesh, options.max_iterations - iterations[lanes]), _place(mesh, live),
            sparsity,
        )
        y_new, converged, stopped, steps, residual = jax.tree.map(
            np.asarray, (y_new, converged, stopped, steps, residual)
        )
        _put(y, ids, _take(y_new, slot))
        iterations[ids] += steps[slot]
        history[ids, rounds[ids]] = residual[slot]
        rounds[ids] += 1
        solved[states[ids[converged[slot]]]] = True
        retire = stopped[slot] | (iterations[ids] >= options.max_iterations)
        if window is not None:
            r = rounds[ids] - 1
            earlier = history[ids, np.maximum(r - window, 0)]
            stalled = (r >= window) & ~(history[ids, r] * options.stall_factor <= earlier)
            retire |= stalled & solved[states[ids]] & side_by_side[states[ids]]
        running = ids[~retire].tolist()
        finished += int(np.sum(retire))
        if progress is not None:
            progress(finished, total)
    return y, iterations


def _check_inputs(game: AbstractGame, x0, t0, guesses):
    n = game.state_dim
    x0 = np.asarray(x0, dtype=float)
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
    t0 = np.asarray(t0, dtype=float)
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
    if len(guesses) == 0:
        raise ValueError(f"solve: `guesses` must hold at least one guess of shape ({game.n_players},)")
    if not isinstance(guesses, (tuple, list)) or np.ndim(guesses[0]) == 1:
        guesses = (guesses,)  # one array of guesses: a single tier
    tiers = []
    for tier in guesses:
        tier = np.asarray(tier, dtype=float)
        if tier.ndim != 2 or tier.shape[1] != game.n_players or tier.shape[0] == 0:
            raise ValueError(
                f"solve: `guesses` must have shape (G, {game.n_players}) with G >= 1 (or be "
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
    guesses: Float[ArrayLike, "G P"] | None = None,
    options: SolverOptions = SolverOptions(),
    batch_size: int | None = 512,
    progress: Callable[[int, int], None] | None = None,
) -> Equilibria:
    """Open-loop Nash equilibria of `game` from each initial state, by batched multi-start
    multiple shooting.

    Every (state, guess) pair is one lane of a compiled, vmapped program: diffrax integrates
    the Pontryagin BVP on each segment (RK4, fixed steps, forward-mode Jacobians), a
    step-limited Newton (the steps of `ShootingNewton`, an `optimistix` root finder, run
    on whole blocks of lanes by `nash_jax._batched_newton.newton_block`) solves the
    condensed shooting system on a coarser grid, plain Newton steps refine the converged
    lanes on the returned one (`SolverOptions`), and per state the converged guess with
    the lowest `sum_i V_i` is kept. Enables float64 (`jax_enable_x64`).

    **Arguments:**
    - `game`: the game, e.g. `nash_jax.intersection()`.
    - `x0`: initial states `(N, n)` or one state `(n,)`.
    - `t0`: initial time(s) in `[0, T)`, a scalar or `(N,)`; the game is played on `[t0, T]`.
    - `guesses`: constant controls `(G, P)` to start Newton from, or a sequence of such
      tiers: a later tier runs only for the states no earlier tier solved. Default
      `game.guess_controls()`. The `guess_*` outputs index the tiers' rows in order;
      guesses never run have `guess_iterations == 0`.
    - `options`: `SolverOptions` (segments, RK4 steps, iterations, step limit, tolerance).
    - `batch_size`: lanes (state x guess pairs) per compiled Newton round; `None` for all
      lanes at once. Lanes are continuously batched: every `round_iterations` iterations,
      lanes that converged, stalled or used up `max_iterations` leave and pending lanes
      (a state's lanes together) take their slots, so a batch costs the sum of its lanes'
      iterations (within a round every iteration, and every backtracking trial of it,
      computes only the lanes that need it, in chunks of 16), not the slowest lane's.
      With several local devices (`jax.local_devices()`; on CPU one per core, see the
      package docstring) every batch is split over them along the lane axis
      (`jax.sharding`, `nash_jax._devices.device_mesh`), and the lane count of a batch is
      rounded up to a multiple of the device count; with one device nothing changes.
    - `progress`: optional callback `progress(lanes_done, lanes_total)` after each round.

    **Returns:** an `Equilibria` with a leading axis of `N` (also for one state).

    **Raises:** `ValueError` for a wrong shape, a non-finite entry, or `t0` outside `[0, T)`.
    """
    enable_x64()
    if batch_size is not None and (
        isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1
    ):
        raise ValueError(f"solve: `batch_size` must be None or an integer >= 1, got {batch_size!r}")
    x0, t0, tiers = _check_inputs(game, x0, t0, guesses)
    game = float64_game(game)
    guesses = np.concatenate(tiers)
    N, G = x0.shape[0], guesses.shape[0]
    # lanes: state-major, guess-minor
    lane_x0 = np.repeat(x0, G, axis=0)
    lane_t0 = np.repeat(t0, G)
    lane_u = np.tile(guesses, (N, 1))
    # slots: enough for the first tier; later (smaller) tiers queue through them
    slots = _bucket(N * tiers[0].shape[0], batch_size)
    mesh = device_mesh()
    slots = _round_up(slots, mesh)  # every device gets as many lanes
    active = active_components(game)
    sparsity = jacobian_sparsity(game, active)
    y = None
    ok = np.zeros((N, G), dtype=bool)
    values = np.full((N, G, game.n_players), np.nan)
    residual = np.full((N, G), np.inf)
    iterations = np.zeros((N, G), dtype=np.int64)
    first = 0
    for tier in tiers:
        cols = np.arange(first, first + tier.shape[0])
        first += tier.shape[0]
        todo = np.flatnonzero(~ok.any(axis=1))  # states no earlier tier solved
        if todo.size == 0:
            break
        lanes = (todo[:, None] * G + cols[None, :]).reshape(-1)
        rows, c = np.divmod(lanes, G)  # each lane's state and guess
        args = (lane_x0[lanes], lane_t0[lanes])
        y_tier = _map_batches(
            lambda a, b, c: _initial_unknowns(game, options, active, mesh, a, b, c),
            slots, mesh, *args, lane_u[lanes],
        )  # fmt: skip
        y_tier, its = _run_newton(
            game, options, active, mesh, *args, y_tier, slots, progress, rows, sparsity
        )
        y_tier, v, r = _map_batches(
            lambda a, b, c, v: _evaluate(game, options, active, mesh, a, b, c, v, sparsity),
            slots, mesh, *args, y_tier, valid=True,
        )  # fmt: skip
        if y is None:
            y = jax.tree.map(lambda a: np.zeros((N * G, *a.shape[1:]), a.dtype), y_tier)
        _put(y, lanes, y_tier)
        values[rows, c] = v
        residual[rows, c] = r
        iterations[rows, c] = its
        # converged: the residual at the final unknowns is below tol (whether or not
        # Newton saw it before its last step)
        ok[rows, c] = (r < options.tol) & np.all(np.isfinite(v), axis=-1)
    total = np.where(ok, values.sum(-1), np.inf)
    converged = ok.any(axis=1)
    best = np.where(converged, np.argmin(total, axis=1), np.argmin(residual, axis=1))
    y_best = _take(y, np.arange(N) * G + best)
    ts, states, costates, controls, dense_values, res = _map_batches(
        lambda a, b, c: _dense(game, options, active, mesh, a, b, c),
        _round_up(min(slots, _bucket(N, batch_size)), mesh), mesh, x0, t0, y_best,
    )  # fmt: skip
    # the full system must hold too (this also guards the active-component detection)
    converged = converged & (res < options.tol)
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
        guess_values=np.where(ok[..., None], values, np.nan),
        guess_converged=ok,
        guess_residual=residual,
        guess_iterations=iterations,
    )
    return jax.tree.map(jnp.asarray, eq)
