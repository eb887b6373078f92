"""A batch solved in two stages (`SolverOptions.cold_fraction`): a spread subset of its
states with the cold multi-start search, then the others warm-started from the nearest
solved ones of each kind (`nearest_warm_starts`), as one `Equilibria`.

Equilibria move continuously with the state along each branch, so once a part of a
batch is solved, the rest needs a few Newton steps per state from its neighbours'
solutions where the cold search needs several guesses of a dozen or more
(docs/SOLVER.md, "A batch in two stages").
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._equilibria import Equilibria, GuessStatus
from ._solve import is_predictor, warm_start_entries
from ._warm_starts import WarmStart, nearest_warm_starts

WARM_STARTS = 2
"""Warm starts per state of the second stage: the nearest solved state of each of this
many kinds of equilibrium (`nearest_warm_starts(k=...)`)."""

MIN_FIRST = 128
"""The first stage's fewest states (more where `cold_fraction` asks for more); a batch of
at most this many is solved in one stage. Fewer solved states are too sparse to warm-start
the others from: measured on the paper's game, a first stage of 16 of 64 states left a
second-stage state 22 % above the cold search's equilibrium (docs/SOLVER.md, "A batch in
two stages")."""


def spread_subset(z: np.ndarray, m: int) -> np.ndarray:
    """`m` rows of `z (N, d)` spread over its points, sorted: the row nearest the mean,
    then, greedily, the row farthest from those taken (farthest-point sampling; each
    column scaled by its range). Deterministic."""
    span = np.ptp(z, axis=0)
    z = z / np.where(span > 0, span, 1.0)
    picked = np.empty(m, dtype=np.int64)
    picked[0] = np.argmin(np.sum((z - z.mean(axis=0)) ** 2, axis=1))
    dist = np.sum((z - z[picked[0]]) ** 2, axis=1)
    for i in range(1, m):
        picked[i] = np.argmax(dist)
        dist = np.minimum(dist, np.sum((z - z[picked[i]]) ** 2, axis=1))
    return np.sort(picked)


def _with_columns(eq: Equilibria, at: int, count: int) -> dict:
    """`eq`'s fields as numpy arrays with `count` never-run start columns inserted at
    column `at` of the `guess_*` arrays, and `guess` shifted past them."""
    out = {f.name: np.asarray(getattr(eq, f.name)) for f in dataclasses.fields(eq)}
    blank = {"guess_values": np.nan, "guess_converged": False, "guess_residual": np.inf,
             "guess_iterations": 0, "guess_status": GuessStatus.NOT_RUN, "guess_source": -1}  # fmt: skip
    for name, fill in blank.items():
        a = out[name]
        pad = np.full((a.shape[0], count, *a.shape[2:]), fill, dtype=a.dtype)
        out[name] = np.concatenate([a[:, :at], pad, a[:, at:]], axis=1)
    out["guess"] = np.where(out["guess"] >= at, out["guess"] + count, out["guess"])
    return out


def _rows(entry, index):
    """A warm start's rows `index`: trajectories sliced (as a `WarmStart`), a predictor
    (no trajectories: see `solve`'s `warm_start`) as it is, asked by each stage for its
    own states."""
    if is_predictor(entry):
        return entry
    try:
        ts, states, costates = (np.asarray(getattr(entry, f))[index] for f in ("ts", "states", "costates"))
    except (AttributeError, IndexError, TypeError):
        raise ValueError(
            "solve: `warm_start` must have arrays `ts`, `states` and `costates` with one row per state"
        ) from None
    return WarmStart(ts, states, costates, np.full(len(index), -1))


def solve_in_stages(solve, game, x0, t0, guesses, G: int, warm_start, options, **kwargs) -> Equilibria:
    """`solve` with `options.cold_fraction` (module docstring): its states `spread_subset`
    first, with `warm_start` and the guesses as given; then the others, warm-started from
    `warm_start` and from `nearest_warm_starts(first, k=WARM_STARTS)` (their `guess_*`
    columns after `warm_start`'s; the first stage's states have them never run). `solve`
    is `nash_jax.solve`; `x0 (N, n)` and `t0 (N,)` are checked arrays, `G` the number of
    guesses."""
    N = x0.shape[0]
    plain = dataclasses.replace(options, cold_fraction=None)
    m = max(MIN_FIRST, int(round(options.cold_fraction * N)))
    if m >= N:
        return solve(game, x0, t0, guesses=guesses, warm_start=warm_start, options=plain, **kwargs)
    first = spread_subset(np.concatenate([x0, t0[:, None]], axis=1), m)
    rest = np.setdiff1d(np.arange(N), first)
    given = warm_start_entries(warm_start)
    W = len(given)
    one = solve(game, x0[first], t0[first], guesses=guesses, options=plain,
                warm_start=[_rows(w, first) for w in given] or None, **kwargs)  # fmt: skip
    near = nearest_warm_starts(one, x0[rest], t0[rest], k=WARM_STARTS)
    two = solve(game, x0[rest], t0[rest], guesses=guesses, options=plain,
                warm_start=[*(_rows(w, rest) for w in given), *near], **kwargs)  # fmt: skip
    # the columns of both: guesses (G), given warm starts (W), then (the second's only)
    # the nearest states', then branch completion, neighbours and improvement starts
    a = _with_columns(one, G + W, len(near))
    b = {f.name: np.asarray(getattr(two, f.name)) for f in dataclasses.fields(two)}
    # sources as indices of the whole batch; the nearest states' warm starts name the
    # first-stage state they came from
    a["guess_source"] = np.where(a["guess_source"] >= 0, first[np.maximum(a["guess_source"], 0)], -1)
    b["guess_source"] = np.where(b["guess_source"] >= 0, rest[np.maximum(b["guess_source"], 0)], -1)
    for j, w in enumerate(near):
        src = np.asarray(w.source)
        b["guess_source"][:, G + W + j] = np.where(src >= 0, first[np.maximum(src, 0)], -1)
    out = {}
    for name in a:
        whole = np.empty((N, *a[name].shape[1:]), dtype=np.result_type(a[name], b[name]))
        whole[first], whole[rest] = a[name], b[name]
        out[name] = whole
    return jax.tree.map(jnp.asarray, Equilibria(**out))
