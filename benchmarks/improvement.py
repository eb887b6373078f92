"""What the improvement pass of `solve` (`SolverOptions.improvement_neighbours`) buys and
costs, on a game with many equilibria per state and on the paper's game.

    python benchmarks/improvement.py [--k 0,2,4] [--out benchmarks/results/improvement.json]

Cases: the 3-player intersection on 64 Latin-hypercube states of its box (seeds 0 and 1),
against the lowest converged `V_1 + V_2 + V_3` of an exhaustive search (constant controls
in one tier: the game's own guesses, the 6 passing orders `(5, 0, -5)` permuted, the grid
`{-5, 0, 5, 10}^3`, duplicates removed); the paper's 2-player game on 256 states (seed 0),
against the lowest of every run here. Per case and `k`: as good (converged and within 0.1 % of the best known,
relative to `max(|best|, 1)`, or lower), the worst excess, states improved over `k = 0`,
lane-iterations per state (Newton iterations of every start, summed), and the wall time
of a second, identical call (compiled programs) and of the first.
"""

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _results  # noqa: E402  (benchmarks/_results.py)
from _variants import AS_GOOD_RTOL, excess, totals  # noqa: E402  (benchmarks/_variants.py)


def _exhaustive_guesses(game) -> np.ndarray:
    own = np.concatenate([np.asarray(t, float) for t in game.guess_controls()])
    orders = [[(5.0, 0.0, -5.0)[p.index(i)] for i in range(3)] for p in itertools.permutations(range(3))]
    grid = np.array(list(itertools.product([-5.0, 0.0, 5.0, 10.0], repeat=3)))
    rows = np.clip(np.vstack([own, orders, grid]), np.asarray(game.control_lower), np.asarray(game.control_upper))
    return np.unique(rows, axis=0)


def run_case(name, game, n, seed, ks, exhaustive) -> dict:
    x0 = nash_jax.latin_hypercube(game, n, seed=seed)
    runs, searches = {}, {}
    if exhaustive:
        start = time.perf_counter()
        searches["exhaustive"] = totals(nash_jax.solve(game, x0, guesses=[_exhaustive_guesses(game)]))
        print(f"{name}: exhaustive search {time.perf_counter() - start:.1f} s", flush=True)
    for k in ks:
        options = nash_jax.SolverOptions(improvement_neighbours=k)
        start = time.perf_counter()
        nash_jax.solve(game, x0, options=options)
        first = time.perf_counter() - start
        start = time.perf_counter()
        eq = nash_jax.solve(game, x0, options=options)
        second = time.perf_counter() - start
        searches[f"k={k}"] = totals(eq)
        runs[k] = {
            "first_call_s": first, "second_call_s": second,
            "lane_iterations_per_state": float(np.asarray(eq.guess_iterations).sum(axis=1).mean()),
            "converged_percent": 100.0 * float(np.mean(np.asarray(eq.converged))),
            "confident_percent": 100.0 * float(np.mean(np.asarray(eq.confident))),
        }  # fmt: skip
    best = np.min(np.stack(list(searches.values())), axis=0)
    base = searches[f"k={ks[0]}"]
    for k in ks:
        t = searches[f"k={k}"]
        over = excess(t, best)
        runs[k]["as_good_percent"] = 100.0 * float(np.mean(over <= AS_GOOD_RTOL))
        runs[k]["worst_excess_percent"] = 100.0 * float(np.max(over))
        runs[k]["improved_over_first_k"] = int(np.sum(excess(t, base) < -AS_GOOD_RTOL))
        r = runs[k]
        print(
            f"{name:28s} k={k}: as good {r['as_good_percent']:5.1f} % (worst +{r['worst_excess_percent']:.2f} %), "
            f"improved {r['improved_over_first_k']:3d}, lane-its/state {r['lane_iterations_per_state']:6.1f}, "
            f"second call {r['second_call_s']:6.1f} s (first {r['first_call_s']:6.1f} s)",
            flush=True,
        )
    out = {"game": name, "n": n, "seed": seed, "reference": "exhaustive + every k" if exhaustive else "every k"}
    return {**out, "runs": {str(k): r for k, r in runs.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--k", default="0,2,4", help="improvement_neighbours values, the first the baseline")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/improvement.json"))
    args = ap.parse_args()
    ks = [int(k) for k in args.k.split(",")]
    record = {**_results.provenance("improvement.py"), "machine": _results.machine(), "cases": []}
    three = nash_jax.intersection(3)
    for name, game, n, seed, exhaustive in (
        ("intersection3, seed 0", three, 64, 0, True),
        ("intersection3, seed 1", three, 64, 1, True),
        ("intersection, seed 0", nash_jax.intersection(), 256, 0, False),
    ):
        record["cases"].append(run_case(name, game, n, seed, ks, exhaustive))
        _results.write_json(args.out, record)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
