"""How well `Equilibria.discretisation_error` estimates the error the fixed RK4 grid puts
into the values, per variant of the catalogue (docs/SOLVER.md, "Choosing the
discretisation").

    python benchmarks/discretisation.py [--n 32] [--seed 7] [--steps 10 20 40]
        [--only NAME ...] [--out benchmarks/results/discretisation.json]

Per variant (`benchmarks/_variants.py`, the own-speed one left out: it solves state by
state), `--n` Latin-hypercube states of its box solved with `solve`'s defaults at each
`--steps` RK4 steps per segment, the grid refinement off (the search grid at 6, or half of it above 12); the finest
is the reference. Per grid: the median and largest `discretisation_error`, the median and
largest actual relative change of `V_1 + V_2` against the reference on the states where
both find the same equilibrium (the sums within 2 % of each other), how many states the
estimate flags (above `nash_jax._solver._solve.DISCRETISATION_RTOL`), and on how many states the
lowest sum found is a different equilibrium than on the reference grid (a change above 2 %).
"""

import argparse
from pathlib import Path
from typing import Any

import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it
from nash_jax._solver._solve import DISCRETISATION_RTOL

import _results  # noqa: E402  (benchmarks/_results.py)
import _variants  # noqa: E402

SAME = 0.02
"""Two grids found the same equilibrium of a state when their sums differ by less than this
(relative): far above any grid's error here, far below the gaps between equilibria."""


def _options(steps: int) -> nash_jax.SolverOptions:
    """`steps` per segment, fixed: the grid refinement (`discretisation_rtol`) is off, so
    each grid's own error is measured."""
    search = 6 if steps <= 12 else steps // 2
    return nash_jax.SolverOptions(
        steps_per_segment=steps, search_steps_per_segment=search, discretisation_rtol=None
    )


def run_variant(variant, args) -> dict[str, Any]:
    game = variant.game()
    x0 = nash_jax.latin_hypercube(variant.box, args.n, seed=args.seed)
    solved = {s: nash_jax.solve(game, x0, options=_options(s)) for s in args.steps}
    ref = np.asarray(solved[max(args.steps)].values).sum(axis=1)
    rows = {}
    for s, eq in solved.items():
        total = np.asarray(eq.values).sum(axis=1)
        estimate = np.asarray(eq.discretisation_error)
        change = np.abs(total - ref) / np.maximum(np.abs(ref), 1.0)
        same = change < SAME
        rows[str(s)] = {
            "converged": int(np.sum(np.asarray(eq.converged))),
            "estimate_median": float(np.nanmedian(estimate)),
            "estimate_max": float(np.nanmax(estimate)),
            "flagged": int(np.sum(estimate > DISCRETISATION_RTOL)),
            "change_median": float(np.median(change[same])) if same.any() else None,
            "change_max": float(np.max(change[same])) if same.any() else None,
            "other_equilibrium": int(np.sum(~same)),
        }
    return {"variant": variant.name, "params": variant.params, "steps": rows}


def _table(rows, steps) -> str:
    lines = [f"{'variant':<40}{'steps':>6}{'estimate med/max':>20}{'change med/max':>20}"
             f"{'flagged':>9}{'other eq.':>10}"]  # fmt: skip
    for r in rows:
        for s in steps:
            q = r["steps"][str(s)]
            fmt = lambda v: "-" if v is None else f"{v:.1e}"  # noqa: E731
            lines.append(
                f"{r['variant']:<40}{s:>6}"
                f"{fmt(q['estimate_median']) + ' / ' + fmt(q['estimate_max']):>20}"
                f"{fmt(q['change_median']) + ' / ' + fmt(q['change_max']):>20}"
                f"{q['flagged']:>9}{q['other_equilibrium']:>10}"
            )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=32)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--steps", type=int, nargs="+", default=[10, 20, 40])
    p.add_argument("--only", nargs="*", default=None, help="variant names to run")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/discretisation.json"))
    args = p.parse_args()
    args.steps = sorted(set(args.steps))
    variants = _variants.selected(args.only, p, own_speed=False)
    run = _results.provenance("discretisation.py")
    rows = []
    for v in variants:
        rows.append(run_variant(v, args))
        print("\n".join(_table(rows[-1:], args.steps).splitlines()[1:]), flush=True)
    table = _table(rows, args.steps)
    print("\n" + table)
    _results.write_json(args.out, {
        **run,
        "machine": _results.machine(),
        "rtol": DISCRETISATION_RTOL,
        "table": table,
        "variants": rows,
    })  # fmt: skip


if __name__ == "__main__":
    main()
