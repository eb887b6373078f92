"""Is `nash_jax.solve` with its defaults as good as the best known equilibrium on game
variants nobody tuned it for? (docs/BENCHMARKS.md, "Robustness of the search")

    python benchmarks/robustness.py [--n 64] [--seed 7] [--scipy-n 4] [--scipy-processes 2]
        [--only NAME ...] [--reference OLD.json ...] [--out benchmarks/results/robustness.json]

For every variant of `benchmarks/_variants.py`'s catalogue (penalty sharpness gamma 5-40,
per-player and shared penalties with theta (1, 1), (5, 5), (1, 5), target speeds 18,
per-player and each player's own initial speed, the paper's X0 and wider domains), on `--n`
Latin-hypercube states of the variant's box (`--seed`), t0 = 0:

1. `solve` with its defaults (no option per variant), twice: states/s from the second call
   (the first compiles what the variant needs);
2. the exhaustive nash_jax search: the game's 7 guesses and a 6 x 6 grid of constant
   controls (43 guesses, one tier), through the continuation, and where the game has a
   continuation also without it;
3. scipy's `solve_bvp` (tol 1e-3, the 12 `RICH_GUESSES`) on the first `--scipy-n` states.

Per state the best known `V_1 + V_2` is the lowest converged one of all of them. Per
variant and search: converged %, as good % (converged, and within 0.1 % of the best known
relative to `max(|best|, 1)`, or lower), the worst and median excess of the misses, and
for the defaults states/s, the single-start (not `confident`) % and distinct equilibria
per state. Prints a table, writes the JSON and a PNG (`--out` with `.png`).

`--reference OLD.json ...`: earlier runs of this script on the same `--n` and `--seed`
(checked): their best known sums are reused and only the defaults are solved; the best
known is the lowest of them all per state. The exhaustive and scipy entries of the JSON
are then those of the last reference run holding the variant (its quality figures
against its own best known), and the JSON names every reference run's command and
source. The exhaustive search runs with `solve`'s options of its own run (e.g. before or
after a change of the grid refinement): the lowest of several runs is the best known of
all of them.
"""

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it
from nash_jax._reference import _intersection as ref

import _results  # noqa: E402  (benchmarks/_results.py)
import _variants  # noqa: E402

GRID = np.array([(a, b) for a in np.linspace(-5, 10, 6) for b in np.linspace(-5, 10, 6)])


def _scipy(variant, game, x0, processes) -> np.ndarray:
    params = ref.params_of(game)
    if not variant.own_speed:
        res = ref.solve_states(x0, params=params, processes=processes)
        return np.where(res.converged, res.values.sum(axis=1), np.inf)
    out = []
    for x in x0:
        p = dataclasses.replace(params, vbar=(float(x[1]), float(x[3])))
        res = ref.solve_states(x[None], params=p)
        out.append(res.values.sum() if res.converged[0] else np.inf)
    return np.asarray(out)


def _quality(totals: np.ndarray, best: np.ndarray) -> dict[str, Any]:
    ex = _variants.excess(totals, best)
    known = np.isfinite(best)
    good = known & (ex <= _variants.AS_GOOD_RTOL)
    misses = ex[known & ~good]
    finite_misses = misses[np.isfinite(misses)]
    return {
        "states": int(totals.size),
        "converged_rate": float(np.mean(np.isfinite(totals))),
        "as_good_rate": float(good.sum() / max(known.sum(), 1)),
        "misses": int(misses.size),
        "worst_excess": float(np.max(misses)) if misses.size else 0.0,
        "median_excess_of_finite_misses": float(np.median(finite_misses)) if finite_misses.size else None,
    }


def run_variant(variant, args, reference: dict[str, Any] | None = None) -> dict[str, Any]:
    game = variant.game()
    x0 = nash_jax.latin_hypercube(variant.box, args.n, seed=args.seed)
    solve = lambda **kw: _variants.solve_variant(game, x0, variant.own_speed, **kw)  # noqa: E731
    start = time.perf_counter()
    solve()
    first = time.perf_counter() - start
    start = time.perf_counter()
    eq = solve()
    second = time.perf_counter() - start
    searches = {"defaults": _variants.totals(eq)}
    if reference is None:
        guesses = np.concatenate([np.concatenate([np.asarray(t) for t in game.guess_controls()]), GRID])
        searches["exhaustive"] = _variants.totals(solve(guesses=guesses))
        if game.continuation():
            direct = nash_jax.SolverOptions(continuation=False)
            searches["exhaustive, no continuation"] = _variants.totals(solve(guesses=guesses, options=direct))
    best = np.min(np.stack(list(searches.values())), axis=0)
    if reference is not None:
        best = np.minimum(best, np.asarray(reference["best_known_totals"], dtype=float))
    m = min(args.scipy_n, args.n) if reference is None else 0
    scipy_totals = None
    if m:
        start = time.perf_counter()
        scipy_totals = _scipy(variant, game, x0[:m], args.scipy_processes)
        scipy_seconds = time.perf_counter() - start
        best[:m] = np.minimum(best[:m], scipy_totals)
    out = {
        "variant": variant.name,
        "params": variant.params,
        "box": [np.asarray(b).tolist() for b in variant.box],
        "own_speed": variant.own_speed,
        "first_call_seconds": first,
        "seconds": second,
        "states_per_second": args.n / second,
        "single_start_rate": float(np.mean(np.asarray(eq.converged) & ~np.asarray(eq.confident))),
        "mean_distinct": float(np.mean(np.asarray(eq.distinct)[np.asarray(eq.converged)])),
        "lane_iterations_per_state": float(np.asarray(eq.guess_iterations).sum(axis=1).mean()),
        "quality": {name: _quality(t, best) for name, t in searches.items()},
        "best_known_totals": best.tolist(),
        "defaults_totals": searches["defaults"].tolist(),
    }
    if reference is not None:
        for name, q in reference["quality"].items():
            if name not in ("defaults", "defaults on the scipy subset"):
                out["quality"][name] = q
        if "scipy_seconds" in reference:
            out["scipy_seconds"] = reference["scipy_seconds"]
    if scipy_totals is not None:
        out["quality"]["scipy rich12 (subset)"] = _quality(scipy_totals, best[:m])
        out["quality"]["defaults on the scipy subset"] = _quality(searches["defaults"][:m], best[:m])
        out["scipy_seconds"] = scipy_seconds
    return out


def _table(rows) -> str:
    head = (f"{'variant':<40}{'conv %':>8}{'as good %':>10}{'worst':>9}{'states/s':>10}"
            f"{'single %':>9}{'exh. good %':>12}{'scipy good':>11}")  # fmt: skip
    lines = [head]
    for r in rows:
        q = r["quality"]
        d, e = q["defaults"], q["exhaustive"]
        s = q.get("scipy rich12 (subset)")
        scipy = f"{round(s['as_good_rate'] * s['states'])}/{s['states']}" if s else "-"
        worst = d["worst_excess"]
        lines.append(
            f"{r['variant']:<40}{100 * d['converged_rate']:>8.1f}{100 * d['as_good_rate']:>10.1f}"
            f"{('inf' if not np.isfinite(worst) else f'{worst:.2g}'):>9}"
            f"{r['states_per_second']:>10.1f}{100 * r['single_start_rate']:>9.1f}"
            f"{100 * e['as_good_rate']:>12.1f}{scipy:>11}"
        )
    return "\n".join(lines)


def _plot(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["variant"] for r in rows]
    kinds = [("defaults", "solve defaults"), ("exhaustive", "43 guesses, one tier"),
             ("exhaustive, no continuation", "43 guesses, no continuation")]  # fmt: skip
    fig, ax = plt.subplots(figsize=(10, 0.45 * len(rows) + 1.5))
    y = np.arange(len(rows))
    for k, (key, label) in enumerate(kinds):
        vals = [100 * r["quality"][key]["as_good_rate"] if key in r["quality"] else np.nan for r in rows]
        ax.barh(y + (k - 1) * 0.27, vals, height=0.27, label=label)
    ax.axvline(99, color="k", lw=0.8, ls="--")
    ax.set_yticks(y, names)
    ax.invert_yaxis()
    ax.set_xlim(0, 101)
    ax.set_xlabel("states as good as the best known equilibrium (%)")
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=3, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=64)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--scipy-n", type=int, default=4)
    p.add_argument("--scipy-processes", type=int, default=2)
    p.add_argument("--only", nargs="*", default=None, help="variant names to run")
    p.add_argument("--reference", type=Path, nargs="+", default=None,
                   help="earlier runs' JSON (same --n, --seed) whose best known sums to reuse")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/robustness.json"))
    args = p.parse_args()
    variants = _variants.selected(args.only, p)
    references, reference_run = {}, None
    for path in args.reference or ():
        old = json.loads(path.read_text())
        ran = p.parse_args(old["command"].split()[2:])
        if (ran.n, ran.seed) != (args.n, args.seed):
            p.error(f"--reference {path} ran --n {ran.n} --seed {ran.seed}, "
                    f"not --n {args.n} --seed {args.seed}")  # fmt: skip
        for r in old["variants"]:
            if r["variant"] in references:  # the lowest of the runs' best known sums
                r = dict(r, best_known_totals=np.minimum(
                    references[r["variant"]]["best_known_totals"], r["best_known_totals"]).tolist())  # fmt: skip
            references[r["variant"]] = r
        reference_run = (reference_run or []) + [
            {"path": str(path), "command": old["command"], "source": old["source"]}
        ]
    missing = [v.name for v in variants if args.reference and v.name not in references]
    if missing:
        p.error(f"--reference {args.reference} lack(s) the variant(s) {missing}")
    run = _results.provenance("robustness.py")
    rows = []
    for v in variants:
        rows.append(run_variant(v, args, references.get(v.name)))
        print(_table(rows[-1:]).splitlines()[-1], flush=True)
    table = _table(rows)
    print("\n" + table)
    _results.write_json(args.out, {
        **run,
        "machine": _results.machine(),
        "as_good_rtol": _variants.AS_GOOD_RTOL,
        "reference_run": reference_run,
        "table": table,
        "variants": rows,
    })  # fmt: skip
    _plot(rows, args.out.with_suffix(".png"))


if __name__ == "__main__":
    main()
