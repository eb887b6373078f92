"""Equilibria published as MATLAB `.mat` files by the paper's authors (their
`BVP_generation` scripts), loaded for comparison with `nash_jax.solve`."""

import dataclasses
import os

import numpy as np
from jaxtyping import Float

_KEYS = {"t": 1, "X": 4, "A": 8, "V": 2}  # key: rows (two players, joint state of 4)


@dataclasses.dataclass(frozen=True)
class ReferenceTrajectories:
    """`N` two-player intersection trajectories of `K` points each, in nash_jax's
    conventions (SPEC.md): states `(d1, v1, d2, v2)`, each player's co-state on the joint
    state (the files use the same sign), and costs-to-go `V_i(x(t), t)` (the files store
    minus the cost).

    Fields: `ts (N, K)`, `states (N, K, 4)`, `costates (N, K, 2, 4)`, `values (N, K, 2)`,
    `controls (N, K, 2)` (NaN where the file has none); `x0 (N, 4)` and `t0 (N,)` are the
    first points.
    """

    ts: Float[np.ndarray, "N K"]
    states: Float[np.ndarray, "N K 4"]
    costates: Float[np.ndarray, "N K 2 4"]
    values: Float[np.ndarray, "N K 2"]
    controls: Float[np.ndarray, "N K 2"]

    @property
    def x0(self) -> Float[np.ndarray, "N 4"]:
        return self.states[:, 0]

    @property
    def t0(self) -> Float[np.ndarray, " N"]:
        return self.ts[:, 0]


def load_reference_mat(path: str | os.PathLike) -> ReferenceTrajectories:
    """The trajectories of one `.mat` file in the layout of the authors' `BVP_generation`
    (`t (1, N K)`, `X (4, N K)`, `A (8, N K)`, `V (2, N K)`, optionally `U (2, N K)`:
    trajectories one after the other, each on the same time grid starting at its `t0`).

    **Arguments:**
    - `path`: the `.mat` file (read with `scipy.io.loadmat`).

    **Returns:** `ReferenceTrajectories`.

    **Raises:** `ValueError` naming the file for a missing or malformed entry, or for
    trajectories of unequal length.
    """
    import scipy.io

    try:
        data = scipy.io.loadmat(os.fspath(path))
    except (OSError, ValueError, TypeError, scipy.io.matlab.MatReadError) as e:
        raise ValueError(f"load_reference_mat: cannot read {os.fspath(path)!r} as a .mat file ({e})") from None
    arrays = {}
    for key, rows in _KEYS.items():
        if key not in data:
            raise ValueError(f"load_reference_mat: {os.fspath(path)!r} has no `{key}` entry")
        a = np.asarray(data[key], dtype=float)
        if a.ndim != 2 or a.shape[0] != rows:
            raise ValueError(
                f"load_reference_mat: `{key}` of {os.fspath(path)!r} must have shape ({rows}, M), "
                f"got {a.shape}"
            )
        arrays[key] = a
    t = arrays["t"][0]
    M = t.size
    if any(a.shape[1] != M for a in arrays.values()) or M == 0:
        raise ValueError(f"load_reference_mat: the entries of {os.fspath(path)!r} differ in length")
    # a new trajectory starts wherever time does not increase
    starts = np.flatnonzero(np.r_[True, np.diff(t) <= 0])
    K = np.diff(np.r_[starts, M])
    if np.any(K != K[0]):
        raise ValueError(
            f"load_reference_mat: the trajectories of {os.fspath(path)!r} differ in length "
            f"({sorted(set(K.tolist()))} points)"
        )
    N, K = starts.size, int(K[0])

    def split(a):  # (rows, N K) -> (N, K, rows)
        return a.reshape(a.shape[0], N, K).transpose(1, 2, 0)

    U = np.asarray(data["U"], dtype=float) if "U" in data else np.full((2, M), np.nan)
    if U.shape != (2, M):
        raise ValueError(f"load_reference_mat: `U` of {os.fspath(path)!r} must have shape (2, {M})")
    return ReferenceTrajectories(
        ts=t.reshape(N, K),
        states=split(arrays["X"]),
        costates=split(arrays["A"]).reshape(N, K, 2, 4),
        values=-split(arrays["V"]),
        controls=split(U),
    )
