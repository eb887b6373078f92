"""Multiple shooting for the Pontryagin BVP: residual, block Jacobians condensed, trajectories."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, Scalar

from .._game import AbstractGame
from .._pmp import equilibrium_controls, terminal_costates
from ._integrate import segment_flow, segment_flow_and_jacobian, segment_trajectory, unpack
from ._linear import solve_lane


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
    the terminal block. `linearise` eliminates the node corrections (condensing:
    `ShootingLinearisation`), which leaves one `(m, m)` solve in the initial co-states per
    Newton step (`newton_correction`).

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

    `traced_steps`, if given (an integer array, inside a compiled program), replaces
    `steps_per_segment` in the flows and the trajectory's end points (not in the saved
    steps of `trajectory(save_steps=True)` / `dense_output`, whose shapes it sets): one
    compiled program then serves the Newton search's coarser grid and the returned one
    (`solve`'s Newton rounds and evaluation), instead of one per step count.
    """

    game: AbstractGame
    num_segments: int = eqx.field(static=True)
    steps_per_segment: int = eqx.field(static=True)
    active: tuple[int, ...] | None = eqx.field(static=True, default=None)
    jacobian: str = eqx.field(static=True, default="forward")
    sparsity: tuple[tuple[int, ...], ...] | None = eqx.field(static=True, default=None)
    traced_steps: Int[Array, ""] | None = None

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

    def _steps(self, save_steps: bool = False):
        """RK4 steps per segment: `traced_steps` where given, except for saved steps."""
        if self.traced_steps is None or save_steps:
            return self.steps_per_segment
        return self.traced_steps

    def _flow(self, w, h):
        return segment_flow(self.game, w, h, self._steps(), self.active)

    def _flow_and_jacobian(self, w, h):
        if self.jacobian == "variational":
            return segment_flow_and_jacobian(
                self.game, w, h, self._steps(), self.active, self.sparsity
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

    def linearise(
        self, y: ShootingUnknowns, args, free: tuple[int, ...] | None = None
    ) -> tuple["ShootingLinearisation", Array, Array]:
        """The condensed Jacobian of the system at `y`, and the residual there:
        `(linearisation, continuity defects (M-1, a), terminal defect (m,))`.

        `free`, if given, restricts the Jacobian to those components of the system's
        co-states (indices into its BVP state, all `>= n`): the segment Jacobians are
        taken in those directions only, and the linearisation's rows and unknowns are
        theirs (all of them unknowns at `t0`). That is the exact Newton system in them
        when nothing else depends on them (the entries `active_components` leaves out,
        given a solved active system): `solve`'s dense pass recovers them so."""
        x0, t0 = args
        zs = self.node_states(y, x0)
        h = self.segment_duration(t0)
        n = x0.shape[0]
        d = zs.shape[-1]

        if free is None:
            ends, jacs = jax.vmap(self._flow_and_jacobian, in_axes=(0, None))(zs, h)
            rows, terminal_rows = slice(None), slice(None)
            unknown0 = np.arange(n, d)  # the co-states at t0
        else:
            rows = np.asarray(free)
            if np.any(rows < n) or np.any(rows >= d):
                raise ValueError(f"linearise: `free` must lie in [{n}, {d}), got {free}")

            def flow_and_jacobian(z):
                def flow(v):
                    end = self._flow(z.at[rows].set(v), h)
                    return end[rows], end

                return jax.jacfwd(flow, has_aux=True)(z[rows])[::-1]

            ends, jacs = jax.vmap(flow_and_jacobian)(zs)
            terminal_rows = rows - n
            unknown0 = np.arange(rows.size)  # all free entries are unknowns at t0
        defects = ends[:-1] - zs[1:]
        terminal = self.terminal_residual(ends[-1])
        c_jac = jax.jacfwd(self.terminal_residual)(ends[-1])[terminal_rows][:, rows]
        lin = ShootingLinearisation.condense(jacs, c_jac, unknown0)
        return lin, defects, terminal

    def newton_correction(
        self, y: ShootingUnknowns, args, free: tuple[int, ...] | None = None
    ) -> tuple[ShootingUnknowns, Scalar, Scalar]:
        """The full Newton correction at `y`, and the max-abs residual and the sum of
        squared residuals there (`free`: the correction in those co-state components
        only, the other unknowns stay; see `linearise`)."""
        lin, defects, terminal = self.linearise(y, args, free)
        if free is None:
            dy = lin.correction(defects, terminal)
        else:
            rows = np.asarray(free)
            n = args[0].shape[0]
            part = lin.correction(defects[:, rows], terminal[rows - n])
            dy = ShootingUnknowns(
                jnp.zeros(y.costates0.size, part.costates0.dtype).at[rows - n].set(part.costates0),
                jnp.zeros_like(y.nodes).at[:, rows].set(part.nodes),
            )
        residual = jnp.maximum(jnp.max(jnp.abs(defects)), jnp.max(jnp.abs(terminal)))
        merit = jnp.sum(defects**2) + jnp.sum(terminal**2)
        return ShootingUnknowns(dy.costates0.reshape(y.costates0.shape), dy.nodes), residual, merit

    def trajectory(
        self, y: ShootingUnknowns, x0: Float[Array, " n"], t0: Float[Array, ""], save_steps: bool
    ) -> tuple[Array, Float[Array, " players"], Scalar]:
        """The system's solution from `y`: `(zs, values, residual)`, `zs` every segment's
        BVP states (`(M, steps + 1, a)` with `save_steps`, else its end points), each
        player's value (running losses integrated as RK4 quadrature states, plus the
        terminal loss) and the max-abs residual (`inf` where not finite)."""
        zs0 = self.node_states(y, x0)
        h = self.segment_duration(t0)
        zs, costs = jax.vmap(
            lambda z: segment_trajectory(
                self.game, z, h, self._steps(save_steps), save_steps, self.active
            )
        )(zs0)
        defects = zs[:-1, -1] - zs0[1:]
        terminal = self.terminal_residual(zs[-1, -1])
        residual = jnp.maximum(jnp.max(jnp.abs(defects)), jnp.max(jnp.abs(terminal)))
        residual = jnp.where(jnp.isfinite(residual), residual, jnp.inf)
        x_end = zs[-1, -1, : self.game.state_dim]
        values = jnp.sum(costs, axis=0) + self.game.terminal_loss(x_end)
        return zs, values, residual

    def dense_output(
        self, y: ShootingUnknowns, x0: Float[Array, " n"], t0: Float[Array, ""]
    ) -> tuple[Array, Array, Array, Array, Float[Array, " players"], Scalar]:
        """The solution from `y` (of the full system, `active=None`) at every RK4 step:
        `(ts (K,), states (K, n), costates (K, P, n), controls (K, m), values (P,),
        residual)`."""
        if self.active is not None:
            raise ValueError("dense_output: the shooting system must be the full one (`active=None`)")
        game = self.game
        zs, values, residual = self.trajectory(y, x0, t0, save_steps=True)
        # each segment's last point repeats the next segment's first; keep the final one
        z = jnp.concatenate([zs[:, :-1].reshape(-1, zs.shape[-1]), zs[-1, -1:]])
        x, lam = unpack(game, z)
        u = jax.vmap(lambda xi, li: equilibrium_controls(game, xi, li))(x, lam)
        ts = jnp.linspace(t0, game.horizon, z.shape[0])
        return ts, x, lam, u, values, residual


class ShootingLinearisation(eqx.Module):
    """The shooting Jacobian at a point, condensed (the structure every Newton step and
    every implicit derivative of `nash_jax` uses).

    With segment Jacobians `G_j`, the node corrections follow from the correction `a` of
    the unknowns at `t0` and the defects `r_j`: `dz_0 = S_0 a`, `dz_{j+1} = G_j dz_j + r_j`,
    so `dz_j = S_j a + s_j`; the terminal condition then leaves one `(q, q)` solve in `a`,
    `K a = -(c + C G_{M-1} s_{M-1})`, `K = C G_{M-1} S_{M-1}`.

    - `jacs`: the segment Jacobians `G_j`, `(M, k, k)`.
    - `c_jac`: the terminal block `C`, `(q, k)`.
    - `S_rest`: `S_1 .. S_{M-1}`, `(M-1, k, q)`.
    - `K`: `(q, q)`.
    """

    jacs: Float[Array, "segments k k"]
    c_jac: Float[Array, "q k"]
    S_rest: Float[Array, "segments-1 k q"]
    K: Float[Array, "q q"]

    @staticmethod
    def condense(jacs, c_jac, unknown0) -> "ShootingLinearisation":
        """From the segment Jacobians, the terminal block and the components `unknown0`
        (of the `k`) that are unknown at `t0`."""
        size, q = jacs.shape[-1], len(unknown0)
        S0 = jnp.zeros((size, q), jacs.dtype).at[np.asarray(unknown0), np.arange(q)].set(1.0)

        def propagate(S, G):
            nxt = G @ S
            return nxt, nxt

        S_last, S_rest = jax.lax.scan(propagate, S0, jacs[:-1])
        return ShootingLinearisation(jacs, c_jac, S_rest, c_jac @ (jacs[-1] @ S_last))

    def correction(
        self, defects: Float[Array, "segments-1 k"], terminal: Float[Array, " q"]
    ) -> ShootingUnknowns:
        """The `dy` with `F_y dy = -(defects, terminal)`. Linear in the right-hand side,
        so JAX transposes it for reverse mode."""

        def propagate(s, inputs):
            G, r = inputs
            nxt = G @ s + r
            return nxt, nxt

        s0 = jnp.zeros(self.jacs.shape[-1], defects.dtype)
        s_last, s_rest = jax.lax.scan(propagate, s0, (self.jacs[:-1], defects))
        k = terminal + self.c_jac @ (self.jacs[-1] @ s_last)
        a = solve_lane(self.K, -k)  # see _linear.py
        dnodes = jnp.einsum("jdp,p->jd", self.S_rest, a) + s_rest
        return ShootingUnknowns(a, dnodes)
