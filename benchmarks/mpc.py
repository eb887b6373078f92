"""Receding-horizon Nash control, the solver in the loop (`nash_jax.mpc_closed_loop`):
runtime, every re-solve's convergence, collisions and realised costs against the
open-loop equilibria of the same states (docs/BENCHMARKS.md, "`benchmarks/mpc.py`").

    python benchmarks/mpc.py [--n 575] [--seed 5] [--dt 0.03] [--game intersection]
        [--out benchmarks/results/mpc.json]

On `--n` Latin-hypercube states of the game's default box (`--seed`), t0 = 0: one cold
`solve` (the open-loop equilibria), then `mpc_closed_loop` with period `--dt` (every
period a batched re-solve of all states, warm-started from the previous period's
equilibria). Reports the wall time of the whole loop and per period (the first period
is the cold search, and the first call compiles), re-solves converged and followed
(warm start converged) of all, Newton iterations per state and re-solve, collisions
(closed loop and open loop) and the realised cost `V_1 + ... + V_P` against the
open-loop one. Writes JSON.
"""

import argparse
import time
from pathlib import Path

import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it
from nash_jax.games import CATALOGUE

import _results  # noqa: E402  (benchmarks/_results.py)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=575)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--dt", type=float, default=0.03)
    p.add_argument("--game", choices=sorted(CATALOGUE), default="intersection")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/mpc.json"))
    args = p.parse_args()
    run = _results.provenance("mpc.py")
    game = CATALOGUE[args.game]()
    x0 = nash_jax.latin_hypercube(game, args.n, seed=args.seed)
    start = time.perf_counter()
    eq = nash_jax.solve(game, x0)
    open_loop_seconds = time.perf_counter() - start
    stamps = []

    def progress(done, total):
        stamps.append(time.perf_counter())
        if done % 10 == 0 or done == total:
            print(f"period {done}/{total}, {stamps[-1] - start:.1f} s", flush=True)

    start = time.perf_counter()
    r = nash_jax.mpc_closed_loop(game, x0, args.dt, progress=progress)
    seconds = time.perf_counter() - start
    per_period = np.diff([start, *stamps])
    conv, followed, its = (np.asarray(a) for a in (r.converged, r.followed, r.iterations))
    ol_total = np.asarray(eq.values).sum(axis=1)
    cl_total = np.asarray(r.values).sum(axis=1)
    ok = np.asarray(eq.converged)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = (cl_total - ol_total) / np.maximum(np.abs(ol_total), 1.0)
    out = {
        **run,
        "machine": _results.machine(),
        "game": args.game,
        "n": args.n,
        "seed": args.seed,
        "dt": args.dt,
        "periods": int(conv.shape[1]),
        "open_loop_solve_seconds": open_loop_seconds,
        "open_loop_converged": int(ok.sum()),
        "loop_seconds": seconds,
        "first_period_seconds": float(per_period[0]),
        "later_period_seconds_median": float(np.median(per_period[1:])) if per_period.size > 1 else None,
        "re_solves": int(conv.size),
        "re_solves_converged": int(conv.sum()),
        "re_solves_followed": int(followed.sum()),
        "states_with_an_unconverged_re_solve": int(np.sum(~conv.all(axis=1))),
        "newton_iterations_per_state_first_period": float(its[:, 0].mean()),
        "newton_iterations_per_state_later_periods": float(its[:, 1:].mean()) if its.shape[1] > 1 else None,
        "newton_iterations_per_state_later_max": int(its[:, 1:].max()) if its.shape[1] > 1 else None,
        "collision_percent_closed_loop": float(r.collision_percent),
    }
    if isinstance(game, nash_jax.AbstractCollisionGame):
        from nash_jax.data import collisions

        out["collision_percent_open_loop"] = float(100 * np.mean(collisions(game, np.asarray(eq.states))[ok]))
    out["realised_minus_open_loop_cost_relative"] = {
        "median": float(np.nanmedian(rel[ok])), "min": float(np.nanmin(rel[ok])), "max": float(np.nanmax(rel[ok])),
    }  # fmt: skip
    for k, v in out.items():
        if k not in ("machine", "source"):
            print(f"{k}: {v}")
    _results.write_json(args.out, out)


if __name__ == "__main__":
    main()
