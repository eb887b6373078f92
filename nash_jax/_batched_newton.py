"""`ShootingNewton`'s iterations on a whole block of lanes, computing only the lanes that
still need each piece of work."""

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ._shooting import MultipleShooting, ShootingNewton, ShootingUnknowns


def map_packed(mask: Bool[Array, " lanes"], chunk: int, compute, buffers):
    """`compute(index)` on the lanes where `mask` holds, packed to the front, `chunk` at a
    time: a loop over only the chunks that hold such lanes.

    **Arguments:** `mask`; `chunk`, lanes per call of `compute`; `compute`, which maps
    lane indices `(chunk,)` to a pytree of per-lane results with the structure of
    `buffers`; `buffers`, arrays with a leading lane axis.

    **Returns:** `buffers` with the results of the masked lanes written in; the other
    lanes' entries are left as they are (the last chunk's extra lanes are computed and
    dropped)."""
    order = jnp.argsort(~mask, stable=True)  # masked lanes first, in lane order
    count = jnp.sum(mask)

    def body(i, buffers):
        index = jax.lax.dynamic_slice_in_dim(order, i * chunk, chunk)
        keep = mask[index]
        new = compute(index)

        def write(buffer, value):
            k = keep.reshape(keep.shape + (1,) * (value.ndim - 1))
            return buffer.at[index].set(jnp.where(k, value, buffer[index]))

        return jax.tree.map(write, buffers, new)

    return jax.lax.fori_loop(0, (count + chunk - 1) // chunk, body, buffers)


def newton_block(
    shooting: MultipleShooting,
    solver: ShootingNewton,
    x0: Float[Array, "lanes n"],
    t0: Float[Array, " lanes"],
    y: ShootingUnknowns,
    budget: Int[Array, " lanes"],
    live: Int[Array, ""],
    iterations: int,
    chunk: int,
) -> tuple[
    ShootingUnknowns,
    Bool[Array, " lanes"],
    Bool[Array, " lanes"],
    Int[Array, " lanes"],
    Float[Array, " lanes"],
]:
    """Up to `iterations` of `solver`'s steps on each of the first `live` lanes, as
    `optimistix.root_find(..., max_steps=iterations)` would run them lane by lane, with the
    same arithmetic per lane, but packed: every piece of an iteration (the Newton
    correction, then each backtracking trial) runs only on the lanes that need it, `chunk`
    lanes at a time. Under `vmap`, a loop runs every lane until the slowest is done, and a
    lane that took the full step would wait for one that backtracks four times.

    **Arguments:**

    - `shooting`, `solver`: the shooting system and its Newton solver.
    - `x0`, `t0`, `y`: each lane's initial state, initial time and unknowns.
    - `budget`: each lane's largest number of iterations, if below `iterations`.
    - `live`: lanes from `live` on are returned unchanged, with zero steps.
    - `iterations`: the most iterations of any lane.
    - `chunk`: lanes per vmapped computation; the block's size must be a multiple.

    **Returns:**

    Per lane: the unknowns; converged (the residual at the start of the last step below
    `solver.atol`); stopped (converged, or a non-finite residual); the steps taken; the
    max-abs residual at the start of the last step (`inf` without a step).
    """
    size = x0.shape[0]
    last = len(solver.backtracking) - 1
    state = jax.vmap(lambda _: solver.init(None, None, None, None, None, None, None))(t0)

    def terminate(y_old, state, b):
        """As optimistix's loop: the solver's test on the state after a step from
        `y_old`, and a non-finite `y_old` stops the lane. Returns stop, converged,
        diverged."""
        stop, result = solver.terminate(None, None, None, {"budget": b}, state, None)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(y_old)]))
        converged = finite & stop & (result == optx.RESULTS.successful)
        diverged = finite & (result == optx.RESULTS.nonlinear_divergence)
        return stop | ~finite, converged, diverged

    stop, _, _ = jax.vmap(terminate)(y, state, budget)
    running = (jnp.arange(size) < live) & ~stop
    false = jnp.zeros(size, bool)

    def iteration(_, carry):
        y, state, running, converged, diverged = carry

        def correction(index):
            return jax.vmap(shooting.newton_correction)(
                jax.tree.map(lambda a: a[index], y), (x0[index], t0[index])
            )

        zero = jnp.zeros(size, t0.dtype)
        dy, residual, merit = map_packed(
            running, chunk, correction, (jax.tree.map(jnp.zeros_like, y), zero, zero)
        )
        step_size, lengths = jax.vmap(solver.trial_lengths)(dy)

        def trial(k, carry):
            index, pending = carry

            def accepted(lanes):
                return jax.vmap(solver.accepts, in_axes=(None, 0, 0, 0, 0, 0))(
                    shooting, *jax.tree.map(lambda a: a[lanes], (y, dy, lengths[:, k], merit)),
                    (x0[lanes], t0[lanes]),
                )

            ok = map_packed(pending, chunk, accepted, false)
            return jnp.where(pending & ok, k, index), pending & ~ok

        # lanes that pass no longer trial take the shortest, untried
        index, pending = jax.lax.fori_loop(
            0, last, trial, (jnp.zeros(size, jnp.int32), running)
        )
        index = jnp.where(pending, last, index)
        length = jnp.take_along_axis(lengths, index[:, None], axis=1)[:, 0]
        new_y = jax.tree.map(
            lambda a, b: jnp.where(
                running.reshape((-1,) + (1,) * (a.ndim - 1)),
                a + length.reshape((-1,) + (1,) * (a.ndim - 1)) * b,
                a,
            ),
            y, dy,
        )
        stepped = eqx.tree_at(
            lambda s: (s.residual, s.step_size, s.step),
            state,
            (residual, length * step_size, state.step + 1),
        )
        state = jax.tree.map(lambda new, old: jnp.where(running, new, old), stepped, state)
        stop, done, bad = jax.vmap(terminate)(y, state, budget)
        converged = converged | (running & done)
        diverged = diverged | (running & bad)
        return new_y, state, running & ~stop, converged, diverged

    y, state, _, converged, diverged = jax.lax.fori_loop(
        0, iterations, iteration, (y, state, running, false, false)
    )
    return y, converged, converged | diverged, state.step, state.residual
