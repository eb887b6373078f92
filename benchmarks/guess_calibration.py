"""Which of the seven guesses find each state's lowest-cost equilibrium (docs/SOLVER.md).

    python benchmarks/guess_calibration.py [--n 128] [--seed 3]

Solves `--n` Latin-hypercube states of X0 with all seven of the intersection game's guesses
as ONE tier (every guess runs on every state), then prints per guess how often it converged
and how often it found the lowest `V_1 + V_2` of all seven (within 0.1 %), the best subset of
each size, and the Newton work (lane-iterations per state) of the game's first tier (its
first guesses) against all seven.
Writes `benchmarks/results/guess_calibration.json`.
"""

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it

import _results  # noqa: E402  (benchmarks/_results.py)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=128)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/guess_calibration.json"))
    args = p.parse_args()
    game = nash_jax.intersection()
    tiers = game.guess_controls()
    seven = np.concatenate([np.asarray(t) for t in tiers])
    first = len(tiers[0])  # the first tier: the first rows of `seven`
    x0 = nash_jax.latin_hypercube(game, args.n, seed=args.seed)
    eq = nash_jax.solve(game, x0, guesses=seven)
    totals = np.asarray(eq.guess_values).sum(-1)
    its = np.asarray(eq.guess_iterations)
    best = np.nanmin(totals, axis=1)
    hit = np.abs(totals - best[:, None]) <= 1e-3 * np.abs(best[:, None])
    report = {
        "command": f"python benchmarks/guess_calibration.py --n {args.n} --seed {args.seed}",
        "machine": _results.machine(),
        "guesses": seven.tolist(),
        "states_converged": int(np.asarray(eq.converged).sum()),
        "per_guess_converged_rate": np.asarray(eq.guess_converged).mean(0).tolist(),
        "per_guess_best_hits": hit.sum(0).tolist(),
        "best_subset_per_size": {},
        "lane_iterations_per_state_all_seven": float(its.sum() / args.n),
        "first_tier": seven[:first].tolist(),
        "lane_iterations_per_state_first_tier": float(its[:, :first].sum() / args.n),
        "states_best_found_by_first_tier": int(hit[:, :first].any(1).sum()),
    }
    for k in range(1, len(seven) + 1):
        subset = max(itertools.combinations(range(len(seven)), k),
                     key=lambda c: hit[:, c].any(1).sum())  # fmt: skip
        report["best_subset_per_size"][k] = [list(subset), int(hit[:, subset].any(1).sum())]
    print(json.dumps(report, indent=1))
    _results.write_json(args.out, report)


if __name__ == "__main__":
    main()
