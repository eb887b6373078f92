"""Speed of the PMP-compliance acquisition (issue 5: <= 50 ms for 50 candidates x 31 start
times after compilation, on the CPU).

    python benchmarks/acquisition_speed.py [--candidates 50] [--repeats 30] [--runs 20]
        [--model OUT/models/static-0060.eqx]

Scores `--candidates` Latin-hypercube states of X0 at every time of T0 (31 start times)
with a freshly initialised co-state network (the cost does not depend on the weights):
one model (`acquisition_scores`) and `--runs` stacked models at once
(`acquisition_scores_many`, as the active learner calls it). Prints and writes
`benchmarks/results/acquisition_speed.json`: compile time (first call) and the median /
min of `--repeats` further calls. With `--model` (a checkpoint of trained co-state networks,
e.g. from `nash-jax reproduce --quick`), also how the ranking of its first network's scores
depends on the RK4 step count (Spearman correlation with 300 steps, overlap of the top-10
states), the basis of `DEFAULT_STEPS`.
"""

import argparse
import json
from pathlib import Path

import jax
import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it
from nash_jax import data
from nash_jax.learn._acquisition import acquisition_scores, acquisition_scores_many
from nash_jax.learn._models import make_model, stack_models

import _results  # noqa: E402  (benchmarks/_results.py)
from _timing import timed as _time  # noqa: E402  (benchmarks/_timing.py)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--candidates", type=int, default=50)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--model", type=Path, default=None)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/acquisition_speed.json"))
    args = p.parse_args()
    game = nash_jax.intersection()
    times = data.default_times(game)
    x0 = nash_jax.latin_hypercube(game, args.candidates, seed=0)
    keys = jax.random.split(jax.random.key(0), args.runs)
    models = [make_model("costate", game, None, k) for k in keys]
    one = _time(lambda: acquisition_scores(models[0].structure, game, x0, times), args.repeats)
    stacked = stack_models(models)
    x0_many = np.broadcast_to(x0, (args.runs,) + x0.shape)
    many = _time(lambda: acquisition_scores_many(stacked, game, x0_many, times), max(args.repeats // 5, 3))
    report = {
        "command": f"python benchmarks/acquisition_speed.py --candidates {args.candidates} --repeats {args.repeats} --runs {args.runs}"
        + (f" --model {args.model}" if args.model else ""),
        "machine": _results.machine(),
        "candidates": args.candidates,
        "start_times": int(len(times)),
        "one_model": {"first_call_s": one[0], "median_s": one[1], "min_s": one[2]},
        f"{args.runs}_models": {"first_call_s": many[0], "median_s": many[1], "min_s": many[2]},
    }
    if args.model is not None:
        import equinox as eqx
        from scipy import stats

        from nash_jax.learn import load_models

        trained, _ = load_models(args.model)
        first = jax.tree.map(lambda a: a[0] if eqx.is_array(a) else a, trained)
        x7 = nash_jax.latin_hypercube(game, args.candidates, seed=7)
        scores = {k: np.asarray(acquisition_scores(first.structure, game, x7, times, steps=k)) for k in (25, 50, 100, 300)}

        def top(s, k=10):
            return set(np.argsort(-s.max(axis=1))[:k].tolist())

        report["ranking_vs_300_steps"] = {
            k: {
                "spearman": float(stats.spearmanr(scores[k][:, :-1].ravel(), scores[300][:, :-1].ravel()).statistic),
                "top10_overlap": len(top(scores[k]) & top(scores[300])),
                "seconds": _time(lambda k=k: acquisition_scores(first.structure, game, x7, times, steps=k), 5)[1],
            }
            for k in (25, 50, 100)
        }
        report["model"] = str(args.model)
    print(json.dumps(report, indent=1))
    _results.write_json(args.out, report)


if __name__ == "__main__":
    main()
