"""Pontryagin's conditions of an `AbstractGame`, derived by autodiff.

Sign convention (the paper's): `H_i = lambda_i^T f(x, u) - l_i(x, u_i)`, each player's
control maximises its Hamiltonian, `lambda_i' = -grad_x H_i` and
`lambda_i(T) = -grad_x g_i(x(T))`. `lambda_i` is player `i`'s co-state on the joint state,
so the co-states of all players form a `(P, n)` array.
"""

import equinox as eqx
import jax
import jax.scipy.linalg
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._game import AbstractGame

_PROJECTED_NEWTON_ITERATIONS = 8


def hamiltonians(
    game: AbstractGame,
    x: Float[Array, " state"],
    costates: Float[Array, "players state"],
    u: Float[Array, " controls"],
) -> Float[Array, " players"]:
    """Every player's Hamiltonian `H_i = lambda_i^T f(x, u) - l_i(x, u_i)`.

    **Arguments:**
    - `game`: the game.
    - `x`: joint state `(n,)`.
    - `costates`: co-states `(P, n)`, row `i` is player `i`'s.
    - `u`: the joint control vector `(m,)`.

    **Returns:** `(P,)` Hamiltonians.
    """
    # An elementwise product, not `@`: batched tiny matmuls are slow on CPU under vmap.
    return jnp.sum(costates * game.dynamics(x, u), axis=-1) - game.running_loss(x, u)


def control_owners(game: AbstractGame) -> np.ndarray:
    """For each control entry `j`, the player who owns it, `(m,)` (static)."""
    owner = np.empty(game.control_dim, dtype=int)
    for i, entries in enumerate(game.player_controls):
        owner[list(entries)] = i
    return owner


def _own_hamiltonian_derivatives(game, x, costates, u):
    """`dH_{o(j)}/du_j` for every control entry `j` (owner `o(j)`), and the second
    derivatives: `d2H_{o(j)}/du_j^2` `(m,)` for the `"quadratic"` law, otherwise the
    matrix `d2H_{o(j)}/du_j du_k` `(m, m)` (of which the projected step uses the
    blocks of each player's own entries).

    One forward-mode Jacobian of all Hamiltonians in all controls gives the first
    derivatives. For the `"quadratic"` law, whose Hamiltonians have no cross terms, one
    more JVP along all controls at once gives the second derivatives exactly. (Cheaper
    than a grad and a JVP per player under the shooting Jacobian.)
    """
    owner = control_owners(game)
    entries = np.arange(len(owner))
    scalar = bool(np.array_equal(owner, entries))  # one scalar control per player

    def first(v):
        jac = jax.jacfwd(lambda w: hamiltonians(game, x, costates, w))(v)  # (P, m)
        # the diagonal where each player owns the entry of its index (the program XLA
        # compiled before vector controls existed), else the owners' rows
        return jnp.diagonal(jac) if scalar else jac[owner, entries]

    if game.control_law == "quadratic":
        return jax.jvp(first, (u,), (jnp.ones_like(u),))
    return first(u), jax.jacfwd(first)(u)


def _diagonal_step(g, h, lo, hi):
    """Newton's step on each entry alone; where the Hamiltonian is not concave in it,
    a step to the bound the gradient points at."""
    return jnp.where(h < 0, -g / jnp.where(h < 0, h, -1.0), jnp.sign(g) * (hi - lo))


def _block_step(g, hess, u, lo, hi):
    """A projected Newton step (Bertsekas) of one player's vector control: the entries
    on a bound with the gradient pointing outwards stay fixed; on the others Newton's
    step with the Hessian block, where that block is negative definite (else the
    entrywise step)."""
    fixed = ((u <= lo) & (g < 0)) | ((u >= hi) & (g > 0))
    free = ~fixed
    pair = free[:, None] & free[None, :]
    reduced = jnp.where(pair, -hess, 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
    chol = jnp.linalg.cholesky(reduced)
    newton = jax.scipy.linalg.cho_solve((chol, True), jnp.where(free, g, 0.0))
    definite = jnp.all(jnp.isfinite(chol))
    fallback = _diagonal_step(g, jnp.diagonal(hess), lo, hi)
    return jnp.where(definite, jnp.where(free, newton, 0.0), fallback)


def _projected_step(g, h, u, lo, hi, blocks):
    """One simultaneous projected Newton step of every player: entrywise for scalar
    controls, `_block_step` for each vector control (`blocks`: their entries)."""
    step = _diagonal_step(g, jnp.diagonal(h), lo, hi)
    for c in blocks:
        step = step.at[c].set(_block_step(g[c], h[np.ix_(c, c)], u[c], lo[c], hi[c]))
    return step


def equilibrium_controls(
    game: AbstractGame,
    x: Float[Array, " state"],
    costates: Float[Array, "players state"],
) -> Float[Array, " controls"]:
    """The control law `u_i = argmax_{u_i in box_i} H_i(x, lambda_i, u)` of every player.

    For `game.control_law == "quadratic"` one Newton step from the box centre is the exact
    unconstrained maximiser; clipping it to the box is the exact constrained one. For
    `"projected"`, simultaneous projected Newton iterations from the box centre (per
    scalar control Newton's step clipped to the box; per vector control a projected
    Newton step with the Hessian block of its entries off their bounds): a fixed count
    run without derivatives, then one more step through which derivatives flow with the
    step's Hessian held fixed. At the maximiser that step's derivative is the implicit
    function theorem's, `du_F = -H_FF^{-1} dg_F` on the entries off their bounds and zero
    on the others, so the shooting Jacobians see the exact derivative of the law at the
    cost of one step instead of the derivatives of every iteration.

    **Arguments:**
    - `game`: the game.
    - `x`: joint state `(n,)`.
    - `costates`: co-states `(P, n)`.

    **Returns:** `(m,)` controls inside the box.
    """
    lo, hi = game.control_lower, game.control_upper
    u = 0.5 * (lo + hi)
    if game.control_law == "quadratic":
        g, h = _own_hamiltonian_derivatives(game, x, costates, u)
        return jnp.clip(u + _diagonal_step(g, h, lo, hi), lo, hi)
    blocks = [np.asarray(c) for c in game.player_controls if len(c) > 1]
    fixed = jax.lax.stop_gradient((game, x, costates))

    def iterate(_, u):
        game0, x0, lam0 = fixed
        lo0, hi0 = game0.control_lower, game0.control_upper
        g, h = _own_hamiltonian_derivatives(game0, x0, lam0, u)
        return jnp.clip(u + _projected_step(g, h, u, lo0, hi0, blocks), lo0, hi0)

    u = jax.lax.stop_gradient(jax.lax.fori_loop(0, _PROJECTED_NEWTON_ITERATIONS, iterate, u))
    g, h = _own_hamiltonian_derivatives(game, x, costates, u)
    return jnp.clip(u + _projected_step(g, jax.lax.stop_gradient(h), u, lo, hi, blocks), lo, hi)


def costate_dynamics(
    game: AbstractGame,
    x: Float[Array, " state"],
    costates: Float[Array, "players state"],
    u: Float[Array, " controls"],
) -> Float[Array, "players state"]:
    """`lambda_i' = -grad_x H_i(x, lambda_i, u)` at fixed controls `u`.

    **Returns:** `(P, n)`.
    """
    # One reverse pass per player (vmapped): under the shooting's outer forward-mode
    # Jacobian this is cheaper than a forward-mode jacobian over the state entries.
    def grad_h(i):
        return jax.grad(lambda y: hamiltonians(game, y, costates, u)[i])(x)

    return -jax.vmap(grad_h)(jnp.arange(game.n_players))


def terminal_costates(
    game: AbstractGame, x: Float[Array, " state"]
) -> Float[Array, "players state"]:
    """`lambda_i(T) = -grad_x g_i(x(T))`.

    **Returns:** `(P, n)`.
    """
    return -jax.jacfwd(game.terminal_loss)(x)


def pmp_vector_field(
    game: AbstractGame,
    x: Float[Array, " state"],
    costates: Float[Array, "players state"],
) -> tuple[Float[Array, " state"], Float[Array, "players state"]]:
    """The right-hand side of the Pontryagin BVP with the control law substituted.

    **Returns:** `(x', lambda')`.
    """
    u = equilibrium_controls(game, x, costates)
    return game.dynamics(x, u), costate_dynamics(game, x, costates, u)


@eqx.filter_jit
def _field_dependencies(game: AbstractGame, key, samples: int):
    """Where the BVP vector field's Jacobian is nonzero at any of `samples` random points
    (one compiled program: run eagerly, the nested autodiff spends long in dispatch)."""
    n, P = game.state_dim, game.n_players
    kx, kl = jax.random.split(key)
    box = game.initial_state_box()
    lo, hi = (jnp.zeros(n) - 1.0, jnp.zeros(n) + 1.0) if box is None else box
    centre, spread = 0.5 * (lo + hi), jnp.maximum(hi - lo, 1.0)
    xs = centre + 4 * spread * jax.random.normal(kx, (samples, n), dtype=centre.dtype)
    lams = 0.1 * jax.random.normal(kl, (samples, P, n), dtype=centre.dtype)

    def field(z):
        x, lam = z[:n], z[n:].reshape(P, n)
        dx, dlam = pmp_vector_field(game, x, lam)
        return jnp.concatenate([dx, dlam.reshape(-1)])

    zs = jnp.concatenate([xs, lams.reshape(samples, -1)], axis=1)
    return jnp.any(jnp.abs(jax.vmap(jax.jacfwd(field))(zs)) > 0, axis=0)


def active_components(
    game: AbstractGame, key: jax.Array | None = None, samples: int = 16
) -> tuple[int, ...]:
    """The components of the BVP state `z = (x, lambda_1, ..., lambda_P)` that the state
    trajectory depends on: the state, every co-state entry that moves a control, and,
    transitively, every entry those depend on. The rest (e.g. a player's co-state on
    another player's state in the intersection game) feed nothing back and can be
    recovered after the shooting system in the active components is solved.

    The dependency pattern is read off the vector field's Jacobian at `samples` random
    points (states spread around the game's initial-state box, small co-states so the
    controls are inside their box). A dependency missed this way cannot produce a wrong
    answer silently: `solve` checks the full system's residual of every solution.

    **Returns:** sorted indices into `z`, starting with `0..n-1`.
    """
    n = game.state_dim
    key = jax.random.PRNGKey(0) if key is None else key
    depends = np.asarray(_field_dependencies(game, key, samples))  # [a, b]: F_a uses z_b
    active = set(range(n))
    while True:
        grown = active | {b for a in active for b in np.flatnonzero(depends[a])}
        if grown == active:
            return tuple(int(i) for i in sorted(active))
        active = grown


def jacobian_sparsity(
    game: AbstractGame, active: tuple[int, ...] | None = None, key: jax.Array | None = None,
    samples: int = 16,
) -> tuple[tuple[int, ...], ...]:
    """Where the Jacobian of the BVP vector field on the components `active` (all when
    `None`) can be nonzero: for each of its rows, the columns (positions within `active`)
    it depends on, read off the same random points as `active_components`.

    `MultipleShooting(sparsity=...)` takes the variational segment Jacobians with one
    forward-mode tangent per group of columns that share no row, instead of one per
    column. A dependency missed here would give a wrong Jacobian, so a slower or failed
    Newton search, never a wrong answer: every solution's residual is checked.

    **Returns:** one sorted tuple of column indices per row.
    """
    key = jax.random.PRNGKey(0) if key is None else key
    depends = np.asarray(_field_dependencies(game, key, samples))
    index = np.arange(depends.shape[0]) if active is None else np.asarray(active)
    return tuple(
        tuple(int(c) for c in np.flatnonzero(row)) for row in depends[np.ix_(index, index)]
    )
