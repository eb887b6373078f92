"""Warm starts for `solve` from equilibria solved before: those of the nearest solved
states.

Equilibria move continuously with the initial state along each branch, so the solution of
a nearby solved state is a start a few Newton steps from this state's equilibrium on the
same branch, where a cold guess needs a dozen or more, and several guesses (docs/SOLVER.md,
"Warm starts from states solved before"). Which branch is the lowest changes between
neighbours (for the intersection game: which player goes first), so `nearest_warm_starts`
gives, of the nearest solved states, the nearest one of each kind of equilibrium (the
guess its winning start came from), one warm start each, and `solve` keeps the lowest
converged.
"""

from collections.abc import Mapping

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float, Int


class WarmStart(eqx.Module):
    """One warm start per state for `solve(..., warm_start=...)`: a solved state's
    trajectory per row.

    - `ts (N, K)`, `states (N, K, n)`, `costates (N, K, P, n)`: the solution read off
      at this solve's segment starts.
    - `source (N,)`: the index of the solved state each row comes from (in the `solved`
      given to `nearest_warm_starts`); -1 for a row without one (not finite).
    """

    ts: Float[Array, "N K"]
    states: Float[Array, "N K n"]
    costates: Float[Array, "N K P n"]
    source: Int[Array, " N"]


def _field(solved, name: str, default=None):
    if isinstance(solved, Mapping):
        value = solved.get(name, default)
    else:
        value = getattr(solved, name, default)
    if value is None:
        raise ValueError(
            f"nearest_warm_starts: `solved` must have `{name}` (an Equilibria, or a split of a "
            "loaded dataset)"
        )
    return np.asarray(value)


def nearest_warm_starts(
    solved,
    x0: Float[Array, "N n"],
    t0: Float[Array, ""] | Float[Array, " N"] = 0.0,
    *,
    k: int = 2,
    candidates: int = 16,
) -> list[WarmStart]:
    """Warm starts for `solve` from states solved before: for each state, of its
    `candidates` nearest solved states, the nearest one of each kind of equilibrium, up
    to `k` kinds.

    The kind of a solved equilibrium is the start its solve kept (`guess`, e.g. for the
    intersection game "player 1 goes first" or "player 2 goes first"): a state near the
    boundary where the lower of two branches changes gets a start on each, so `solve`,
    keeping the lowest converged warm start, keeps this state's lower one. (The nearest
    `k` states regardless of kind are mostly of one kind: on the paper's game, from 2048
    solved states, they kept a higher equilibrium than the cold search on 2 % of fresh
    states at `k = 2`; docs/SOLVER.md.) Where `solved` has no `guess`, every solved
    state is its own kind (the `k` nearest). Distances are Euclidean in `(x0, t0)`, each
    coordinate scaled by its range over the solved states and the states asked for
    together; only converged solved states with finite trajectories are candidates.

    **Arguments:**
    - `solved`: equilibria solved before: an `Equilibria`, or a split of a loaded
      dataset (`nash_jax.load_dataset(...)["train"]`): anything with `x0 (M, n)`,
      `ts (M, K)`, `states (M, K, n)`, `costates (M, K, P, n)`, and optionally
      `t0 (M,)` (default 0), `converged (M,)` (default all) and `guess (M,)`.
    - `x0`: the states to solve, `(N, n)`.
    - `t0`: their initial times, a scalar or `(N,)`.
    - `k`: warm starts per state (kinds), `>= 1`.
    - `candidates`: nearest solved states to choose them from, `>= k`.

    **Returns:** a list of `k` `WarmStart`s (fewer where fewer states were solved); the
    rows of a state with fewer than `k` kinds among its candidates are not finite in the
    later ones (`solve` gives that state no start from them). Pass it as
    `solve(game, x0, t0, warm_start=...)`.

    **Raises:** `ValueError` for mismatched shapes, non-finite states, a bad `k` or
    `candidates`, or no converged solved state.
    """
    for name, value in (("k", k), ("candidates", candidates)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"nearest_warm_starts: `{name}` must be an integer >= 1, got {value!r}")
    if candidates < k:
        raise ValueError(f"nearest_warm_starts: `candidates` must be >= k = {k}, got {candidates}")
    sx = _field(solved, "x0").astype(float)
    if sx.ndim != 2:
        raise ValueError(f"nearest_warm_starts: `solved.x0` must have shape (M, n), got {sx.shape}")
    M, n = sx.shape
    st = np.broadcast_to(np.asarray(_field(solved, "t0", np.zeros(M)), float), (M,))
    ok = np.broadcast_to(np.asarray(_field(solved, "converged", np.ones(M, bool)), bool), (M,))
    kind = np.broadcast_to(np.asarray(_field(solved, "guess", np.arange(M))), (M,))
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 2 or x0.shape[1] != n or not np.all(np.isfinite(x0)):
        raise ValueError(
            f"nearest_warm_starts: `x0` must be finite with shape (N, {n}) (the solved states' "
            f"size), got {x0.shape}"
        )
    N = x0.shape[0]
    t0 = np.asarray(t0, dtype=float)
    if t0.shape not in ((), (N,)) or not np.all(np.isfinite(t0)):
        raise ValueError(f"nearest_warm_starts: `t0` must be a finite scalar or ({N},), got shape {t0.shape}")
    t0 = np.broadcast_to(t0, (N,))
    ts, states, costates = (_field(solved, f).astype(float) for f in ("ts", "states", "costates"))
    finite = np.all(np.isfinite(ts.reshape(M, -1)), axis=1)
    finite &= np.all(np.isfinite(states.reshape(M, -1)), axis=1)
    finite &= np.all(np.isfinite(costates.reshape(M, -1)), axis=1)
    pool = np.flatnonzero(ok & finite)
    if pool.size == 0:
        raise ValueError("nearest_warm_starts: `solved` has no converged state")
    from scipy.spatial import cKDTree

    have = np.concatenate([sx[pool], st[pool, None]], axis=1)
    want = np.concatenate([x0, t0[:, None]], axis=1)
    span = np.ptp(np.concatenate([have, want]), axis=0)
    scale = np.where(span > 0, span, 1.0)
    C = min(candidates, pool.size)
    _, j = cKDTree(have / scale).query(want / scale, k=C)
    near = pool[np.asarray(j).reshape(N, C)]  # (N, C), nearest first
    labels = kind[near]
    # the first (nearest) candidate of each kind, in order of distance
    first = ~np.any(np.tril(labels[:, :, None] == labels[:, None, :], k=-1), axis=2)
    rank = np.where(first, np.cumsum(first, axis=1) - 1, C)  # the kinds' order; C: not a first
    out = []
    for i in range(min(k, pool.size)):
        has = np.any(rank == i, axis=1)
        src = near[np.arange(N), np.argmax(rank == i, axis=1)]  # any row where not `has`
        missing = np.where(has, 0.0, np.nan)
        out.append(WarmStart(
            ts[src] + missing[:, None], states[src], costates[src], np.where(has, src, -1),
        ))  # fmt: skip
    return out
