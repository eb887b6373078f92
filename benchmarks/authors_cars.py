"""`nash_jax.solve` on the two-car games against the equilibria the authors of
dayanbatuofu/Value_Appro_Game released (nothing of theirs is in this repository).

    python benchmarks/authors_cars.py PATH [PATH ...] [--max-states N]
        [--out benchmarks/results/authors_cars.json]

PATH: `.mat` files written by the authors' `generate_*.py` (`t (1, K)`, `X (8, K)`,
`V (2, K)`, optionally `U`, `Omega (2, K)`): trajectories one after another, each
starting at `t = 0`, with `V` minus each player's cost-to-go. The game is read off the
name: `lane` -> `lane_change()`, `narrow` -> `narrow_road()`, e.g.
`Double_lane_change/examples/vehicle/data_test_lane_GT.mat`,
`Narrow_road_collision_avoidance/examples/vehicle/data_narrowroad_GT.mat` and
`Narrow_road_collision_avoidance/validation_scripts/train_data/data_train_narrowroad_500.mat`.

The states compared: a file of several trajectories gives their initial states (at
`t0 = 0`); a file of one trajectory (the `*_GT.mat` ones) gives its points at every
`t < T` as initial states at `t0 = t` (the rest of an open-loop Nash equilibrium is an
equilibrium of the game from any of its points, with their `V(t)` its cost-to-go).
`--max-states` keeps that many, evenly spaced.

Per file: the share of states solved, and of those on which our `V_1 + V_2` is as good as
theirs (within 0.1 % or lower), lower, or higher (each listed); where higher, the cost of
their trajectory replayed (their controls, or for files without controls the heading
rate and acceleration read off their states, linearly interpolated, integrated by RK4 at
`1/2000` of the horizon) and whether it comes within the game's collision distance.
"""

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.io

import nash_jax  # first: it sets up the CPU backend before JAX starts it
from nash_jax.games._lane_change import lane_change
from nash_jax.games._narrow_road import narrow_road

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _results  # noqa: E402  (benchmarks/_results.py)

AS_GOOD = 1e-3
"""Relative tolerance of "as good": ours `<= theirs (1 + AS_GOOD)`."""

REPLAY_STEPS = 2000
"""RK4 steps over the horizon when replaying their trajectories."""


def game_for(path: Path):
    """The game a file's name says (`lane` or `narrow`), or `None`."""
    name = path.name.lower()
    if "lane" in name:
        return lane_change()
    if "narrow" in name:
        return narrow_road()
    return None


def load_authors_mat(path: Path) -> dict[str, Any]:
    """One of the authors' `.mat` files as trajectories.

    **Returns:** a dict of lists, one entry per trajectory: `t (K,)`, `X (K, 8)`, `cost
    (K, 2)` (minus their `V`: each player's cost-to-go) and `controls (K, 4)` in our
    order `(omega_1, a_1, omega_2, a_2)`, or `None` where the file has none.
    """
    d = scipy.io.loadmat(path)
    t = np.asarray(d["t"], dtype=float).ravel()
    X = np.asarray(d["X"], dtype=float).T
    cost = -np.asarray(d["V"], dtype=float).T
    controls = None
    if "U" in d and "Omega" in d:
        U, W = np.asarray(d["U"], dtype=float), np.asarray(d["Omega"], dtype=float)
        controls = np.stack([W[0], U[0], W[1], U[1]], axis=-1)
    starts = np.flatnonzero(t == 0.0)
    ends = np.r_[starts[1:], len(t)]
    out: dict[str, list] = {"t": [], "X": [], "cost": [], "controls": []}
    for a, b in zip(starts, ends):
        out["t"].append(t[a:b])
        out["X"].append(X[a:b])
        out["cost"].append(cost[a:b])
        out["controls"].append(None if controls is None else controls[a:b])
    return out


def comparison_states(data: dict, T: float, max_states: int | None):
    """`(x0 (N, 8), t0 (N,), their cost (N, 2), (trajectory, point) (N, 2))` (see the
    module docstring)."""
    if len(data["t"]) > 1:
        picks = [(k, 0) for k in range(len(data["t"]))]
    else:
        picks = [(0, j) for j, s in enumerate(data["t"][0]) if s < T - 1e-9]
    if max_states is not None and max_states < len(picks):
        picks = [picks[i] for i in np.linspace(0, len(picks) - 1, max_states).round().astype(int)]
    x0 = np.stack([data["X"][k][j] for k, j in picks])
    t0 = np.asarray([data["t"][k][j] for k, j in picks])
    cost = np.stack([data["cost"][k][j] for k, j in picks])
    return x0, t0, cost, np.asarray(picks)


def replay_cost(game, t, X, controls, j) -> tuple[np.ndarray, float]:
    """Each player's cost of their trajectory from its point `j` on, replaying its
    controls (linear interpolation; for `controls=None` the rates of heading and speed
    read off `X`) with RK4 and Simpson's rule on the running loss, and the smallest
    distance between the cars on the replayed trajectory."""
    import jax
    import jax.numpy as jnp

    if controls is None:
        controls = np.stack(
            [np.gradient(X[:, 2], t), np.gradient(X[:, 3], t),
             np.gradient(X[:, 6], t), np.gradient(X[:, 7], t)], axis=-1,
        )  # fmt: skip
    lo, hi = np.asarray(game.control_lower), np.asarray(game.control_upper)
    controls = np.clip(controls, lo, hi)
    t, X, controls = t[j:], X[j:], controls[j:]
    h = (t[-1] - t[0]) / REPLAY_STEPS

    def u_at(s):
        return jnp.stack([jnp.interp(s, t, controls[:, c]) for c in range(4)])

    def rhs(s, z):
        x = z[:8]
        u = u_at(s)
        return jnp.concatenate([game.dynamics(x, u), game.running_loss(x, u)])

    def step(z, s):
        k1 = rhs(s, z)
        k2 = rhs(s + h / 2, z + h / 2 * k1)
        k3 = rhs(s + h / 2, z + h / 2 * k2)
        k4 = rhs(s + h, z + h * k3)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return z, game.distance(z[:8])

    z0 = jnp.concatenate([jnp.asarray(X[0]), jnp.zeros(2)])
    zT, dist = jax.lax.scan(step, z0, t[0] + h * jnp.arange(REPLAY_STEPS))
    cost = np.asarray(zT[8:] + game.terminal_loss(zT[:8]))
    return cost, float(min(np.min(dist), float(game.distance(jnp.asarray(X[0])))))


def compare_file(path: Path, max_states: int | None) -> dict[str, Any] | None:
    """Solve one file's states and compare (see the module docstring)."""
    game = game_for(path)
    if game is None:
        print(f"{path}: not a lane-change or narrow-road file, skipped")
        return None
    data = load_authors_mat(path)
    T = float(game.horizon)
    x0, t0, theirs, picks = comparison_states(data, T, max_states)
    start = time.perf_counter()
    eq = nash_jax.solve(game, x0, t0)
    seconds = time.perf_counter() - start
    ours = np.asarray(eq.values)
    solved = np.asarray(eq.converged)
    s_ours, s_theirs = ours.sum(1), theirs.sum(1)
    good = solved & (s_ours <= s_theirs + AS_GOOD * np.abs(s_theirs))
    lower = solved & (s_ours < s_theirs - AS_GOOD * np.abs(s_theirs))
    higher = solved & ~good
    higher_detail = []
    for i in np.flatnonzero(higher):
        k, j = picks[i]
        replayed, dmin = replay_cost(
            game, data["t"][k], data["X"][k], data["controls"][k], j
        )
        higher_detail.append({
            "state": int(i), "trajectory": int(k), "t0": float(t0[i]),
            "ours": float(s_ours[i]), "theirs": float(s_theirs[i]),
            "theirs_replayed": float(replayed.sum()), "theirs_min_distance": dmin,
            "collision_distance": float(game.threshold),
        })  # fmt: skip
    same = solved & ~lower & ~higher
    rel = np.abs(ours - theirs) / np.maximum(np.abs(theirs), 1e-12)
    result = {
        "file": path.name,
        "game": type(game).__name__,
        "states": int(len(x0)),
        "solved": int(solved.sum()),
        "as_good": int(good.sum()),
        "lower": [int(i) for i in np.flatnonzero(lower)],
        "higher": higher_detail,
        "same_max_rel_value_diff": float(rel[same].max()) if same.any() else None,
        "ours_colliding": int(sum(
            bool(np.any([game.in_collision(s) for s in st])) for st in np.asarray(eq.states)[solved]
        )),  # fmt: skip
        "seconds": seconds,
    }
    n = len(x0)
    print(
        f"{path.name}: {type(game).__name__}, {n} states, solved {solved.sum()}/{n}, "
        f"as good {good.sum()}/{n} ({100 * good.mean():.1f} %), lower {lower.sum()}, "
        f"higher {higher.sum()}, same-equilibrium max rel value diff "
        f"{result['same_max_rel_value_diff']}, ours colliding {result['ours_colliding']}, "
        f"{seconds:.0f} s"
    )
    for h in higher_detail:
        print(
            f"  higher: state {h['state']} (t0 {h['t0']:.2f}): ours {h['ours']:.3f}, theirs "
            f"{h['theirs']:.3f}, their trajectory replayed {h['theirs_replayed']:.3f}, "
            f"min distance {h['theirs_min_distance']:.2f} (collision <= "
            f"{h['collision_distance']})"
        )
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("paths", nargs="+", type=Path)
    p.add_argument("--max-states", type=int, default=None, help="N evenly spaced states per file")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/authors_cars.json"))
    args = p.parse_args()
    provenance = _results.provenance("authors_cars.py")
    files = []
    for path in args.paths:
        files += sorted(path.rglob("*.mat")) if path.is_dir() else [path]
    results = [r for f in files if (r := compare_file(f, args.max_states)) is not None]
    _results.write_json(args.out, {
        "benchmark": "authors_cars",
        **provenance,
        "machine": _results.machine(),
        "as_good_tolerance": AS_GOOD,
        "files": results,
    })  # fmt: skip


if __name__ == "__main__":
    main()
