"""`nash_jax.solve` on the two-drone game against the authors' ground truth
(dayanbatuofu/Value_Appro_Game, `Two_drone_collision_avoidance/examples/vehicle/
data_test_drone_GT.mat`; nothing of theirs is in this repository).

    python benchmarks/authors_drones.py PATH [--max-states N] [--stride K]
        [--out benchmarks/results/authors_drones.json]

The file holds trajectories of their BVP solutions (scipy `solve_bvp`, tolerance 5e-3)
one after the other: `t (1, K)`, `X (12, K)`, `V (2, K)` (each drone's value stored as
minus its cost-to-go, `V = -(int_t^T l_i + g_i)`), `Theta (2, K)`, `Phi (2, K)`; a
trajectory starts where `t == 0`. The released file has one trajectory, on `[0, 4]` at
0.02 s. Every point `(t_k, x(t_k))` with `t_k < T` is a state: the tail of an open-loop
Nash equilibrium is one of the game started there, its cost-to-go `-V(t_k)`. Each state
is solved with `nash_jax.solve` (`nash_jax.two_drones()`, its default options and
guesses, `t0 = t_k`) and counted as good where our `V_1 + V_2` is within 0.1 % of theirs
or lower.
"""

import argparse
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it
from nash_jax.data import collisions
from nash_jax.games._drones import two_drones

import _results  # noqa: E402  (benchmarks/_results.py)
import _variants  # noqa: E402


class DroneGroundTruth(NamedTuple):
    """The authors' states: initial times `t0 (N,)`, states `x0 (N, 12)`, costs-to-go
    `cost (N, 2)` (minus their stored `V`), and which of their trajectories each is on."""

    t0: np.ndarray
    x0: np.ndarray
    cost: np.ndarray
    trajectory: np.ndarray


def load_ground_truth(path: Path, horizon: float) -> DroneGroundTruth:
    """Every point of the trajectories in the authors' `.mat` file at `path` before
    `horizon`, as a `DroneGroundTruth`.

    **Raises:** `ValueError` for a file without `t (1, K)`, `X (12, K)`, `V (2, K)`.
    """
    from scipy.io import loadmat

    data = loadmat(path)
    try:
        t, X, V = (np.asarray(data[k], dtype=float) for k in ("t", "X", "V"))
    except KeyError as e:
        raise ValueError(f"{path}: no {e} array (expected t, X, V)") from None
    K = t.size
    if t.shape != (1, K) or X.shape != (12, K) or V.shape != (2, K):
        raise ValueError(
            f"{path}: expected t (1, K), X (12, K), V (2, K); got {t.shape}, {X.shape}, {V.shape}"
        )
    t = t[0]
    trajectory = np.cumsum(t == 0.0) - 1
    keep = t < horizon - 1e-9
    return DroneGroundTruth(t[keep], X[:, keep].T, -V[:, keep].T, trajectory[keep])


def compare(path: Path, max_states: int | None, stride: int) -> dict[str, Any]:
    game = two_drones()
    ref = load_ground_truth(path, float(game.horizon))
    index = np.arange(0, ref.t0.size, stride)[:max_states]
    t0, x0, cost = ref.t0[index], ref.x0[index], ref.cost[index]
    start = time.perf_counter()
    eq = nash_jax.solve(game, x0, t0)
    seconds = time.perf_counter() - start
    theirs = cost.sum(axis=1)
    converged = np.asarray(eq.converged)
    ours = np.where(converged, np.asarray(eq.values).sum(axis=1), np.inf)
    rel = _variants.excess(ours, theirs)
    good = rel <= _variants.AS_GOOD_RTOL
    same = np.abs(rel) <= _variants.AS_GOOD_RTOL
    lower = np.flatnonzero(rel < -_variants.AS_GOOD_RTOL)
    higher = np.flatnonzero(rel > _variants.AS_GOOD_RTOL)
    collide = np.asarray(collisions(game, np.asarray(eq.states)))
    return {
        "file": str(path),
        "states": int(index.size),
        "stride": stride,
        "converged": int(converged.sum()),
        "as_good": int(good.sum()),
        "as_good_rate": float(good.mean()),
        "same_equilibrium": int(same.sum()),
        "same_max_rel_diff": float(np.max(np.abs(rel[same]))) if same.any() else None,
        "lower": [{"t0": float(t0[k]), "ours": float(ours[k]), "theirs": float(theirs[k]),
                   "rel": float(rel[k])} for k in lower],  # fmt: skip
        "higher": [{"t0": float(t0[k]), "x0": x0[k].tolist(), "ours": float(ours[k]),
                    "theirs": float(theirs[k]), "rel": float(rel[k])} for k in higher],  # fmt: skip
        "per_state": [{"t0": float(t0[k]), "ours": float(ours[k]), "theirs": float(theirs[k]),
                       "ours_V": np.asarray(eq.values)[k].tolist(), "theirs_V": cost[k].tolist()}
                      for k in range(index.size)],  # fmt: skip
        "collisions_ours": int(collide.sum()),
        "max_discretisation_error": float(np.nanmax(np.asarray(eq.discretisation_error))),
        "single_start": int(np.sum(converged & ~np.asarray(eq.confident))),
        "seconds": seconds,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("path", type=Path, help="the authors' data_test_drone_GT.mat")
    p.add_argument("--max-states", type=int, default=None, help="at most N states")
    p.add_argument("--stride", type=int, default=1, help="every K-th point of the trajectories")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/authors_drones.json"))
    args = p.parse_args()
    prov = _results.provenance("authors_drones.py")
    r = compare(args.path, args.max_states, args.stride)
    print(f"{r['file']}: {r['states']} states, {r['converged']} converged, "
          f"{r['as_good']} as good as the authors (within {_variants.AS_GOOD_RTOL:.1%} or "
          f"lower: {r['as_good_rate']:.1%}), {r['same_equilibrium']} the same equilibrium "
          f"(largest relative difference {r['same_max_rel_diff']}), {len(r['lower'])} lower, "
          f"{len(r['higher'])} higher; {r['seconds']:.0f} s")  # fmt: skip
    for h in r["higher"]:
        print(f"  higher at t0 = {h['t0']:.2f}: ours {h['ours']:.4f}, theirs {h['theirs']:.4f}")
    for h in r["lower"][:10]:
        print(f"  lower at t0 = {h['t0']:.2f}: ours {h['ours']:.4f}, theirs {h['theirs']:.4f}")
    _results.write_json(args.out, {
        **prov,
        "machine": _results.machine(),
        "as_good_rtol": _variants.AS_GOOD_RTOL,
        **r,
    })  # fmt: skip


if __name__ == "__main__":
    main()
