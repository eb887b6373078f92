"""The `Equilibria` pytree returned by `nash_jax.solve`."""

import equinox as eqx
from jaxtyping import Array, Bool, Float, Int


class Equilibria(eqx.Module):
    """Open-loop Nash equilibria of a batch of `N` initial states.

    Per state, the converged equilibrium with the lowest `V_1 + ... + V_P` over the initial
    guesses that converged. A state with no converged guess has `converged=False` and NaN
    `values`; its trajectories are those of the guess with the smallest residual, kept for
    diagnosis only. A guess that did not converge used up `max_iterations`, diverged
    (infinite `guess_residual`), or was stopped as stalled after another guess of its
    state converged (`SolverOptions.stall_iterations`; finite residual, fewer iterations).

    Fields (`N` states, `G` guesses, `K` grid points, `P` players, `n` state entries):
    - `x0 (N, n)`, `t0 (N,)`: the games solved, on `[t0, T]`.
    - `values (N, P)`: each player's cost `V_i` (lower is better).
    - `converged (N,)`: whether any guess converged.
    - `residual (N,)`: max-abs shooting residual of the returned solution (continuity of
      states and co-states at the segment joins, terminal co-state condition; the initial
      state and the control law hold exactly by construction).
    - `guess (N,)`: index of the winning guess (of the lowest residual where none
      converged).
    - `ts (N, K)`: time grid over `[t0, T]` (every RK4 step).
    - `states (N, K, n)`, `costates (N, K, P, n)` (player `i`'s co-state on the joint state,
      SPEC.md's sign), `controls (N, K, P)`.
    - `guess_values (N, G, P)`, `guess_converged (N, G)`, `guess_residual (N, G)`,
      `guess_iterations (N, G)`: the same for every guess, so no failure is hidden.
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
    controls: Float[Array, "N K P"]
    guess_values: Float[Array, "N G P"]
    guess_converged: Bool[Array, "N G"]
    guess_residual: Float[Array, "N G"]
    guess_iterations: Int[Array, "N G"]
