"""Throughput and quality of `nash_jax.solve` against scipy's `solve_bvp` (issue 2, item 5).

    python benchmarks/bvp_throughput.py --n 512 --scipy-n 16 --scipy-processes 2 \
        [--guesses tiered|default7|rich12] [--scipy-rich] [--scipy-fd-n 8]
        [--out benchmarks/results/bvp_throughput.json]

What it measures, all in one run on one machine:

1. `N` Latin-hypercube initial states of X0 (`nash_jax.latin_hypercube`, `--seed`), t0 = 0.
2. nash_jax: `nash_jax.solve` twice on the same `N` states. The first call compiles and
   runs; the second reuses the compiled programs. `states/s = N / t_second`; compile time
   = `t_first - t_second`. Success rate = fraction of states with a converged guess.
3. scipy (`nash_jax._reference._intersection.solve_states`, `solve_bvp`, tol 1e-3 as in the paper)
   on the first `--scipy-n` of the same states with the same guesses and
   `--scipy-processes` worker processes (wall time includes starting the pool).
4. With `--scipy-rich`, scipy again on the subsample from the 12 `RICH_GUESSES`: the
   quality reference.
5. Per state of the subsample: which solver found the lower `V_1 + V_2` (within 0.1 %
   relative counts as a tie), and on how many nash_jax is within 0.1 % of scipy or below.

The speed ratio is nash_jax states/s over scipy states/s from this same run. Prints a
table and writes every number, the per-state results of the subsample, machine
information and the command line to a JSON file (atomically).
"""

import argparse
import dataclasses
import datetime
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it
from nash_jax._reference import _intersection as ref

import jax  # noqa: E402  (after nash_jax on purpose)
import _results  # noqa: E402  (benchmarks/_results.py)

REL_TIE = 1e-3
"""Two values of `V_1 + V_2` within this relative distance are the same equilibrium."""

GUESS_SETS = {
    # nash_jax's default: SPEC.md's seven guesses in the game's two tiers (the second tier
    # only for states where no guess of the first converged); scipy runs the same tiers.
    "tiered": None,
    "default7": ref.DEFAULT_GUESSES_7,
    "rich12": ref.RICH_GUESSES,
}


def _args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=512, help="states solved by nash_jax (512)")
    p.add_argument("--seed", type=int, default=0, help="Latin-hypercube seed (0)")
    p.add_argument("--batch-size", type=int, default=512,
                   help="`batch_size` of nash_jax.solve (512)")  # fmt: skip
    p.add_argument("--scipy-n", type=int, default=16,
                   help="first states also solved by scipy (16)")  # fmt: skip
    p.add_argument("--scipy-processes", type=int, default=2,
                   help="scipy worker processes (2)")  # fmt: skip
    p.add_argument("--guesses", choices=sorted(GUESS_SETS), default="tiered",
                   help="initial guesses of both solvers (tiered: the game's default)")  # fmt: skip
    p.add_argument("--scipy-rich", action="store_true",
                   help="also solve the subsample with scipy from the 12 RICH_GUESSES")  # fmt: skip
    p.add_argument("--scipy-fd-n", type=int, default=0,
                   help="also time scipy with finite-difference Jacobians (solve_bvp's "
                   "default, no fun_jac/bc_jac) on the first N states (0: skip)")  # fmt: skip
    p.add_argument("--scipy-tol", type=float, default=1e-3, help="solve_bvp tol (1e-3)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/bvp_throughput.json"))
    a = p.parse_args(argv)
    if a.n < 1 or a.batch_size < 1 or a.scipy_processes < 1:
        p.error("--n, --batch-size and --scipy-processes must be >= 1")
    if not 0 <= a.scipy_n <= a.n:
        p.error(f"--scipy-n must lie in [0, --n = {a.n}], got {a.scipy_n}")
    return a


def _time_nash_jax(game, X, guesses, options, batch_size) -> dict[str, Any]:
    def call():
        t = time.perf_counter()
        eq = nash_jax.solve(game, X, guesses=guesses, options=options, batch_size=batch_size)
        eq = jax.block_until_ready(eq)
        return eq, time.perf_counter() - t

    _, t_first = call()  # compiles every program `solve` needs for these shapes, then runs
    eq, t_second = call()  # the same states again: run time only
    converged = np.asarray(eq.converged, dtype=bool)
    return {
        "batch_size": batch_size,
        "first_call_seconds": t_first,
        "second_call_seconds": t_second,
        "compile_seconds": t_first - t_second,
        "compile_method": "first call minus second call of nash_jax.solve on the same N "
        "states (the second reuses the compiled programs)",
        "states_per_second": X.shape[0] / t_second,
        "success_rate": float(converged.mean()),
        "converged": converged,
        "totals": np.asarray(eq.values).sum(axis=1),
        "guess": np.asarray(eq.guess),
        "guess_converged_rate": np.asarray(eq.guess_converged).mean(axis=0),
        "mean_iterations": np.asarray(eq.guess_iterations).mean(axis=0),
    }


def _solve_scipy_tiered(X, params, tiers, tol, processes, analytic_jacobian):
    """scipy on the same guess tiers as nash_jax: a tier runs only for the states that no
    earlier tier solved. Returns a `BatchResult`-like object over all tiers' guesses."""
    kw = dict(tol=tol, processes=processes, analytic_jacobian=analytic_jacobian)
    res = ref.solve_states(X, 0.0, params, guesses=tiers[0], **kw)
    values, converged, best = res.values.copy(), res.converged.copy(), res.best_guess.copy()
    seconds, offset = res.seconds.copy(), len(tiers[0])
    for tier in tiers[1:]:
        todo = np.flatnonzero(~converged)
        if todo.size:
            more = ref.solve_states(X[todo], 0.0, params, guesses=tier, **kw)
            values[todo], converged[todo] = more.values, more.converged
            best[todo] = np.where(more.converged, more.best_guess + offset, -1)
            seconds[todo] += more.seconds
        offset += len(tier)
    return dataclasses.make_dataclass(
        "Tiered", ["values", "converged", "best_guess", "seconds"]
    )(values, converged, best, seconds)


def _is_tiered(guesses) -> bool:
    return isinstance(guesses[0][0], (tuple, list))


def _time_scipy(X, params, guesses, tol, processes, analytic_jacobian=True) -> dict[str, Any]:
    t = time.perf_counter()
    if _is_tiered(guesses):
        res = _solve_scipy_tiered(X, params, guesses, tol, processes, analytic_jacobian)
        guesses = [g for tier in guesses for g in tier]
    else:
        res = ref.solve_states(X, 0.0, params, guesses=guesses, tol=tol, processes=processes,
                               analytic_jacobian=analytic_jacobian)  # fmt: skip
    wall = time.perf_counter() - t
    return {
        "processes": processes,
        "tol": tol,
        "analytic_jacobian": analytic_jacobian,
        "guesses": [list(g) for g in guesses],
        "wall_seconds": wall,
        "states_per_second": X.shape[0] / wall,
        "cpu_seconds_per_state": float(res.seconds.mean()),
        "success_rate": float(res.converged.mean()),
        "converged": res.converged,
        "totals": res.values.sum(axis=1),
        "guess": res.best_guess,
    }


def compare(a_totals, a_conv, b_totals, b_conv, rel: float = REL_TIE) -> dict[str, int]:
    """Per-state comparison of the lowest `V_1 + V_2` found by solvers `a` and `b`.

    **Arguments:**
    - `a_totals`, `b_totals`: `(N,)` sums of values (NaN where not converged).
    - `a_conv`, `b_conv`: `(N,)` converged flags.
    - `rel`: relative tie tolerance.

    **Returns:** counts `a_lower`, `b_lower`, `tie` (both converged), `only_a`, `only_b`,
    `neither`, and `a_within_or_below` (both converged and `a <= b (1 + rel)`) with
    `b_converged`.
    """
    a_conv, b_conv = np.asarray(a_conv, bool), np.asarray(b_conv, bool)
    a, b = np.asarray(a_totals, float), np.asarray(b_totals, float)
    both = a_conv & b_conv
    scale = np.maximum(np.maximum(np.abs(a), np.abs(b)), 1e-12)
    with np.errstate(invalid="ignore"):
        tie = both & (np.abs(a - b) <= rel * scale)
        a_lower = both & ~tie & (a < b)
        b_lower = both & ~tie & (b < a)
        within = both & (a <= b + rel * np.abs(b))
    return {
        "states": int(a.size),
        "a_lower": int(a_lower.sum()),
        "b_lower": int(b_lower.sum()),
        "tie": int(tie.sum()),
        "only_a_converged": int((a_conv & ~b_conv).sum()),
        "only_b_converged": int((b_conv & ~a_conv).sum()),
        "neither_converged": int((~a_conv & ~b_conv).sum()),
        "b_converged": int(b_conv.sum()),
        "a_within_or_below": int(within.sum()),
    }


def _plain(value: Any) -> Any:
    """JSON-safe: arrays to lists, NaN and inf to None."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return _plain(value.item())
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _fmt_cmp(c: dict[str, int], a: str, b: str) -> list[str]:
    return [
        f"  {a} lower: {c['a_lower']}   {b} lower: {c['b_lower']}   tie (<=0.1%): {c['tie']}",
        f"  only {a} converged: {c['only_a_converged']}   only {b} converged: "
        f"{c['only_b_converged']}   neither: {c['neither_converged']}",
        f"  {a} within 0.1% of or below {b}: {c['a_within_or_below']} of the "
        f"{c['b_converged']} states {b} solved",
    ]


def main(argv: list[str] | None = None) -> int:
    args = _args(argv)
    game = nash_jax.intersection()
    options = nash_jax.SolverOptions()
    guesses = GUESS_SETS[args.guesses]
    if guesses is None:
        guesses = tuple([tuple(map(float, g)) for g in np.asarray(t)] for t in game.guess_controls())
        nj_guesses = None
        n_guesses = sum(len(t) for t in guesses)
    else:
        nj_guesses = np.asarray(guesses, float)
        n_guesses = len(guesses)
    X = nash_jax.latin_hypercube(game, args.n, seed=args.seed)
    sub = X[: args.scipy_n]
    params = ref.params_of(game)
    machine = _results.machine()
    source = _results.source()  # before solving: the code that is about to be measured
    started = datetime.datetime.now(datetime.timezone.utc).isoformat()

    print(f"nash_jax: {args.n} states, {n_guesses} guesses ({args.guesses}), "
          f"{machine['jax_backend']} {machine['jax_devices']}", flush=True)  # fmt: skip
    nj = _time_nash_jax(game, X, nj_guesses, options, args.batch_size)
    print(f"  compile {nj['compile_seconds']:.1f} s, {nj['states_per_second']:.3f} states/s, "
          f"success {nj['success_rate']:.1%}", flush=True)  # fmt: skip

    sp = rich = None
    result: dict[str, Any] = {}
    if args.scipy_n:
        print(f"scipy solve_bvp: {args.scipy_n} states, {n_guesses} guesses, "
              f"{args.scipy_processes} processes", flush=True)  # fmt: skip
        sp = _time_scipy(sub, params, guesses, args.scipy_tol, args.scipy_processes)
        print(f"  {sp['states_per_second']:.3f} states/s, success {sp['success_rate']:.1%}",
              flush=True)  # fmt: skip
        nj_sub_conv, nj_sub_tot = nj["converged"][: args.scipy_n], nj["totals"][: args.scipy_n]
        result["compare_nash_jax_vs_scipy"] = compare(
            nj_sub_tot, nj_sub_conv, sp["totals"], sp["converged"]
        )
        if args.scipy_rich:
            print(f"scipy solve_bvp, quality reference: {args.scipy_n} states, "
                  f"{len(ref.RICH_GUESSES)} RICH_GUESSES", flush=True)  # fmt: skip
            rich = _time_scipy(sub, params, ref.RICH_GUESSES, args.scipy_tol,
                               args.scipy_processes)  # fmt: skip
            result["compare_nash_jax_vs_scipy_rich"] = compare(
                nj_sub_tot, nj_sub_conv, rich["totals"], rich["converged"]
            )
            result["compare_scipy_vs_scipy_rich"] = compare(
                sp["totals"], sp["converged"], rich["totals"], rich["converged"]
            )

    fd = None
    if args.scipy_fd_n:
        print(f"scipy solve_bvp, finite-difference Jacobians: {args.scipy_fd_n} states",
              flush=True)  # fmt: skip
        fd = _time_scipy(X[: args.scipy_fd_n], params, guesses, args.scipy_tol,
                         args.scipy_processes, analytic_jacobian=False)  # fmt: skip
        result["speed_ratio_nash_jax_over_scipy_fd"] = (
            nj["states_per_second"] / fd["states_per_second"]
        )
    ratio = nj["states_per_second"] / sp["states_per_second"] if sp else None
    lines = [
        "",
        f"{'solver':<34}{'states':>8}{'states/s':>12}{'success':>10}{'compile s':>11}",
        f"{'nash_jax (' + machine['jax_backend'] + ')':<34}{args.n:>8}"
        f"{nj['states_per_second']:>12.3f}{nj['success_rate']:>10.1%}"
        f"{nj['compile_seconds']:>11.1f}",
    ]
    for name, r, n in ((f"scipy solve_bvp ({args.scipy_processes} proc)", sp, args.scipy_n),
                       ("scipy solve_bvp rich12 (reference)", rich, args.scipy_n),
                       ("scipy solve_bvp, FD Jacobians", fd, args.scipy_fd_n)):  # fmt: skip
        if r is not None:
            lines.append(f"{name:<34}{n:>8}{r['states_per_second']:>12.3f}"
                         f"{r['success_rate']:>10.1%}{'-':>11}")  # fmt: skip
    if ratio is not None:
        lines.append(f"speed ratio nash_jax / scipy (states/s, same run): {ratio:.1f}x")
        if fd is not None:
            lines.append("speed ratio nash_jax / scipy with FD Jacobians (same run): "
                         f"{result['speed_ratio_nash_jax_over_scipy_fd']:.1f}x")  # fmt: skip
        lines.append(f"lowest V1+V2 on the {args.scipy_n} shared states, nash_jax vs scipy "
                     f"({args.guesses}):")  # fmt: skip
        lines += _fmt_cmp(result["compare_nash_jax_vs_scipy"], "nash_jax", "scipy")
    if rich is not None:
        lines.append("nash_jax vs scipy rich12 (quality reference):")
        lines += _fmt_cmp(result["compare_nash_jax_vs_scipy_rich"], "nash_jax", "rich12")
        lines.append(f"scipy ({args.guesses}) vs scipy rich12:")
        lines += _fmt_cmp(result["compare_scipy_vs_scipy_rich"], "scipy", "rich12")
    print("\n".join(lines))

    per_state = {"x0": sub, "nash_jax_converged": nj["converged"][: args.scipy_n],
                 "nash_jax_total": nj["totals"][: args.scipy_n],
                 "nash_jax_guess": nj["guess"][: args.scipy_n]}  # fmt: skip
    for key, r in (("scipy", sp), ("scipy_rich", rich)):
        if r is not None:
            per_state |= {f"{key}_converged": r["converged"], f"{key}_total": r["totals"],
                          f"{key}_guess": r["guess"]}  # fmt: skip

    def strip(r):
        return None if r is None else {k: v for k, v in r.items()
                                       if k not in ("converged", "totals", "guess")}  # fmt: skip

    report = {
        "benchmark": "bvp_throughput",
        "command": [sys.executable, *sys.argv] if argv is None else ["bvp_throughput.py", *argv],
        "started_utc": started,
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "machine": machine,
        "load_average_after": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "solver_options": {f.name: getattr(options, f.name)
                           for f in dataclasses.fields(options)},  # fmt: skip
        "source": source,
        "guesses": [list(g) for g in guesses],
        "tie_relative_tolerance": REL_TIE,
        "nash_jax": strip(nj),
        "scipy": strip(sp),
        "scipy_rich": strip(rich),
        "scipy_fd_jacobian": strip(fd),
        "speed_ratio_nash_jax_over_scipy": ratio,
        **result,
        "comparison_keys": "a = first solver named in the key, b = second",
        "subsample_per_state": per_state,
        "table": lines[1:],
    }
    _results.write_json(args.out, _plain(report), allow_nan=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
