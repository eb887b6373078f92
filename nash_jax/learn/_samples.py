"""Training sets: the samples `(x*(t), t)` of solved equilibria on the grid `T0` with their
targets, as one padded pytree with a 0/1 `weight` mask (SPEC.md: "Each BVP is solved at
t0 = 0; its trajectory, interpolated on T0, gives samples at (x*(t), t)").

The mask lets runs with different subsets or sizes share one shape, so that they train
together under `vmap` (`stack_sets`), and lets the active learner append samples to a set
of fixed capacity (`concatenate_sets`).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._game import AbstractGame
from ..data import restrict_structure, trajectory_structure
from ._normalisation import DTYPE


class TrainingSet(eqx.Module):
    """`S` samples (real ones first, then padding with `weight = 0`), float32.

    - `x (S, n)`: the state `x*(t)` of the sample; `t (S,)` its time.
    - `values (S, P)`: the cost-to-go `V_i*(x*(t), t)`.
    - `costates (S, P, n)`: the BVP co-states `lambda_i*(t)` (SPEC.md's sign).
    - `structure (S, P, 4)`: the co-state structure of the trajectory restricted to
      `[t, T]` (`nash_jax.data.restrict_structure`): `(lambda_i[v_i](T), t_in_i, t_out_i, q_i)`.
    - `weight (S,)`: 1 for a real sample, 0 for padding (padding rows hold finite zeros).
    - `times (K,)`: the sample grid `T0` (for trajectory terms).
    - `trajectory (S, K, P)` or `None`: the BVP's `lambda_i[v_i](times_k)` along the
      sample's trajectory for `times_k >= t`, 0 before (built with `trajectories=True`, for
      validation sets).
    """

    x: Float[Array, "samples state"]
    t: Float[Array, " samples"]
    values: Float[Array, "samples players"]
    costates: Float[Array, "samples players state"]
    structure: Float[Array, "samples players 4"]
    weight: Float[Array, " samples"]
    times: Float[Array, " grid"]
    trajectory: Float[Array, "samples grid players"] | None = None

    @property
    def size(self) -> int:
        """`S`, the number of rows (real and padding)."""
        return self.weight.shape[-1]

    def count(self) -> Array:
        """The number of real samples (`weight.sum()`)."""
        return jnp.sum(self.weight, axis=-1)


def _check_split(split: dict, times: np.ndarray) -> None:
    need = ("grid_states", "grid_values", "grid_costates", "grid_index")
    missing = [k for k in need if k not in split]
    if missing:
        raise ValueError(f"training_set: `split` lacks {missing}; expected the dict of a loaded split")
    S = split["grid_index"].shape[1]
    if times.ndim != 1 or times.shape[0] != S:
        raise ValueError(f"training_set: `times` must have shape ({S},) like the split's grid, got {times.shape}")


def training_set(
    split: dict,
    game: AbstractGame,
    times,
    *,
    indices=None,
    structure=None,
    capacity: int | None = None,
    trajectories: bool = False,
) -> TrainingSet:
    """The samples of a split's trajectories on the grid `times`.

    A sample `(trajectory j, time s)` is kept where `grid_index[j, s] >= 0` (the time lies
    in the trajectory's horizon) and its state, values, co-states and structure are finite.

    **Arguments:**
    - `split`: a loaded split (`ds["train"]`) or the same dict built from fresh solves:
      `grid_states (N, S, n)`, `grid_values (N, S, P)`, `grid_costates (N, S, P, n)`,
      `grid_index (N, S)`; and `ts`, `costates` when `structure` is not given.
    - `game`: the intersection game (`T`, `player_states`).
    - `times`: the grid `(S,)` (`ds.times`).
    - `indices`: the trajectories to take (default all), any order, no repeats needed.
    - `structure`: the per-trajectory structure `(N, P, 4)` of the whole split
      (`nash_jax.data.trajectory_structure(split, game)`, cache it: one fit per
      trajectory); computed when `None`.
    - `capacity`: pad to this many rows (default: no padding).
    - `trajectories`: also store the BVP `lambda_i[v_i]` trajectories (validation sets).

    **Returns:** a `TrainingSet`.

    **Raises:** `ValueError` for a malformed split, bad `indices`, or more samples than
    `capacity`.
    """
    times = np.asarray(times, dtype=float)
    _check_split(split, times)
    N = split["grid_index"].shape[0]
    if indices is None:
        indices = np.arange(N)
    indices = np.asarray(indices)
    if indices.size == 0:
        indices = indices.astype(np.int64)
    if indices.ndim != 1 or indices.dtype.kind not in "iu" or (indices.size and (indices.min() < 0 or indices.max() >= N)):
        raise ValueError(f"training_set: `indices` must be a vector of trajectory indices in [0, {N}), got {indices!r}")
    if structure is None:
        structure = trajectory_structure(split, game)
    structure = np.asarray(structure, dtype=float)
    P = game.n_players
    if structure.shape != (N, P, 4):
        raise ValueError(f"training_set: `structure` must have shape ({N}, {P}, 4), got {structure.shape}")

    T = float(np.asarray(game.horizon))
    x = np.asarray(split["grid_states"], dtype=float)[indices]
    V = np.asarray(split["grid_values"], dtype=float)[indices]
    lam = np.asarray(split["grid_costates"], dtype=float)[indices]
    index = np.asarray(split["grid_index"])[indices]
    n_traj, S = index.shape
    tt = np.broadcast_to(times, (n_traj, S))
    y = restrict_structure(structure[indices][:, None], tt, T)  # (n, S, P, 4)
    valid = (
        (index >= 0)
        & np.all(np.isfinite(x), -1)
        & np.all(np.isfinite(V), -1)
        & np.all(np.isfinite(lam), (-1, -2))
        & np.all(np.isfinite(y), (-1, -2))
    )
    rows, cols = np.nonzero(valid)
    arrays = dict(
        x=x[rows, cols],
        t=tt[rows, cols],
        values=V[rows, cols],
        costates=lam[rows, cols],
        structure=y[rows, cols],
    )
    if trajectories:
        v_index = [ps[1] for ps in game.player_states]
        lam_v = np.stack([lam[:, :, i, v_index[i]] for i in range(P)], -1)  # (n, K, P)
        traj = lam_v[rows]  # (M, K, P)
        after = np.arange(S)[None, :] >= cols[:, None]
        arrays["trajectory"] = np.where(after[..., None], np.nan_to_num(traj), 0.0)
    count = rows.size
    if capacity is None:
        capacity = count
    if count > capacity:
        raise ValueError(f"training_set: {count} samples do not fit `capacity` {capacity}")
    return _assemble(arrays, count, capacity, times)


def _assemble(arrays: dict, count: int, capacity: int, times) -> TrainingSet:
    def pad(a):
        a = np.asarray(a, dtype=float)
        out = np.zeros((capacity,) + a.shape[1:])
        out[:count] = a[:count]
        return jnp.asarray(out, DTYPE)

    weight = np.zeros(capacity)
    weight[:count] = 1.0
    return TrainingSet(
        x=pad(arrays["x"]),
        t=pad(arrays["t"]),
        values=pad(arrays["values"]),
        costates=pad(arrays["costates"]),
        structure=pad(arrays["structure"]),
        weight=jnp.asarray(weight, DTYPE),
        times=jnp.asarray(times, DTYPE),
        trajectory=None if arrays.get("trajectory") is None else pad(arrays["trajectory"]),
    )


_FIELDS = ("x", "t", "values", "costates", "structure", "trajectory")


def concatenate_sets(*sets: TrainingSet, capacity: int | None = None) -> TrainingSet:
    """The real samples of all `sets` (in order), padded to `capacity` (default: their
    total count). All must share `times` and either all or none hold `trajectory`.

    **Raises:** `ValueError` for differing grids or trajectories, or too small a capacity.
    """
    if not sets:
        raise ValueError("concatenate_sets: need at least one set")
    for s in sets:
        if s.weight.ndim != 1:
            raise ValueError("concatenate_sets: sets must be unstacked (no run axis); see `stack_sets`")
    times = np.asarray(sets[0].times)
    for s in sets[1:]:
        if s.times.shape != times.shape or not np.allclose(np.asarray(s.times), times):
            raise ValueError("concatenate_sets: the sets have different `times` grids")
    has = {s.trajectory is not None for s in sets}
    if len(has) > 1:
        raise ValueError("concatenate_sets: some sets hold `trajectory` and some do not")
    parts = {k: [] for k in _FIELDS}
    for s in sets:
        keep = np.asarray(s.weight) > 0
        for k in _FIELDS:
            a = getattr(s, k)
            if a is not None:
                parts[k].append(np.asarray(a)[keep])
    arrays = {k: (np.concatenate(v) if v else None) for k, v in parts.items()}
    count = arrays["t"].shape[0]
    if capacity is None:
        capacity = count
    if count > capacity:
        raise ValueError(f"concatenate_sets: {count} samples do not fit `capacity` {capacity}")
    return _assemble(arrays, count, capacity, times)


def pad_set(train_set: TrainingSet, capacity: int) -> TrainingSet:
    """`train_set`'s real samples padded to `capacity` rows."""
    return concatenate_sets(train_set, capacity=capacity)


def stack_sets(sets) -> TrainingSet:
    """Sets of equal size stacked along a new leading run axis (for `train_many`).

    **Raises:** `ValueError` if the sizes, grids or presence of `trajectory` differ (pad
    them to one capacity first).
    """
    sets = list(sets)
    if not sets:
        raise ValueError("stack_sets: need at least one set")
    shapes = {tuple(s.weight.shape) for s in sets}
    if len(shapes) > 1:
        raise ValueError(f"stack_sets: the sets have different sizes {sorted(shapes)}; pad them with `pad_set`")
    if len({s.trajectory is None for s in sets}) > 1:
        raise ValueError("stack_sets: some sets hold `trajectory` and some do not")
    if len({tuple(s.times.shape) for s in sets}) > 1:
        raise ValueError("stack_sets: the sets have different `times` grids")
    return jax.tree.map(lambda *a: jnp.stack(a), *sets)
