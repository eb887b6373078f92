"""Multiple shooting for the Pontryagin BVP: residual, block Jacobians, condensed Newton."""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int, Scalar

from ._game import AbstractGame
from ._integrate import segment_flow, segment_flow_and_jacobian
from ._pmp import terminal_costates


class ShootingUnknowns(eqx.Module):
    """The unknowns of the shooting system.

    - `costates0`: the (active) co-state entries at `t0`, `(m,)`; the state at `t0` is
      given.
    - `nodes`: the (active components of the) joint BVP state `(x, lambda)` at the start
      of segments `1..M-1`, `(M - 1, n + m)`.
    """

    costates0: Float[Array, " m"]
    nodes: Float[Array, "segments-1 a"]


class MultipleShooting(eqx.Module):
    """The shooting system of one game on `M` equal segments of `[t0, T]`.

    The residual is the continuity defect of every segment join and the terminal co-state
    condition `lambda_i(T) + grad_x g_i(x(T))`. The Jacobian is block bidiagonal: one
    `(a, a)` block per segment flow (forward mode through diffrax), identity blocks, and
    the terminal block. `newton_correction` eliminates the node corrections (condensing),
    which leaves one `(m, m)` solve in the initial co-states per Newton step.

    `active` (from `nash_jax.active_components`) restricts the system to the components
    of `z = (x, lambda)` the trajectory depends on (`a = n + m` of them); `None` keeps all
    `n + P n`.

    `jacobian` says how the segment Jacobians are taken; both give the RK4 flow's own
    Jacobian, to roundoff. `"forward"`: `jax.jacfwd` through the flow. `"variational"`:
    RK4 on the variational equation (`segment_flow_and_jacobian`). Which is faster depends
    on how XLA fuses the field: for the intersection game the variational one is faster
    on the active system and slower on the full one (measured by
    `benchmarks/newton_round.py`; docs/SOLVER.md, 'Multiple shooting'); `solve` uses it
    for the Newton iterations on the active system. `sparsity`
    (`nash_jax.jacobian_sparsity` of the `active` components) lets the variational one
    take the field's Jacobian with one tangent per group of columns that share no row;
    `None`: one per column.
    """

    game: AbstractGame
    num_segments: int = eqx.field(static=True)
    steps_per_segment: int = eqx.field(static=True)
    active: tuple[int, ...] | None = eqx.field(static=True, default=None)
    jacobian: str = eqx.field(static=True, default="forward")
    sparsity: tuple[tuple[int, ...], ...] | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.jacobian not in ("forward", "variational"):
            raise ValueError(
                f"MultipleShooting: `jacobian` must be 'forward' or 'variational', got "
                f"{self.jacobian!r}"
            )

    def _costate_index(self):
        """Indices of the active co-state entries in the flat `(P n,)` co-states."""
        n, P = self.game.state_dim, self.game.n_players
        if self.active is None:
            return np.arange(P * n)
        return np.asarray(self.active[n:]) - n

    def reduce(self, z: Float[Array, "... bvp"]) -> Float[Array, "... a"]:
        """The active components of full BVP states."""
        return z if self.active is None else z[..., np.asarray(self.active)]

    def expand(self, w: Float[Array, "... a"], z: Float[Array, "... bvp"]) -> Array:
        """Full BVP states `z` with their active components replaced by `w`."""
        return w if self.active is None else z.at[..., np.asarray(self.active)].set(w)

    def segment_duration(self, t0):
        return (self.game.horizon - t0) / self.num_segments

    def node_states(self, y: ShootingUnknowns, x0) -> Float[Array, "segments a"]:
        return jnp.concatenate([jnp.concatenate([x0, y.costates0])[None], y.nodes])

    def _flow(self, w, h):
        return segment_flow(self.game, w, h, self.steps_per_segment, self.active)

    def _flow_and_jacobian(self, w, h):
        if self.jacobian == "variational":
            return segment_flow_and_jacobian(
                self.game, w, h, self.steps_per_segment, self.active, self.sparsity
            )
        jac, end = jax.jacfwd(lambda v: (self._flow(v, h),) * 2, has_aux=True)(w)
        return end, jac

    def terminal_residual(self, w_end: Float[Array, " a"]) -> Float[Array, " m"]:
        n = self.game.state_dim
        x, lam = w_end[:n], w_end[n:]
        target = terminal_costates(self.game, x).reshape(-1)[self._costate_index()]
        return lam - target

    def residual(self, y: ShootingUnknowns, args) -> tuple[Array, Array]:
        """`(continuity defects (M-1, a), terminal defect (m,))`."""
        x0, t0 = args
        zs = self.node_states(y, x0)
        ends = jax.vmap(self._flow, in_axes=(0, None))(zs, self.segment_duration(t0))
        return ends[:-1] - zs[1:], self.terminal_residual(ends[-1])

    def newton_correction(
        self, y: ShootingUnknowns, args, free: tuple[int, ...] | None = None
    ) -> tuple[ShootingUnknowns, Scalar, Scalar]:
        """The full Newton correction at `y`, and the max-abs residual and the sum of
        squared residuals there.

        `free`, if given, restricts the correction to those components of the system's
        co-states (indices into its BVP state, all `>= n`): the segment Jacobians are
        taken in those directions only, the other unknowns stay. That is the exact Newton
        step in them when nothing else depends on them (the entries `active_components`
        leaves out, given a solved active system): `solve`'s dense pass recovers them so."""
        x0, t0 = args
        zs = self.node_states(y, x0)
        h = self.segment_duration(t0)
        n = x0.shape[0]
        d = zs.shape[-1]

        if free is None:
            ends, jacs = jax.vmap(self._flow_and_jacobian, in_axes=(0, None))(zs, h)
            rows, terminal_rows = slice(None), slice(None)
            unknown0 = np.arange(n, d)  # the co-states at t0
            size = d
        else:
            rows = np.asarray(free)
            if np.any(rows < n) or np.any(rows >= d):
                raise ValueError(f"newton_correction: `free` must lie in [{n}, {d}), got {free}")

            def flow_and_jacobian(z):
                def flow(v):
                    end = self._flow(z.at[rows].set(v), h)
                    return end[rows], end

                return jax.jacfwd(flow, has_aux=True)(z[rows])[::-1]

            ends, jacs = jax.vmap(flow_and_jacobian)(zs)
            terminal_rows = rows - n
            unknown0 = np.arange(rows.size)  # all free entries are unknowns at t0
            size = rows.size
        defects = ends[:-1] - zs[1:]
        c = self.terminal_residual(ends[-1])
        c_jac = jax.jacfwd(self.terminal_residual)(ends[-1])[terminal_rows][:, rows]
        sub = defects[:, rows]
        k0 = unknown0.size
        # dz_j = S_j a + s_j with dz_0 = (0, a); dz_{j+1} = G_j dz_j + defect_j.
        S0 = jnp.zeros((size, k0), zs.dtype).at[unknown0, np.arange(k0)].set(1.0)
        s0 = jnp.zeros(size, zs.dtype)

        def propagate(carry, inputs):
            S, s = carry
            G, r = inputs
            nxt = (G @ S, G @ s + r)
            return nxt, nxt

        (S_last, s_last), (S_rest, s_rest) = jax.lax.scan(
            propagate, (S0, s0), (jacs[:-1], sub)
        )
        K = c_jac @ (jacs[-1] @ S_last)
        k = c[terminal_rows] + c_jac @ (jacs[-1] @ s_last)
        a = jnp.linalg.solve(K, -k)
        dnodes = jnp.einsum("jdp,p->jd", S_rest, a) + s_rest
        residual = jnp.maximum(jnp.max(jnp.abs(defects)), jnp.max(jnp.abs(c)))
        merit = jnp.sum(defects**2) + jnp.sum(c**2)
        if free is not None:
            a = jnp.zeros(y.costates0.size, a.dtype).at[terminal_rows].set(a)
            dnodes = jnp.zeros_like(y.nodes).at[:, rows].set(dnodes)
        return ShootingUnknowns(a.reshape(y.costates0.shape), dnodes), residual, merit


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
    lanes (`nash_jax._batched_newton`).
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


