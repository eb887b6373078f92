"""Warm starts from states solved before (`nash_jax.nearest_warm_starts`) against the
cold multi-start search, on fresh states of game variants (docs/BENCHMARKS.md, "Warm
starts from solved states").

    python benchmarks/warm_starts.py [--pool 2048] [--n 2048] [--seed 0] [--k 2]
        [--only NAME ...] [--out benchmarks/results/warm_starts.json]

For every variant of `benchmarks/_variants.py`'s catalogue (or `--only` those; variants
whose target speed is each player's own are skipped: their game differs per state), t0 = 0:

1. the pool: `solve` with its defaults on `--pool` Latin-hypercube states of the variant's
   box (`--seed`);
2. on `--n` fresh states (`--seed + 1`), `solve` cold (the defaults) and warm-started
   from `nearest_warm_starts(pool, x0, k=--k)`; each twice, timed on the second call
   (the first compiles what it needs), the warm one including `nearest_warm_starts`.

Per variant: states/s of both and their ratio, lane-iterations per state (every start's
Newton iterations summed over the batch, per state), the warm starts' convergence, the
states that fell back to the cold tiers, and quality against the cold search: as good
(within 0.1 % of the cold sum relative to `max(|cold|, 1)`, or lower), worse, lower, worst
excess. Prints a table, writes the JSON.
"""

import argparse
import time
from pathlib import Path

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
    c, w = _variants.totals(cold), _variants.totals(warm)
    ex = _variants.excess(w, c)
    known = np.isfinite(c)
    given = np.stack([np.asarray(s.source) >= 0 for s in starts], axis=1)
    warm_ok = np.asarray(warm.guess_converged)[:, G : G + len(starts)]
    misses = ex[known & (ex > _variants.AS_GOOD_RTOL)]
    status = np.asarray(warm.guess_status)
    return {
        "variant": variant.name,
        "params": variant.params,
        "box": [np.asarray(b).tolist() for b in variant.box],
        "pool_states": args.pool,
        "pool_converged": int(np.sum(np.asarray(pool.converged))),
        "pool_seconds": pool_seconds,
        "states": args.n,
        "k": args.k,
        "cold_seconds": cold_seconds,
        "warm_seconds": warm_seconds,
        "cold_states_per_second": args.n / cold_seconds,
        "warm_states_per_second": args.n / warm_seconds,
        "speedup": cold_seconds / warm_seconds,
        "cold_lane_iterations_per_state": float(np.asarray(cold.guess_iterations).sum() / args.n),
        "warm_lane_iterations_per_state": float(np.asarray(warm.guess_iterations).sum() / args.n),
        "warm_starts_given_per_state": float(given.sum() / args.n),
        "warm_converged_rate": float(np.mean(warm_ok.any(axis=1))),
        "fell_back_to_cold": int(np.sum(np.any(status[:, :G] != nash_jax.GuessStatus.NOT_RUN, axis=1))),
        "cold_converged": int(known.sum()),
        "warm_converged": int(np.isfinite(w).sum()),
        "as_good_rate": float(np.mean((ex <= _variants.AS_GOOD_RTOL)[known])),
        "worse": int(misses.size),
        "lower": int(np.sum(_variants.excess(c, w) > _variants.AS_GOOD_RTOL)),
        "worst_excess": float(np.max(misses)) if misses.size else 0.0,
    }


def _table(rows) -> str:
    head = (f"{'variant':<40} {'cold st/s':>9} {'warm st/s':>9} {'ratio':>6} {'its cold':>8} "
            f"{'its warm':>8} {'fallback':>8} {'as good':>8} {'worse':>5} {'lower':>5}")  # fmt: skip
    lines = [head]
    for r in rows:
        lines.append(
            f"{r['variant']:<40} {r['cold_states_per_second']:>9.1f} {r['warm_states_per_second']:>9.1f} "
            f"{r['speedup']:>6.2f} {r['cold_lane_iterations_per_state']:>8.1f} "
            f"{r['warm_lane_iterations_per_state']:>8.1f} {r['fell_back_to_cold']:>8d} "
            f"{100 * r['as_good_rate']:>7.2f}% {r['worse']:>5d} {r['lower']:>5d}"
        )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pool", type=int, default=2048)
    p.add_argument("--n", type=int, default=2048)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--k", type=int, default=2)
    p.add_argument("--only", nargs="+", default=None)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/warm_starts.json"))
    args = p.parse_args()
    variants = [v for v in _variants.CATALOGUE if not v.own_speed and (not args.only or v.name in args.only)]
    run = _results.provenance("warm_starts.py")
    rows = []
    for v in variants:
        rows.append(run_variant(v, args))
        print(_table(rows[-1:]).splitlines()[-1], flush=True)
    table = _table(rows)
    print("\n" + table)
    _results.write_json(args.out, {**run, "machine": _results.machine(), "as_good_rtol": _variants.AS_GOOD_RTOL,
                                   "table": table, "variants": rows})  # fmt: skip


if __name__ == "__main__":
    main()
