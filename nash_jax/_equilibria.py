"""The `Equilibria` pytree returned by `nash_jax.solve`."""

import enum

import equinox as eqx
from jaxtyping import Array, Bool, Float, Int


class GuessStatus(enum.IntEnum):
    """Why a start of `solve` ended (`Equilibria.guess_status`), as optimistix's `RESULTS`
    per batch element.

    - `CONVERGED`: its residual on the returned discretisation is below `tol`.
    - `MAX_ITERATIONS`: used up `SolverOptions.max_iterations` Newton iterations.
    - `DIVERGED`: a non-finite residual, or Newton's divergence test.
    - `STALLED`: stopped because its residual stopped falling while another start of its
      state had converged (`SolverOptions.stall_iterations`).
    - `UNREFINED`: converged on the search discretisation but not after the refinement on
      the returned one.
    - `NOT_RUN`: never started (a later tier or a warm start the state did not need).
    """

    CONVERGED = 0
    MAX_ITERATIONS = 1
    DIVERGED = 2
    STALLED = 3
    UNREFINED = 4
    NOT_RUN = 5


class Equilibria(eqx.Module):
    """Open-loop Nash equilibria of a batch of `N` initial states.

    Per state, the converged equilibrium with the lowest `V_1 + ... + V_P` over every start
    of the search (`solve`): the cold guesses (constant controls, in tiers, carried through
    the game's continuation where it has one) and the warm starts from the equilibria of
    the nearest states of the batch. A state with no converged start has `converged=False`
    and NaN `values`; its trajectories are those of the start with the smallest residual,
    kept for diagnosis only. Why each start ended is in `guess_status` (`GuessStatus`).

    Fields (`N` states, `S` starts, `K` grid points, `P` players, `n` state entries):
    - `x0 (N, n)`, `t0 (N,)`: the games solved, on `[t0, T]`.
    - `values (N, P)`: each player's cost `V_i` (lower is better).
    - `converged (N,)`: whether any start converged.
    - `residual (N,)`: max-abs shooting residual of the returned solution (continuity of
      states and co-states at the segment joins, terminal co-state condition; the initial
      state and the control law hold exactly by construction).
    - `guess (N,)`: index of the winning start: the first of the converged starts whose
      `V_1 + ... + V_P` agrees with the lowest to `DISTINCT_RTOL` (the first start that
      found the kept equilibrium); of the lowest residual where none converged.
    - `distinct (N,)`: how many distinct equilibria (`V_1 + ... + V_P` apart by more than
      `nash_jax._solver._solve.DISTINCT_RTOL`) the converged starts found.
    - `confident (N,)`: converged, and at least two of its starts converged (not counting
      the improvement starts, `SolverOptions.improvement_neighbours`, which are seeded
      by the neighbours' winners). `False` where a single start found an equilibrium:
      another start might have found a lower one, so such a state deserves a second look
      (more guesses, or a batch with more neighbouring states).
    - `discretisation_error (N,)`: an estimate of the relative error of `values` due to
      the fixed RK4 grid (`steps_per_segment`): the largest change of any `V_i`, relative
      to `max(|V_i|, 1)`, when the returned solution's segments are integrated again with
      half the step. NaN where unconverged. Above about `1e-3` the grid does not resolve
      the game (e.g. a sharp collision penalty) and its equilibria may be ranked wrongly;
      `solve` refines the grid of such states (`SolverOptions.discretisation_rtol`), so a
      state still above it had used up `SolverOptions.max_refinements` (docs/SOLVER.md,
      "Choosing the discretisation").
    - `steps_per_segment (N,)`: the RK4 steps per shooting segment of the grid each
      state's solution satisfies (`values`, `residual`): `SolverOptions.steps_per_segment`,
      or a multiple of it where `solve` refined the grid. The trajectories are on the
      grid of `SolverOptions.steps_per_segment` for every state (a refined solution at
      every other, or every fourth, of its steps), so all states share `K`. 0 in files
      written before it existed.
    - `ts (N, K)`: time grid over `[t0, T]` (every RK4 step).
    - `states (N, K, n)`, `costates (N, K, P, n)` (player `i`'s co-state on the joint state,
      SPEC.md's sign), `controls (N, K, m)` (`m = game.control_dim` entries).
    - `guess_values (N, S, P)`, `guess_converged (N, S)`, `guess_residual (N, S)`,
      `guess_iterations (N, S)` (Newton iterations over every stage the start ran in),
      `guess_status (N, S)` (a `GuessStatus`): the same for every start, so no failure is
      hidden. Starts `0 .. G-1` are the `G` guesses (all tiers' rows in order), the rest
      the warm starts.
    - `guess_source (N, S)`: for a warm start, the state whose equilibrium seeded it; -1
      for the guesses and for warm starts not run.
    """

    x0: Float[Array, "N n"]
    t0: Float[Array, " N"]
    values: Float[Array, "N P"]
    converged: Bool[Array, " N"]
    residual: Float[Array, " N"]
    guess: Int[Array, " N"]
    ts: Float[Array, "N K"]
    states: Float[Array, "N K n"]
    costates: Float[Array, "N K P n"]
    controls: Float[Array, "N K m"]
    distinct: Int[Array, " N"]
    confident: Bool[Array, " N"]
    discretisation_error: Float[Array, " N"]
    steps_per_segment: Int[Array, " N"]
    guess_values: Float[Array, "N S P"]
    guess_converged: Bool[Array, "N S"]
    guess_residual: Float[Array, "N S"]
    guess_iterations: Int[Array, "N S"]
    guess_status: Int[Array, "N S"]
    guess_source: Int[Array, "N S"]
