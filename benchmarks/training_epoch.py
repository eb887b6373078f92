"""Where a training epoch's time goes (issue 4's vmapped-vs-sequential analysis, issue 5's
experiment time): `train_many` ms per epoch, with the paper's validation set, with an
8-sample validation set (the training step alone) and without the co-state trajectory term.

    python benchmarks/training_epoch.py --data runs/paper [--sizes 50 300] [--runs 1 20]
        [--kinds costate value] [--epochs 40] [--repeats 3]
        [--out benchmarks/results/training_epoch.json]

For each kind, size (train trajectories per run) and run count: random subsets of the
train split, initial weights, exactly `--epochs` epochs (early stopping off), compiled by a
first call, then the best of `--repeats` calls divided by `--epochs`. Prints and writes
JSON (machine, load average, command line).
"""

import argparse
import os
import sys
from pathlib import Path

import numpy as np

import nash_jax  # noqa: F401  first: it sets up the CPU backend before JAX starts it

import jax  # noqa: E402

from nash_jax import learn  # noqa: E402
import _results  # noqa: E402  (benchmarks/_results.py)
from _timing import timed  # noqa: E402  (benchmarks/_timing.py)
from _training_data import TrainingData  # noqa: E402  (benchmarks/_training_data.py)


def _args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=Path("runs/paper"))
    p.add_argument("--sizes", type=int, nargs="+", default=[50, 300])
    p.add_argument("--runs", type=int, nargs="+", default=[1, 20])
    p.add_argument("--kinds", nargs="+", choices=("costate", "value"), default=["costate", "value"])
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/training_epoch.json"))
    return p.parse_args(argv)


def _rows(s, n):
    return jax.tree.map(lambda a: a[:n] if a.ndim and a.shape[0] == s.weight.shape[0] else a, s)


def main(argv=None) -> dict:
    args = _args(argv)
    data = TrainingData(args.data)
    validation = data.validation
    variants = {"paper validation": (validation, 1.0), "8-sample validation": (_rows(validation, 8), 1.0),
                "8-sample validation, no trajectory term": (_rows(validation, 8), 0.0)}  # fmt: skip
    out = {"benchmark": "training_epoch", "command": [sys.executable, *sys.argv], "args": {k: str(v) for k, v in vars(args).items()},
           "machine": _results.machine(), "validation_samples": int(validation.size), "results": []}  # fmt: skip
    for kind in args.kinds:
        for size in args.sizes:
            for R in args.runs:
                sets = learn.stack_sets(data.random_sets(size, R, np.random.default_rng([args.seed, size, R])))
                models = learn.make_models(kind, data.game, sets, jax.random.split(jax.random.key(args.seed), R))
                for name, (val, weight) in variants.items():
                    if kind == "value" and weight == 0.0:
                        continue  # the value network has no trajectory term
                    opts = learn.TrainOptions(max_epochs=args.epochs, patience=args.epochs + 1,
                                              chunk_epochs=args.epochs, trajectory_weight=weight)  # fmt: skip
                    first, _, best = timed(lambda: learn.train_many(models, sets, val, opts), args.repeats)
                    row = {"kind": kind, "trajectories": size, "samples_per_run": int(sets.weight.shape[1]), "runs": R,
                           "variant": name, "ms_per_epoch": 1e3 * best / args.epochs,
                           "ms_per_run_epoch": 1e3 * best / (args.epochs * R), "first_call_s": first}  # fmt: skip
                    out["results"].append(row)
                    print(f"{kind:8s} {size:4d} trajectories x {R:2d} runs, {name:40s}: {row['ms_per_epoch']:8.2f} ms/epoch "
                          f"({row['ms_per_run_epoch']:.2f} ms per run-epoch)", flush=True)  # fmt: skip
    out["load_average_after"] = os.getloadavg()
    _results.write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
