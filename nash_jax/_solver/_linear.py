"""Per-lane dense linear solves, and one in XLA's own operations (no LAPACK call).

`jnp.linalg.solve` lowers to LAPACK's `getrf` / `getrs`; under `vmap` it is one batched
custom call, which jaxlib 0.10 splits over XLA:CPU's intra-op thread pool and then waits
for (`ParallelBatchMap`). With several CPU devices (nash_jax's default: one per core,
`nash_jax._solver._devices`) every device's program can be waiting there at once, for a
pool whose threads are all taken by those same programs: the process hangs with no CPU
in use. It was seen on `solve` of 256 states of the 3-player intersection on two CPU
devices (a `gdb` backtrace: both device programs in `lapack_dgetrf_ffi` ->
`jax::ParallelBatchMap` -> `BlockingCounter::Wait`). The systems the solver solves per
lane are small (the condensed shooting system: the co-state entries at `t0`; a player's
control Gram matrix), so Gaussian elimination written out over their columns
(`solve_small`) never leaves the program. `solve_lane` uses it above `LAPACK_MAX_SIZE`,
where the fan-out can happen at `solve`'s batch sizes; below, LAPACK, whose results do not
depend on how lanes are batched (the written-out elimination's roundoff does: XLA
vectorises it differently for other batch shapes).
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

LAPACK_MAX_SIZE = 4
"""`solve_lane` keeps `jnp.linalg.solve` for systems up to this size. jaxlib fans a batched
LAPACK call out over the thread pool only when the batch's work, `batch x (2/3) n^3`
flops, reaches 2e5 (`kMinWorkPerTask` of its `lapack_kernels.cc`): for `n <= 4` that takes
more than 4 600 lanes per device, beyond `solve`'s lane blocks (`batch_size` 512 by
default), and LAPACK's per-matrix arithmetic does not depend on the batch, so results do
not depend on the device count or the packing of lanes (tests/test_sharding.py)."""


def solve_lane(a: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    """One lane's dense solve `a x = b`: `jnp.linalg.solve` for `n <= LAPACK_MAX_SIZE`,
    else `solve_small` (module docstring: a larger batched LAPACK call can deadlock
    several CPU devices).

    **Arguments:** `a (n, n)`, `b (n,)`. **Returns:** `x (n,)`.
    """
    if a.shape[-1] <= LAPACK_MAX_SIZE:
        return jnp.linalg.solve(a, b)
    return solve_small(a, b)


def solve_small(a: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    """`x` with `a x = b` for one small dense `a`: Gaussian elimination with partial
    pivoting (LAPACK `getrf`'s choice of pivot, the largest magnitude in the column),
    unrolled over the `n` columns (`n` is static and small), then back substitution.

    Differentiable (forward and reverse mode, through the elimination: the pivots are
    integer choices of `a`), `vmap`-able, and built of linear operations in `b` for a
    given `a`, so `jax.linear_transpose` of `b -> x` works (it solves with `a`
    transposed). A singular `a` gives non-finite entries, as `jnp.linalg.solve` does.

    **Arguments:**
    - `a`: the matrix `(n, n)`.
    - `b`: the right-hand side `(n,)`.

    **Returns:** `x`, `(n,)`.
    """
    n = a.shape[-1]
    if a.shape != (n, n) or b.shape != (n,):
        raise ValueError(f"solve_small: `a` must be (n, n) and `b` (n,), got {a.shape} and {b.shape}")
    # the row operations come from `a` alone and act on `b` as constants, so the map
    # b -> x is made of linear operations that JAX can transpose (`jax.linear_transpose`
    # of the shooting correction, reverse mode)
    u, y = a, b
    rows = jnp.arange(n)
    for j in range(n - 1):
        p = j + jnp.argmax(jnp.abs(u[j:, j]))
        # swap rows j and p (a no-op where p == j)
        order = jnp.where(rows == j, p, jnp.where(rows == p, j, rows))
        u, y = u[order], y[order]
        factors = jnp.where(rows > j, u[:, j] / u[j, j], 0.0)
        u = u - factors[:, None] * u[j]
        y = y - factors * y[j]
    x = [None] * n
    for j in reversed(range(n)):
        terms = [u[j, k] * x[k] for k in range(j + 1, n)]
        x[j] = ((y[j] - sum(terms[1:], terms[0])) if terms else y[j]) / u[j, j]
    return jnp.stack(x)
