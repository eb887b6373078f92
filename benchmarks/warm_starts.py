"""Warm starts from states solved before (`nash_jax.nearest_warm_starts`) and from models
trained on them (`solve(..., warm_start=model)`) against the cold multi-start search, on
fresh states of game variants (docs/BENCHMARKS.md, "Warm starts from solved states").

    python benchmarks/warm_starts.py [--pool 2048] [--n 2048] [--seed 0] [--k 2]
        [--only NAME ...] [--cold-fractions 0.25 ...] [--models costate value]
        [--epochs 3000] [--times 31]
        [--out benchmarks/results/warm_starts.json]

For every variant of `benchmarks/_variants.py`'s catalogue (or `--only` those; variants
whose target speed is each player's own are skipped: their game differs per state), t0 = 0:

1. the pool: `solve` with its defaults on `--pool` Latin-hypercube states of the variant's
   box (`--seed`);
2. on `--n` fresh states (`--seed + 1`), `solve` cold (the defaults) and warm-started
   from `nearest_warm_starts(pool, x0, k=--k)`; each twice, timed on the second call
   (the first compiles what it needs), the warm one including `nearest_warm_starts`;
3. for each of `--cold-fractions`: the fresh states alone in two stages
   (`SolverOptions(cold_fraction=...)`: that fraction of them cold, the others
   warm-started from the nearest of those), timed the same way;
4. for each of `--models`: a model of that kind trained on the pool (its converged
   states sampled on `--times` instants of `[0, T]`, one in eight held out for early
   stopping; the paper's training options with at most `--epochs` epochs), then `solve`
   warm-started from the model alone and from the model and the nearest solved states
   together, timed the same way (the model's roll-outs inside).

Per variant and starts: states/s against the cold search's and their ratio,
lane-iterations per state (every start's Newton iterations summed over the batch, per
state), the warm starts' convergence, the states that fell back to the cold tiers, and
quality against the cold search: as good (within 0.1 % of the cold sum relative to
`max(|cold|, 1)`, or lower), worse, lower, worst excess. Prints a table, writes the JSON
(the nearest states' figures under `warm_*` keys, a model's under its kind).
"""

import argparse
import time
from pathlib import Path

import jax
import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it

import _results  # noqa: E402  (benchmarks/_results.py)
import _variants  # noqa: E402


def _timed(fn):
    fn()
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def run_variant(variant, args) -> dict:
    game = variant.game()
    G = sum(len(t) for t in game.guess_controls())
    pool_x = nash_jax.latin_hypercube(variant.box, args.pool, seed=args.seed)
    x0 = nash_jax.latin_hypercube(variant.box, args.n, seed=args.seed + 1)
    start = time.perf_counter()
    pool = nash_jax.solve(game, pool_x)
    pool_seconds = time.perf_counter() - start
    cold, cold_seconds = _timed(lambda: nash_jax.solve(game, x0))

    def warm_solve():
        starts = nash_jax.nearest_warm_starts(pool, x0, k=args.k)
        return nash_jax.solve(game, x0, warm_start=starts), starts

    (warm, starts), warm_seconds = _timed(warm_solve)
    row = {
        "variant": variant.name,
        "params": variant.params,
        "box": [np.asarray(b).tolist() for b in variant.box],
        "pool_states": args.pool,
        "pool_converged": int(np.sum(np.asarray(pool.converged))),
        "pool_seconds": pool_seconds,
        "states": args.n,
        "k": args.k,
        "cold_seconds": cold_seconds,
        "cold_states_per_second": args.n / cold_seconds,
        "cold_lane_iterations_per_state": float(np.asarray(cold.guess_iterations).sum() / args.n),
        "cold_converged": int(np.isfinite(_variants.totals(cold)).sum()),
        **_against_cold("warm", cold, cold_seconds, warm, warm_seconds, G, len(starts), args.n),
    }
    for fraction in args.cold_fractions:
        options = nash_jax.SolverOptions(cold_fraction=fraction)
        out, seconds = _timed(lambda: nash_jax.solve(game, x0, options=options))
        row.update(_against_cold(f"two stages {fraction:g}", cold, cold_seconds, out, seconds, G, 2, args.n))
    for kind in args.models:
        model, seconds = _trained(kind, game, pool, args)
        row[f"{kind}_training_seconds"] = seconds
        # timed with the model's roll-outs (and `nearest_warm_starts`) inside
        for name, given, W in (
            (kind, lambda: model, 1),
            (f"{kind}+nearest", lambda: [model, *nash_jax.nearest_warm_starts(pool, x0, k=args.k)], 1 + args.k),
        ):  # fmt: skip
            out, seconds = _timed(lambda given=given: nash_jax.solve(game, x0, warm_start=given()))
            row.update(_against_cold(name, cold, cold_seconds, out, seconds, G, W, args.n))
    return row


def _against_cold(name, cold, cold_seconds, warm, warm_seconds, G, W, n) -> dict:
    """Speed, iterations and quality of the warm-started solve `warm` (`W` warm-start
    columns from `G`) against the cold one, keys prefixed `name`."""
    c, w = _variants.totals(cold), _variants.totals(warm)
    ex = _variants.excess(w, c)
    known = np.isfinite(c)
    warm_ok = np.asarray(warm.guess_converged)[:, G : G + W]
    misses = ex[known & (ex > _variants.AS_GOOD_RTOL)]
    status = np.asarray(warm.guess_status)
    out = {
        "seconds": warm_seconds,
        "states_per_second": n / warm_seconds,
        "speedup": cold_seconds / warm_seconds,
        "lane_iterations_per_state": float(np.asarray(warm.guess_iterations).sum() / n),
        "starts_given_per_state": float(np.sum(status[:, G : G + W] != nash_jax.GuessStatus.NOT_RUN) / n),
        "converged_rate": float(np.mean(warm_ok.any(axis=1))),
        "fell_back_to_cold": int(np.sum(np.any(status[:, :G] != nash_jax.GuessStatus.NOT_RUN, axis=1))),
        "converged": int(np.isfinite(w).sum()),
        "as_good_rate": float(np.mean((ex <= _variants.AS_GOOD_RTOL)[known])),
        "worse": int(misses.size),
        "lower": int(np.sum(_variants.excess(c, w) > _variants.AS_GOOD_RTOL)),
        "worst_excess": float(np.max(misses)) if misses.size else 0.0,
    }
    return {f"{name}_{key}": value for key, value in out.items()}


def _trained(kind, game, pool, args):
    """A `kind` model trained on the pool's converged states (one in eight held out for
    validation), with the paper's training options but `--epochs`; and the seconds."""
    from nash_jax import learn
    from nash_jax.learn._active import interpolated_samples

    start = time.perf_counter()
    times = np.linspace(0.0, float(game.horizon), args.times)
    split = interpolated_samples(pool, game, times)
    ok = np.random.default_rng(args.seed).permutation(np.flatnonzero(split["converged"]))
    held = ok.size // 8
    train = learn.training_set(split, game, times, indices=ok[held:])
    validation = learn.training_set(split, game, times, indices=ok[:held], trajectories=True)
    model = learn.make_model(kind, game, train, jax.random.PRNGKey(args.seed))
    model, _ = learn.train(model, train, validation, learn.TrainOptions(max_epochs=args.epochs))
    return model, time.perf_counter() - start


def _table(rows) -> str:
    head = (f"{'variant':<40} {'starts':<16} {'cold st/s':>9} {'warm st/s':>9} {'ratio':>6} {'its cold':>8} "
            f"{'its warm':>8} {'fallback':>8} {'as good':>8} {'worse':>5} {'lower':>5}")  # fmt: skip
    lines = [head]
    for r in rows:
        for m in [k[: -len("_speedup")] for k in r if k.endswith("_speedup")]:
            lines.append(
                f"{r['variant']:<40} {'nearest' if m == 'warm' else m:<16} {r['cold_states_per_second']:>9.1f} "
                f"{r[m + '_states_per_second']:>9.1f} {r[m + '_speedup']:>6.2f} "
                f"{r['cold_lane_iterations_per_state']:>8.1f} {r[m + '_lane_iterations_per_state']:>8.1f} "
                f"{r[m + '_fell_back_to_cold']:>8d} {100 * r[m + '_as_good_rate']:>7.2f}% {r[m + '_worse']:>5d} "
                f"{r[m + '_lower']:>5d}"
            )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pool", type=int, default=2048)
    p.add_argument("--n", type=int, default=2048)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--k", type=int, default=2)
    p.add_argument("--only", nargs="+", default=None)
    p.add_argument("--models", nargs="*", default=[], choices=["costate", "value"])
    p.add_argument("--cold-fractions", nargs="*", type=float, default=[])
    p.add_argument("--epochs", type=int, default=3000)
    p.add_argument("--times", type=int, default=31)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/warm_starts.json"))
    args = p.parse_args()
    variants = _variants.selected(args.only, p, own_speed=False)
    run = _results.provenance("warm_starts.py")
    rows = []
    for v in variants:
        rows.append(run_variant(v, args))
        print("\n".join(_table(rows[-1:]).splitlines()[1:]), flush=True)
    table = _table(rows)
    print("\n" + table)
    _results.write_json(args.out, {**run, "machine": _results.machine(), "as_good_rtol": _variants.AS_GOOD_RTOL,
                                   "table": table, "variants": rows})  # fmt: skip


if __name__ == "__main__":
    main()
