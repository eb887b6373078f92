"""Newton's method on the shooting system, written once: the step (the condensed
correction, scaled so that no unknown moves by more than `max_step`, then Armijo
backtracking) is `ShootingNewton`'s, an `optimistix` root finder for one lane;
`newton_block` runs the same steps on a whole block of lanes, computing only the lanes that
still need each piece of work; `newton_steps` and `newton_polish` take its step without
backtracking from a start close to the root (the refinement of `solve`, the polish of
`differentiable_equilibrium`)."""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int, Scalar

from ._shooting import MultipleShooting, ShootingLinearisation, ShootingUnknowns


class _ShootingNewtonState(eqx.Module):
    residual: Scalar
    step_size: Scalar
    step: Array


class ShootingNewton(optx.AbstractRootFinder):
    """Newton's method for a `MultipleShooting` system, with step-length control.

    Each step takes the condensed Newton correction, scaled down so that no unknown moves
    by more than `max_step`, then backtracks: of the trial lengths `backtracking`, tried
    longest first (one segment sweep each), it takes the first that lowers the sum of
    squared residuals by the Armijo fraction, else the shortest (untried). Step control is
    what keeps Newton in the basin of the equilibrium its guess points at (SPEC.md:
    undamped Newton jumps between equilibria). Terminates once the max-abs residual is
    below `atol`.

    Pass the system as `options={"shooting": MultipleShooting(...)}` to
    `optimistix.root_find`, with `fn = shooting.residual` and `args = (x0, t0)`.
    `solve` runs the same steps, from `trial_lengths` and `accepts`, on whole blocks of
    lanes (`newton_block`).
    """

    rtol: float
    atol: float
    max_step: float = 20.0
    backtracking: tuple[float, ...] = (1.0,)
    armijo: float = 1e-4
    norm: Any = optx.max_norm

    def trial_lengths(self, dy: ShootingUnknowns) -> tuple[Scalar, Float[Array, " trials"]]:
        """The size (`norm`) of the correction `dy`, and the step lengths to try: the
        `backtracking` fractions of `dy` scaled to at most `max_step`."""
        size = self.norm(dy)
        scale = jnp.minimum(1.0, self.max_step / size)
        return size, scale * jnp.asarray(self.backtracking)

    def accepts(
        self, shooting: "MultipleShooting", y: ShootingUnknowns, dy: ShootingUnknowns,
        length: Scalar, merit: Scalar, args,
    ) -> Array:
        """Whether the step `y + length dy` passes the Armijo test against the sum of
        squared residuals `merit` at `y` (one segment sweep)."""
        trial = jax.tree.map(lambda a, b: a + length * b, y, dy)
        defects, terminal = shooting.residual(trial, args)
        m = jnp.sum(defects**2) + jnp.sum(terminal**2)
        m = jnp.where(jnp.isfinite(m), m, jnp.inf)
        return m <= (1.0 - 2 * self.armijo * length) * merit

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        del fn, y, args, options, f_struct, aux_struct, tags
        inf = jnp.array(jnp.inf)
        return _ShootingNewtonState(residual=inf, step_size=inf, step=jnp.array(0))

    def step(self, fn, y, args, options, state, tags):
        del fn, tags
        shooting: MultipleShooting = options["shooting"]
        dy, residual, merit = shooting.newton_correction(y, args)
        size, lengths = self.trial_lengths(dy)
        last = len(self.backtracking) - 1

        def next_trial(carry):
            index, _ = carry
            ok = self.accepts(shooting, y, dy, lengths[index], merit, args)
            index = jnp.where(ok, index, index + 1)
            return index, ok | (index == last)

        index, _ = jax.lax.while_loop(
            lambda carry: ~carry[1], next_trial, (jnp.array(0), jnp.array(last == 0))
        )
        length = lengths[index]
        new_y = jax.tree.map(lambda a, b: a + length * b, y, dy)
        new_state = _ShootingNewtonState(
            residual=residual, step_size=length * size, step=state.step + 1
        )
        return new_y, new_state, None

    def terminate(self, fn, y, args, options, state, tags):
        del fn, y, args, tags
        done = state.residual < self.atol
        bad = ~jnp.isfinite(state.residual) & (state.step > 0)
        result = optx.RESULTS.where(
            bad, optx.RESULTS.nonlinear_divergence, optx.RESULTS.successful
        )
        stop = done | bad
        budget = options.get("budget")  # a per-lane cap below `max_steps`, if given
        if budget is not None:
            spent = ~stop & (state.step >= budget)
            result = optx.RESULTS.where(
                spent, optx.RESULTS.nonlinear_max_steps_reached, result
            )
            stop = stop | spent
        return stop, result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {"residual": state.residual}


def solve_shooting(
    shooting: MultipleShooting,
    y0: ShootingUnknowns,
    x0: Float[Array, " state"],
    t0: Float[Array, ""],
    solver: ShootingNewton,
    max_steps: int,
    budget: Int[Array, ""] | None = None,
) -> optx.Solution:
    """Run `solver` on the shooting system from `y0` (one lane; `vmap` it), for at most
    `max_steps` iterations, or `budget` (traced, per lane) where that is smaller."""
    options = {"shooting": shooting}
    if budget is not None:
        options["budget"] = budget
    return optx.root_find(
        shooting.residual,
        solver,
        y0,
        args=(x0, t0),
        options=options,
        max_steps=max_steps,
        throw=False,
    )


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
    full_step: Bool[Array, ""] | None = None,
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
    - `full_step`: if true (a traced flag, so one program serves both), every step is the
      correction at most `max_step` long, without the line search: what `solver` with
      `backtracking=(1.0,)` takes, for starts whose first step must not be cut (a start
      from a nearby state's root, with an inconsistent first segment).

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
        searching = running if full_step is None else running & ~full_step
        index, pending = jax.lax.fori_loop(
            0, last, trial, (jnp.zeros(size, jnp.int32), searching)
        )
        index = jnp.where(pending, last, index)
        length = jnp.take_along_axis(lengths, index[:, None], axis=1)[:, 0]
        if full_step is not None:  # trial_lengths' scale: the whole correction, limited
            length = jnp.where(full_step, jnp.minimum(1.0, solver.max_step / step_size), length)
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


def _limited(dy: ShootingUnknowns, max_step: float) -> Scalar:
    """The step length that moves no unknown by more than `max_step` (at most 1)."""
    return jnp.minimum(1.0, max_step / optx.max_norm(dy))


def newton_steps(
    shooting: MultipleShooting,
    y: ShootingUnknowns,
    args,
    iterations: int,
    max_step: float = float("inf"),
) -> ShootingUnknowns:
    """`iterations` Newton steps on one lane's shooting system, each scaled to at most
    `max_step` per unknown, no backtracking (for a start close to the root, where
    Newton converges quadratically: `solve`'s refinement of a root of its coarser search
    system)."""

    def step(_, y):
        dy, _, _ = shooting.newton_correction(y, args)
        length = _limited(dy, max_step)
        return jax.tree.map(lambda a, b: a + length * b, y, dy)

    return jax.lax.fori_loop(0, iterations, step, y)


class _PolishCarry(eqx.Module):
    y: ShootingUnknowns  # the last point evaluated
    lin: ShootingLinearisation  # the condensed Jacobian there
    residual: Scalar  # the max-abs residual there
    y_next: ShootingUnknowns  # the next point to evaluate
    evaluations: Array
    done: Array


def newton_polish(
    shooting: MultipleShooting,
    y0: ShootingUnknowns,
    args,
    *,
    tol: float,
    max_iterations: int,
    max_step: float,
) -> tuple[ShootingUnknowns, ShootingLinearisation, Scalar, Int[Array, ""]]:
    """Newton steps (at most `max_step` per unknown, no backtracking) on one lane's
    shooting system from `y0` until the max-abs residual is below `tol`, or
    `max_iterations` steps.

    As `ShootingNewton`, it takes the step from the first point whose residual is below
    `tol` too: the returned root is then accurate to about the square of `tol` (roundoff
    permitting). The linearisation returned is the one of that last point evaluated (one
    converged Newton step away, a relative difference of the order of `tol`), which the
    implicit derivative of the root reuses.

    **Returns:** `(y, linearisation, residual, steps)`, `residual` the max-abs residual
    of the last point evaluated (before the final step).
    """
    zeros_lin = jax.eval_shape(lambda: shooting.linearise(y0, args)[0])
    zeros_lin = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), zeros_lin)

    def body(c: _PolishCarry) -> _PolishCarry:
        y = c.y_next
        lin, defects, terminal = shooting.linearise(y, args)
        residual = jnp.maximum(jnp.max(jnp.abs(defects)), jnp.max(jnp.abs(terminal)))
        residual = jnp.where(jnp.isfinite(residual), residual, jnp.inf)
        done = (residual < tol) | (c.evaluations >= max_iterations) | ~jnp.isfinite(residual)
        dy = lin.correction(defects, terminal)
        length = _limited(dy, max_step)
        y_next = jax.tree.map(lambda a, b: a + length * b, y, dy)
        return _PolishCarry(y, lin, residual, y_next, c.evaluations + 1, done)

    x0 = args[0]
    inf = jnp.asarray(jnp.inf, x0.dtype)
    init = _PolishCarry(y0, zeros_lin, inf, y0, jnp.array(0), jnp.array(False))
    out = jax.lax.while_loop(lambda c: ~c.done, body, init)
    converged = out.residual < tol
    y = jax.tree.map(lambda a, b: jnp.where(converged, a, b), out.y_next, out.y)
    return y, out.lin, out.residual, out.evaluations - 1 + converged
