"""Throughput of the learning stack (issue 4): closed-loop evaluation and vmapped training.

    python benchmarks/learning_throughput.py --data runs/paper [--models 20] [--n-train 250]
        [--sizes 50 250] [--runs 20] [--epochs 50] [--kind costate] [--repeats 5] [--train-repeats 3]
        [--out benchmarks/results/learning_throughput.json]

What it measures, all in one run on one machine:

1. Closed loop (`nash_jax.learn.closed_loop`): `--models` stacked models of each kind
   (initial weights, normalisation fitted on `--n-train` trajectories; weights do not
   change the work) from all test-split initial states, dt = 0.03 s over [0, 3] (100
   steps). The first call compiles and runs; then `--repeats` calls, the median reported.
2. Training (`train_many` vs `train`), for each of `--sizes`: `--runs` runs of `--kind`,
   each on its own random subset of that many train trajectories, for exactly `--epochs`
   epochs (early stopping off: patience > epochs), (a) all in one vmapped `train_many`,
   (b) one `train` per run in sequence (one compiled program, reused), and (c) the same
   with a Python step per epoch (`chunk_epochs=1`: one compiled epoch, then the
   early-stopping check in Python, as a training loop written epoch by epoch runs; the
   authors' PyTorch code trained so). Each path is compiled first by a warm-up call on the
   same shapes (timed separately); then the three are timed `--train-repeats` times,
   interleaved; the ratios are best (b) / best (a) and best (c) / best (a).

Prints the figures and writes them, machine information and the command line to a JSON
file (atomically).
"""

import argparse
import datetime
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
    p.add_argument("--models", type=int, default=20, help="stacked models in the closed loop")
    p.add_argument("--n-train", type=int, default=250, help="train trajectories behind each closed-loop model's normalisation")
    p.add_argument("--sizes", type=int, nargs="+", default=[50, 250], help="train trajectories per run (one measurement each)")
    p.add_argument("--runs", type=int, default=20, help="training runs")
    p.add_argument("--epochs", type=int, default=50, help="epochs per training run")
    p.add_argument("--train-repeats", type=int, default=3, help="interleaved timings of each training path")
    p.add_argument("--kind", choices=("value", "costate"), default="costate", help="model trained")
    p.add_argument("--repeats", type=int, default=5, help="timed closed-loop calls")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-training", action="store_true")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/learning_throughput.json"))
    return p.parse_args(argv)


def _block(tree):
    return jax.block_until_ready(tree)


def main(argv=None) -> dict:
    args = _args(argv)
    data = TrainingData(args.data)
    game = data.game
    sets = data.random_sets(args.n_train, args.models, np.random.default_rng(args.seed))
    x0 = np.asarray(data.dataset["test"]["x0"])
    out: dict = {
        "benchmark": "learning_throughput",
        "command": [sys.executable, *sys.argv],
        "started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "machine": _results.machine(),
        "closed_loop": {},
    }

    keys = jax.random.split(jax.random.key(args.seed), max(args.runs, args.models))
    for kind in ("costate", "value"):
        models = learn.make_models(kind, game, learn.stack_sets(sets[: args.models]), keys[: args.models])
        t = time.perf_counter()
        _block(learn.closed_loop(models, game, x0))
        first = time.perf_counter() - t
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            _block(learn.closed_loop(models, game, x0))
            times.append(time.perf_counter() - t)
        median = float(np.median(times))
        out["closed_loop"][kind] = {
            "models": args.models, "states": int(x0.shape[0]), "steps": 100,
            "first_call_s": first, "compile_s_estimate": first - median,
            "after_compile_s": times, "after_compile_median_s": median,
            "rollouts_per_s": args.models * x0.shape[0] / median,
        }  # fmt: skip
        print(f"closed loop {kind}: {args.models} models x {x0.shape[0]} states x 100 steps: first call "
              f"{first:.2f} s, after compile median {median:.3f} s (min {min(times):.3f}, max {max(times):.3f})")  # fmt: skip

    if not args.skip_training:
        validation = data.validation
        opts = learn.TrainOptions(max_epochs=args.epochs, patience=args.epochs + 1, chunk_epochs=args.epochs)
        per_epoch = learn.TrainOptions(max_epochs=args.epochs, patience=args.epochs + 1, chunk_epochs=1)
        R = args.runs
        out["training"] = []
        for size in args.sizes:
            runs = data.random_sets(size, R, np.random.default_rng(args.seed + size))
            cap = runs[0].size
            train_sets = learn.stack_sets(runs)
            models = learn.make_models(args.kind, game, train_sets, keys[:R])
            singles = learn.unstack_models(models)

            def vmapped():
                return _block(learn.train_many(models, train_sets, validation, opts))

            def sequential(options=opts):
                return [_block(learn.train(singles[r], runs[r], validation, options)) for r in range(R)]

            t = time.perf_counter()
            _block(learn.train_many(models, train_sets, validation, opts))
            v_first = time.perf_counter() - t
            t = time.perf_counter()
            _block(learn.train(singles[0], runs[0], validation, opts))
            s_first = time.perf_counter() - t
            t = time.perf_counter()
            _block(learn.train(singles[0], runs[0], validation, per_epoch))
            e_first = time.perf_counter() - t
            v_times, s_times, e_times = [], [], []
            for _ in range(args.train_repeats):  # interleaved: all see the same machine load
                t = time.perf_counter()
                vm, vh = vmapped()
                v_times.append(time.perf_counter() - t)
                t = time.perf_counter()
                seq = sequential()
                s_times.append(time.perf_counter() - t)
                t = time.perf_counter()
                sequential(per_epoch)
                e_times.append(time.perf_counter() - t)
            diff = max(abs(float(seq[r][1].best_validation) - float(vh.best_validation[r])) /
                       max(abs(float(seq[r][1].best_validation)), 1e-12) for r in range(R))  # fmt: skip
            v_best, s_best, e_best = min(v_times), min(s_times), min(e_times)
            record = {
                "kind": args.kind, "runs": R, "epochs": args.epochs, "n_train": size, "samples_per_run": int(cap),
                "vmapped_first_call_s": v_first, "sequential_first_run_first_call_s": s_first,
                "sequential_per_epoch_first_run_first_call_s": e_first,
                "vmapped_s": v_times, "sequential_s": s_times, "sequential_per_epoch_s": e_times,
                "ratio_sequential_over_vmapped_min": s_best / v_best,
                "ratio_sequential_over_vmapped_median": float(np.median(s_times) / np.median(v_times)),
                "ratio_sequential_per_epoch_over_vmapped_min": e_best / v_best,
                "ratio_sequential_per_epoch_over_vmapped_median": float(np.median(e_times) / np.median(v_times)),
                "ms_per_run_epoch_vmapped": 1e3 * v_best / (R * args.epochs),
                "ms_per_run_epoch_sequential": 1e3 * s_best / (R * args.epochs),
                "ms_per_run_epoch_sequential_per_epoch": 1e3 * e_best / (R * args.epochs),
                "max_relative_difference_best_validation": diff,
            }  # fmt: skip
            out["training"].append(record)
            print(f"training {args.kind}: {R} runs x {args.epochs} epochs on {size} trajectories ({cap} samples) "
                  f"each: vmapped {v_best:.2f} s (best of {args.train_repeats}; first call {v_first:.2f} s), "
                  f"sequential {s_best:.2f} s (first run's first call {s_first:.2f} s): sequential / vmapped "
                  f"{s_best / v_best:.2f}x (medians {record['ratio_sequential_over_vmapped_median']:.2f}x); "
                  f"sequential with a Python step per epoch {e_best:.2f} s, / vmapped {e_best / v_best:.2f}x "
                  f"(medians {record['ratio_sequential_per_epoch_over_vmapped_median']:.2f}x); "
                  f"max relative difference of the best validation errors {diff:.2e}", flush=True)  # fmt: skip

    _results.write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
