"""`nash_jax.solve` with its defaults on every game of the catalogue, against scipy's
`solve_bvp` from many guesses (the game's own and random constant controls) as the
best-known reference, and for the linear-quadratic game against its closed form.

    python benchmarks/catalogue.py [--n 256] [--large lane_change,two_drones]
        [--n-large 512] [--scipy-n 16] [--extra-guesses 8] [--scipy-processes 2]
        [--games NAME,...] [--seed 0] [--scipy-reference OLD.json ...]
        [--out benchmarks/results/catalogue.json]

Per game (`nash_jax.games.CATALOGUE`, default variant, `--n` Latin-hypercube states of its
default box (`--n-large` for the games named by `--large`), `SolverOptions()`, the game's default guesses):
- `solve`: converged %, confident %, mean distinct equilibria, colliding % (collision games),
  the largest `discretisation_error`, the wall time of a first call on all `--n` states
  (compilation included) and of a second, identical one (states/s: compiled programs);
- scipy (`nash_jax._reference._generic.solve_bvp_games`, tol 1e-6) on the first
  `--scipy-n` states, from every row of the game's guess tiers and `--extra-guesses`
  Latin-hypercube constant controls of the control box: converged %, and the share of those
  states on which `solve`'s `V_1 + ... + V_P` is as good as scipy's lowest (within 0.1 % or
  lower), the worst excess; scipy's states/s from the game's guesses alone (the same
  guesses as `solve`, all rows of all tiers, every state; its wall time per state summed
  over those guesses) and the ratio of `solve`'s states/s to it;
- `linear_quadratic`: the largest relative error of the values against
  `lq_open_loop_nash` (the exact equilibrium; the control bounds are inactive on its box).

`--scipy-reference OLD.json ...`: earlier runs of this script (same `--n`, `--seed` and
scipy options) whose per-state scipy sums are compared with instead of running scipy
again, for the games they hold (scipy does not depend on `solve`; its runs take hours on
the nonlinear games); their scipy figures are copied, the file named in the record.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it
from nash_jax import games
from nash_jax._game import AbstractCollisionGame
from nash_jax._reference._generic import solve_bvp_games
from nash_jax.data import collisions

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _results  # noqa: E402  (benchmarks/_results.py)

AS_GOOD = 1e-3
"""Relative tolerance of "as good": ours `<= reference (1 + AS_GOOD)`."""


def _solve_stats(game, x0):
    start = time.perf_counter()
    nash_jax.solve(game, x0)
    first = time.perf_counter() - start
    start = time.perf_counter()
    eq = nash_jax.solve(game, x0)
    wall = time.perf_counter() - start
    ok = np.asarray(eq.converged, bool)
    out = {
        "n": int(len(x0)),
        "converged_percent": 100.0 * ok.mean(),
        "confident_percent": 100.0 * np.asarray(eq.confident, bool).mean(),
        "distinct_mean": float(np.asarray(eq.distinct)[ok].mean()) if ok.any() else None,
        "discretisation_error_max": float(np.nanmax(np.asarray(eq.discretisation_error))) if ok.any() else None,
        "first_call_s": first,
        "wall_s": wall,
        "states_per_s": len(x0) / wall,
    }
    if isinstance(game, AbstractCollisionGame):
        out["colliding_percent"] = 100.0 * float(np.mean(collisions(game, np.asarray(eq.states))[ok])) if ok.any() else None
    return eq, out


def _scipy_stats(game, eq, x0, extra, processes, seed):
    own = np.concatenate([np.asarray(t, float) for t in game.guess_controls()])
    lo, hi = (np.asarray(a, float) for a in (game.control_lower, game.control_upper))
    rows = own
    if extra:
        rows = np.vstack([own, nash_jax.latin_hypercube((lo, hi), extra, seed=seed)])
    start = time.perf_counter()
    ref = solve_bvp_games(game, x0, 0.0, rows, processes=processes)
    wall = time.perf_counter() - start
    theirs = np.where(ref.converged, ref.values.sum(axis=1), np.nan)
    same_guess_seconds = ref.guess_seconds[:, : len(own)].sum(axis=1)
    return {
        "n": int(len(x0)),
        "guesses": int(len(rows)),
        "guesses_of_the_game": int(len(own)),
        "processes": processes,
        "wall_s": wall,
        "converged_percent": 100.0 * ref.converged.mean(),
        "scipy_same_guesses_states_per_s": float(len(x0) / same_guess_seconds.sum()),
        **_against_scipy(eq, theirs),
    }


def _against_scipy(eq, theirs: np.ndarray) -> dict:
    """`solve`'s sums against scipy's per state (`theirs`, NaN where scipy did not
    converge), and both per state (`None`: not converged) for later comparisons."""
    ours = np.asarray(eq.values).sum(axis=1)[: len(theirs)]
    both = np.isfinite(theirs) & np.isfinite(ours)
    excess = (ours - theirs) / np.maximum(np.abs(theirs), 1e-12)
    good = both & (ours <= theirs + AS_GOOD * np.abs(theirs))
    return {
        "as_good_percent_of_scipy_converged": 100.0 * good.sum() / max(int(both.sum()), 1),
        "worst_excess_percent": 100.0 * float(np.max(excess[both])) if both.any() else None,
        "lower_than_scipy": int(np.sum(both & (ours < theirs - AS_GOOD * np.abs(theirs)))),
        "misses": [int(k) for k in np.flatnonzero(both & ~good)],
        "scipy_totals": [float(t) if np.isfinite(t) else None for t in theirs],
        "solve_totals": [float(t) if np.isfinite(t) else None for t in ours],
    }


def _stored_scipy(eq, stored: dict, path: Path) -> dict:
    """The scipy figures of an earlier run (`stored`: its game's `scipy` record, with
    per-state sums), `solve`'s sums compared with them afresh."""
    keep = ("n", "guesses", "guesses_of_the_game", "processes", "wall_s", "converged_percent",
            "scipy_same_guesses_states_per_s")  # fmt: skip
    theirs = np.array([np.nan if t is None else t for t in stored["scipy_totals"]], dtype=float)
    return {**{k: stored[k] for k in keep}, **_against_scipy(eq, theirs), "scipy_reference": str(path)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--large", default="lane_change,two_drones")
    ap.add_argument("--n-large", type=int, default=512)
    ap.add_argument("--scipy-n", type=int, default=16)
    ap.add_argument("--extra-guesses", type=int, default=8)
    ap.add_argument("--scipy-processes", type=int, default=1)
    ap.add_argument("--games", default=",".join(games.CATALOGUE))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scipy-reference", type=Path, nargs="+", default=(),
                    help="earlier runs' JSON (same --n, --seed and scipy options) whose per-state "
                         "scipy sums to compare with instead of running scipy again")  # fmt: skip
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/catalogue.json"))
    args = ap.parse_args()
    stored = {}  # game -> (its scipy record with per-state sums, the file)
    for path in args.scipy_reference:
        for name, row in json.loads(path.read_text())["games"].items():
            if "scipy_totals" in row.get("scipy", {}):
                stored[name] = (row["scipy"], path)
    record = {**_results.provenance("catalogue.py"), "machine": _results.machine(), "games": {}}
    for name in args.games.split(","):
        game = games.catalogue_game(name)
        n = args.n_large if name in args.large.split(",") else args.n
        x0 = np.asarray(nash_jax.latin_hypercube(game, n, seed=args.seed))
        eq, stats = _solve_stats(game, x0)
        row = {"solve": stats}
        if name == "linear_quadratic":
            exact = np.stack([games.lq_open_loop_nash(game, x).values for x in x0])
            rel = np.abs(np.asarray(eq.values) - exact) / np.maximum(np.abs(exact), 1e-12)
            row["closed_form_max_relative_error"] = float(np.max(rel))
        sc = None
        if name in stored:
            if stored[name][0]["n"] != min(args.scipy_n, n):
                ap.error(f"--scipy-reference {stored[name][1]}: {name} has scipy on "
                         f"{stored[name][0]['n']} states, --scipy-n gives {min(args.scipy_n, n)}")  # fmt: skip
            sc = _stored_scipy(eq, *stored[name])
        elif args.scipy_n:
            sc = _scipy_stats(game, eq, x0[: args.scipy_n], args.extra_guesses, args.scipy_processes, args.seed)
        if sc is not None:
            sc["solve_over_scipy_states_per_s"] = stats["states_per_s"] / sc["scipy_same_guesses_states_per_s"]
            row["scipy"] = sc
        record["games"][name] = row
        s = row["solve"]
        line = (f"{name:<18} solve: {s['converged_percent']:.1f}% converged, {s['confident_percent']:.1f}% confident, "
                f"{s['states_per_s']:.2f} states/s")  # fmt: skip
        if "colliding_percent" in s and s["colliding_percent"] is not None:
            line += f", {s['colliding_percent']:.1f}% colliding"
        if "closed_form_max_relative_error" in row:
            line += f"; closed form max rel. error {row['closed_form_max_relative_error']:.1e}"
        if "scipy" in row:
            c = row["scipy"]
            line += (f"; scipy ({c['guesses']} guesses, {c['n']} states): {c['converged_percent']:.0f}% converged, "
                     f"as good {c['as_good_percent_of_scipy_converged']:.1f}%, worst excess "
                     f"{c['worst_excess_percent'] if c['worst_excess_percent'] is None else round(c['worst_excess_percent'], 3)}%, "
                     f"lower {c['lower_than_scipy']}; solve/scipy states/s {c['solve_over_scipy_states_per_s']:.0f}x")  # fmt: skip
        print(line, flush=True)
        _results.write_json(args.out, record)


if __name__ == "__main__":
    main()
