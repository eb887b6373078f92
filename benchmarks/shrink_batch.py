"""`TrainOptions(shrink_batch=True)` against the full batch: wall time of `train_many` with
the paper's early stopping (patience 500), the first call (its compilations included) and a
second call (compiled programs reused, as in the experiment's repeated active retrainings).

    python benchmarks/shrink_batch.py --data runs/paper [--sizes 50 100] [--runs 20]
        [--kind costate] [--warm-start] [--out benchmarks/results/shrink_batch.json]

For each size: `--runs` random subsets of the train split and initial weights (with
`--warm-start`, the weights a first, untimed training on the same sets returned, so that
runs stop further apart, as warm-started retrainings do). Both variants train the same
models on the same sets with chunks of 50 epochs; each variant compiles its own programs.
Prints and writes JSON (stop epochs, whether both variants returned equal results, machine,
load average, command line).
"""

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

import nash_jax  # noqa: F401  first: it sets up the CPU backend before JAX starts it

import jax  # noqa: E402

from nash_jax import learn  # noqa: E402
import _results  # noqa: E402  (benchmarks/_results.py)
from _training_data import TrainingData  # noqa: E402  (benchmarks/_training_data.py)


def _args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=Path("runs/paper"))
    p.add_argument("--sizes", type=int, nargs="+", default=[50, 100])
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--kind", choices=("costate", "value"), default="costate")
    p.add_argument("--warm-start", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/shrink_batch.json"))
    return p.parse_args(argv)


def _wall(fn):
    t = time.perf_counter()
    models, history = fn()
    jax.block_until_ready(history.epochs)
    return time.perf_counter() - t, models, history


def main(argv=None) -> dict:
    args = _args(argv)
    data = TrainingData(args.data)
    validation = data.validation
    out = {"benchmark": "shrink_batch", "command": [sys.executable, *sys.argv], "args": {k: str(v) for k, v in vars(args).items()},
           "machine": _results.machine(), "results": []}  # fmt: skip
    for size in args.sizes:
        sets = learn.stack_sets(data.random_sets(size, args.runs, np.random.default_rng([args.seed, size])))
        models = learn.make_models(args.kind, data.game, sets, jax.random.split(jax.random.key(args.seed), args.runs))
        if args.warm_start:
            models, _ = learn.train_many(models, sets, validation, learn.TrainOptions())
        variants = {name: learn.TrainOptions(chunk_epochs=50, shrink_batch=shrink)
                    for name, shrink in (("full batch", False), ("shrink_batch", True))}  # fmt: skip
        calls = {name: [] for name in variants}
        results = {}
        for name, opts in [*variants.items(), *variants.items()]:  # first calls, then second calls
            seconds, trained, history = _wall(lambda: learn.train_many(models, sets, validation, opts))
            calls[name].append(seconds)
            results[name] = (trained, history)
        (m_full, h_full), (m_shrink, h_shrink) = results["full batch"], results["shrink_batch"]
        same = bool(np.array_equal(h_full.epochs, h_shrink.epochs)) and all(
            np.array_equal(a, b) for a, b in zip(jax.tree.leaves(m_full), jax.tree.leaves(m_shrink)) if hasattr(a, "shape"))
        epochs = np.asarray(h_full.epochs)
        row = {"kind": args.kind, "trajectories": size, "runs": args.runs, "warm_start": args.warm_start,
               "stop_epochs": epochs.tolist(), "first_call_s": {k: v[0] for k, v in calls.items()},
               "second_call_s": {k: v[1] for k, v in calls.items()}, "equal_results": same}  # fmt: skip
        out["results"].append(row)
        print(f"{args.kind} {size} trajectories x {args.runs} runs{' (warm start)' if args.warm_start else ''}: "
              f"stop epochs {epochs.min()}-{epochs.max()}; first call full {calls['full batch'][0]:.1f} s, "
              f"shrink {calls['shrink_batch'][0]:.1f} s; second call full {calls['full batch'][1]:.1f} s, "
              f"shrink {calls['shrink_batch'][1]:.1f} s (ratio {calls['full batch'][1] / calls['shrink_batch'][1]:.2f}x); "
              f"equal results: {same}", flush=True)  # fmt: skip
    out["load_average_after"] = os.getloadavg()
    _results.write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
