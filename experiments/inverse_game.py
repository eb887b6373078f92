"""Inverse game demo (issue 6, item 2): recover per-player theta from noisy trajectories.

    python experiments/inverse_game.py [--noise 0 0.05 0.1 0.2 0.5] [--seeds 2]
        [--steps 60] [--out results.json]

1. Interactions. A pool of `--pool` Latin-hypercube states of X0 (`--pool-seed`), solved
   with the true game (theta = (1, 5): player 1 aggressive, player 2 cautious) and with the
   starting guess (theta = (3, 3)). Kept: close calls where theta acts but the equilibrium
   type does not switch between the two, i.e. the same player leaves the collision zone
   first, and the largest position difference between the two solutions is in
   [0.3, 10] m; up to `--per-class` interactions where player 1 yields and as many where
   player 2 yields.
2. Data. The true equilibria at every 10th grid point (every 0.1 s, 31 times), plus
   Gaussian noise of standard deviation sigma on every state entry (m and m/s), per noise
   level and seed.
3. Fit (`nash_jax.fit_game`, free = theta, log coordinates, Adam with a cosine-decayed
   learning rate 0.1 -> 0.001, b1 = 0.5, re-solving every 20 steps), in two stages:
   (a) theta alone, the initial states fixed at the first (noisy) observation;
   (b) theta and the initial states together (`x0_scale=0.3`) from (a)'s result.
   Fitting both from the start is much slower: the initial states and theta trade off
   along a long, narrow valley that first-order steps crawl along.
4. Reported per noise level: theta's relative error after (a) and after (b), per seed and
   its mean, the final loss (the noise floor is 4 sigma^2) and the worst interaction's,
   the initial-state error, wall time. An interaction far above the floor has been
   followed onto another equilibrium than the observed one.
"""

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import nash_jax  # first: it sets XLA flags before JAX starts its backend

import optax  # noqa: E402

TRUE_THETA = np.array([1.0, 5.0])
START_THETA = np.array([3.0, 3.0])


def _args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.05, 0.1, 0.2, 0.5])
    p.add_argument("--seeds", type=int, default=3, help="noise draws per level > 0 (3)")
    p.add_argument("--steps", type=int, default=60, help="Adam steps per stage (60)")
    p.add_argument("--pool", type=int, default=32)
    p.add_argument("--pool-seed", type=int, default=7)
    p.add_argument("--per-class", type=int, default=4)
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    return p.parse_args(argv)


def _first_to_leave(game, states):
    """Index of the player whose position first passes the far edge of the zone."""
    _, hi = (float(a) for a in game.collision_zone())
    d = np.asarray(states)[:, :, 0::2]
    leave = np.where((d > hi).any(axis=1), np.argmax(d > hi, axis=1), d.shape[1])
    return np.argmin(leave, axis=1)


def interactions(args):
    true, start = nash_jax.intersection(theta=TRUE_THETA), nash_jax.intersection(theta=START_THETA)
    pool = nash_jax.latin_hypercube(true, args.pool, seed=args.pool_seed)
    eq_true, eq_start = nash_jax.solve(true, pool), nash_jax.solve(start, pool)
    ok = np.asarray(eq_true.converged & eq_start.converged)
    first_true = _first_to_leave(true, eq_true.states)
    same = first_true == _first_to_leave(true, eq_start.states)
    moved = np.abs(np.asarray(eq_true.states - eq_start.states)[:, :, 0::2]).max(axis=(1, 2))
    keep = ok & same & (moved >= 0.3) & (moved <= 10.0)
    chosen = []
    for leader in (1, 0):  # player 1 yields (player 2 leaves first), then player 2 yields
        chosen += list(np.flatnonzero(keep & (first_true == leader))[: args.per_class])
    chosen = np.array(sorted(chosen))
    return pool[chosen], eq_true, chosen, moved[chosen], first_true[chosen]


def _optimizer(steps):
    return optax.adam(optax.cosine_decay_schedule(0.1, steps, 0.01), b1=0.5)


def run(x0, times, observations, steps):
    start = nash_jax.intersection(theta=START_THETA)
    t = time.perf_counter()
    a = nash_jax.fit_game(start, times, observations, ("theta",), fit_initial_states=False,
                 optimizer=_optimizer(steps), steps=steps, resolve_every=20)  # fmt: skip
    b = nash_jax.fit_game(a.game, times, observations, ("theta",), x0_scale=0.3,
                 optimizer=_optimizer(steps), steps=steps, resolve_every=20)  # fmt: skip
    seconds = time.perf_counter() - t
    rel = lambda th: (np.asarray(th) - TRUE_THETA) / TRUE_THETA  # noqa: E731
    pred = np.stack([
        np.stack([np.interp(times, b.equilibria.ts[i], b.equilibria.states[i, :, k])
                  for k in range(observations.shape[2])], -1)
        for i in range(observations.shape[0])
    ])  # fmt: skip
    per_interaction = np.sum((pred - observations) ** 2, axis=-1).mean(axis=1)
    return {
        "theta_a": np.asarray(a.game.theta).tolist(),
        "theta_b": np.asarray(b.game.theta).tolist(),
        "rel_error_a": rel(a.game.theta).tolist(),
        "rel_error_b": rel(b.game.theta).tolist(),
        "loss_a": float(a.loss[-1]),
        "loss_b": float(b.loss[-1]),
        "x0_rms_error_observed": float(np.sqrt(np.mean((observations[:, 0] - x0) ** 2))),
        "x0_rms_error_fitted": float(np.sqrt(np.mean((np.asarray(b.x0) - x0) ** 2))),
        "resolves": int(np.sum(np.asarray(a.resolved)) + np.sum(np.asarray(b.resolved))),
        "min_valid": int(min(np.min(np.asarray(a.valid)), np.min(np.asarray(b.valid)))),
        "per_interaction_loss": per_interaction.tolist(),
        "seconds": seconds,
    }


def main(argv=None):
    args = _args(argv)
    t_start = time.perf_counter()
    x0, eq_true, chosen, moved, first = interactions(args)
    print(f"{len(chosen)} interactions from the pool: {chosen.tolist()} "
          f"(first to leave: player {(first + 1).tolist()}, theta moves them by "
          f"{np.round(moved, 2).tolist()} m)")  # fmt: skip
    times = np.asarray(eq_true.ts[0, ::10])
    clean = np.asarray(eq_true.states[chosen][:, ::10])
    results = []
    for sigma in args.noise:
        for seed in range(1 if sigma == 0 else args.seeds):
            rng = np.random.default_rng(1000 * seed + int(round(1e4 * sigma)))
            obs = clean + sigma * rng.standard_normal(clean.shape)
            r = {"noise": sigma, "seed": seed, **run(x0, times, obs, args.steps)}
            results.append(r)
            print(f"sigma {sigma:5.2f} seed {seed}: theta (a) {np.round(r['theta_a'], 3)} "
                  f"(b) {np.round(r['theta_b'], 3)}  loss {r['loss_b']:.4f} "
                  f"(floor {4 * sigma**2:.4f})  x0 rms {r['x0_rms_error_observed']:.3f} -> "
                  f"{r['x0_rms_error_fitted']:.3f}  worst interaction "
                  f"{max(r['per_interaction_loss']):.3f}  {r['seconds']:.0f} s",
                  flush=True)  # fmt: skip
    summary = []
    print("\nnoise  |err theta_1| (a)  (b)   |err theta_2| (a)  (b)   [mean over seeds]")
    for sigma in args.noise:
        rs = [r for r in results if r["noise"] == sigma]
        ea = np.mean([np.abs(r["rel_error_a"]) for r in rs], axis=0)
        eb = np.mean([np.abs(r["rel_error_b"]) for r in rs], axis=0)
        summary.append({"noise": sigma, "runs": len(rs), "mean_abs_rel_error_a": ea.tolist(),
                        "mean_abs_rel_error_b": eb.tolist()})  # fmt: skip
        print(f"{sigma:5.2f}  {100 * ea[0]:8.2f}% {100 * eb[0]:6.2f}%   "
              f"{100 * ea[1]:8.2f}% {100 * eb[1]:6.2f}%")  # fmt: skip
    total = time.perf_counter() - t_start
    print(f"total {total:.0f} s")
    if args.out is not None:
        out = {
            "command": " ".join(["python", *sys.argv]),
            "interactions": {"pool_index": chosen.tolist(), "x0": x0.tolist(),
                             "first_to_leave": (first + 1).tolist()},  # fmt: skip
            "true_theta": TRUE_THETA.tolist(), "start_theta": START_THETA.tolist(),
            "runs": results, "summary": summary, "total_seconds": total,
            "load_average_1_5_15": list(os.getloadavg()),
        }  # fmt: skip
        args.out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{args.out.name}.", dir=args.out.parent)
        with os.fdopen(fd, "w") as f:
            json.dump(out, f, indent=1)
        os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
