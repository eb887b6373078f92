"""Active learning's solves warm-started from each run's own co-state network
(`ActiveOptions.warm_start`) against the cold search, on an experiment's static networks
(docs/LEARNING.md, "Active learning: the model side").

    python benchmarks/active_warm_starts.py --experiment runs/reproduce-quick/experiment
        --data runs/reproduce-quick/data [--sizes 20 60] [--iterations 3]
        [--out benchmarks/results/active_warm_starts.json]

For each size, the experiment's static co-state networks of that size (all its runs) pick
games from the acquisition pool as an active iteration does (`active_iteration`, draws
seeded by the iteration); the picked games are solved cold and warm-started, the
retraining skipped (the same networks pick every time). Each setting runs twice and the
second, compiled, pass is reported: seconds of the solve, Newton lane-iterations per
game, games converged, and games whose warm-started sum `V_1 + V_2` is more than 0.1 %
above / below the cold one's.
"""

import argparse
import time
from pathlib import Path

import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it
import nash_jax.learn._active as active
from nash_jax.learn import load_models
from nash_jax.learn._samples import stack_sets, training_set

import _results  # noqa: E402  (benchmarks/_results.py)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--experiment", type=Path, required=True, help="an experiment directory (nash-jax experiment)")
    p.add_argument("--data", type=Path, required=True, help="its dataset directory")
    p.add_argument("--sizes", type=int, nargs="+", default=[20, 60])
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/active_warm_starts.json"))
    args = p.parse_args()
    run = _results.provenance("active_warm_starts.py")
    game = nash_jax.intersection()
    ds = nash_jax.load_dataset(args.data, game)
    pool, times = ds["acquisition"]["x0"], ds.times
    solved = {}
    real_solve = active.solve

    def solve(*a, **k):  # records the solve an iteration makes
        t = time.perf_counter()
        eq = real_solve(*a, **k)
        solved.update(seconds=time.perf_counter() - t, eq=eq)
        return eq

    active.solve = solve
    active.train_many = lambda models, sets, validation, options: (models, None)  # no retraining
    rows = []
    for size in args.sizes:
        models, header = load_models(args.experiment / "models" / f"static-{size:04d}.eqx")
        R = header["count"]
        sets = stack_sets([training_set(ds["train"], game, times, indices=np.arange(size), capacity=size * 40)] * R)
        result = {}
        for warm in (False, True, False, True):  # the second pass of each is reported
            result[warm] = []
            for it in range(args.iterations):
                state = active.initial_state(R, len(pool), np.full(R, size))
                active.active_iteration(models, state, sets, sets, game, pool, times, size + 100, seed=it,
                                        capacity=size * 40 + 400, options=active.ActiveOptions(warm_start=warm))  # fmt: skip
                eq = solved["eq"]
                result[warm].append(dict(seconds=solved["seconds"], totals=np.asarray(eq.values).sum(axis=1),
                                         its=float(np.asarray(eq.guess_iterations).sum() / len(eq.converged)),
                                         converged=int(np.asarray(eq.converged).sum())))  # fmt: skip
        for it in range(args.iterations):
            cold, warm = result[False][it], result[True][it]
            rel = (warm["totals"] - cold["totals"]) / np.maximum(np.abs(cold["totals"]), 1.0)
            row = {"size": size, "iteration": it, "games": len(cold["totals"]),
                   "cold_seconds": cold["seconds"], "warm_seconds": warm["seconds"],
                   "cold_lane_iterations_per_game": cold["its"], "warm_lane_iterations_per_game": warm["its"],
                   "cold_converged": cold["converged"], "warm_converged": warm["converged"],
                   "warm_higher": int(np.sum(rel > 1e-3)), "warm_lower": int(np.sum(rel < -1e-3)),
                   "warm_largest_excess": float(np.nanmax(rel))}  # fmt: skip
            rows.append(row)
            print(f"size {size} iteration {it}: {row['games']} games; cold {row['cold_seconds']:.2f} s, "
                  f"{row['cold_lane_iterations_per_game']:.1f} its; warm {row['warm_seconds']:.2f} s, "
                  f"{row['warm_lane_iterations_per_game']:.1f} its; converged {row['cold_converged']} / "
                  f"{row['warm_converged']}; warm higher on {row['warm_higher']} (largest {row['warm_largest_excess']:.3g}), "
                  f"lower on {row['warm_lower']}", flush=True)  # fmt: skip
    _results.write_json(args.out, {**run, "machine": _results.machine(), "experiment": str(args.experiment),
                                   "rows": rows})  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
