"""What one Newton iteration of `nash_jax.solve` costs, piece by piece, on this machine.

    python benchmarks/newton_round.py [--lanes 512] [--full-lanes 128] [--slots 512]
        [--live 512 64 16] [--repeats 5] [--out benchmarks/results/newton_round.json]

1. Segment Jacobians of all 30 segments of `--lanes` lanes (active system, 8 components)
   and of `--full-lanes` lanes (full system, 12 components), both ways
   `MultipleShooting(jacobian=...)` offers: `"forward"` (`jax.jacfwd` through the RK4
   flow) and `"variational"` (RK4 on the variational equation), timed back to back, with
   the largest difference between the two Jacobians.
2. One Newton iteration's parts at `--lanes` lanes: the condensed correction (variational
   Jacobians, as the rounds use) and five residual sweeps at once, one per backtracking
   length: the most one iteration's backtracking can cost (since `313eb45` `solve` tries the
   lengths longest first, one sweep each, and stops at the first that passes: 2.65 sweeps
   per lane-iteration on average, docs/SOLVER.md), next to one sweep alone.
3. One compiled round (`round_iterations` Newton iterations) of `--slots` slots with each
   of `--live` live lanes (one program: only the first call compiles): the round's time
   follows its live lanes, not its slots.

Prints the figures and writes them as JSON. The states are Latin-hypercube samples of X0
with nodes spread around them (the cost does not depend on where Newton is).
"""

import argparse
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it
from nash_jax._solver._solve import SolverOptions, _initial_unknowns, _newton_round
from nash_jax._x64 import float64_game
from nash_jax._solver._shooting import ShootingUnknowns

import _results  # noqa: E402  (benchmarks/_results.py)
from _timing import timed  # noqa: E402  (benchmarks/_timing.py)


def _node_states(game, lanes: int, dim: int, segments: int, rng) -> jax.Array:
    x0 = nash_jax.latin_hypercube(game, lanes, seed=1)
    start = np.concatenate([x0, np.zeros((lanes, dim - x0.shape[1]))], axis=1)
    return jnp.asarray(start[:, None] + 10.0 * rng.normal(size=(lanes, segments, dim)))


def segment_jacobians(game, options, active, lanes, repeats, rng) -> dict:
    dim = 12 if active is None else len(active)
    zs = _node_states(game, lanes, dim, options.num_segments, rng)
    h = game.horizon / options.num_segments
    out, results = {"components": dim, "lanes": lanes}, {}
    for method in ("forward", "variational"):
        shooting = options.shooting(game, active, jacobian=method)
        fn = jax.jit(jax.vmap(jax.vmap(lambda z, s=shooting: s._flow_and_jacobian(z, h))))
        first, median, best = timed(lambda fn=fn: fn(zs), repeats)
        results[method] = np.asarray(fn(zs)[1])
        out[method] = {"first_call_s": first, "median_s": median, "min_s": best}
    scale = np.max(np.abs(results["forward"]))
    out["max_abs_difference_over_max_entry"] = float(
        np.max(np.abs(results["forward"] - results["variational"])) / scale
    )
    return out


def iteration_parts(game, options, active, lanes, repeats, rng) -> dict:
    shooting = options.shooting(game, active, jacobian="variational")
    dim = len(active)
    zs = _node_states(game, lanes, dim, options.num_segments, rng)
    x0 = zs[:, 0, : game.state_dim]
    y = ShootingUnknowns(zs[:, 0, game.state_dim :], zs[:, 1:])
    t0 = jnp.zeros(lanes)
    lengths = jnp.asarray(options.backtracking)
    correction = jax.jit(jax.vmap(lambda y, x, t: shooting.newton_correction(y, (x, t))))

    def trials(y, x, t):
        def one(length):
            return shooting.residual(jax.tree.map(lambda a: length * a, y), (x, t))

        return jax.vmap(one)(lengths)

    trial_fn = jax.jit(jax.vmap(trials))
    residual = jax.jit(jax.vmap(lambda y, x, t: shooting.residual(y, (x, t))))
    out = {"lanes": lanes}
    for name, fn in (("correction", correction), ("backtracking_trials", trial_fn), ("one_residual", residual)):
        first, median, best = timed(lambda fn=fn: fn(y, x0, t0), repeats)
        out[name] = {"first_call_s": first, "median_s": median, "min_s": best}
    return out


def rounds(game, options, active, slots, lives, repeats) -> list[dict]:
    game = float64_game(game)  # as `solve` hands the game to its programs
    x0 = jnp.asarray(nash_jax.latin_hypercube(game, slots, seed=5))
    t0 = jnp.zeros(slots)
    u = jnp.tile(jnp.asarray([[5.0, -5.0]]), (slots, 1))
    y = _initial_unknowns(game, options, active, None, x0, t0, u)
    budget = jnp.full(slots, options.max_iterations)
    rows = []
    for n in lives:
        live = jnp.asarray([n], jnp.int32)
        first, median, best = timed(
            lambda: _newton_round(game, options, active, None, x0, t0, y, budget, live), repeats
        )
        rows.append({
            "slots": slots, "live_lanes": n, "first_call_s": first, "median_s": median,
            "min_s": best, "ms_per_live_lane": 1e3 * best / n,
        })  # fmt: skip
    return rows


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--lanes", type=int, default=512)
    p.add_argument("--full-lanes", type=int, default=128)
    p.add_argument("--slots", type=int, default=512)
    p.add_argument("--live", type=int, nargs="+", default=[512, 64, 16])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/newton_round.json"))
    args = p.parse_args()
    jax.config.update("jax_enable_x64", True)
    game = nash_jax.intersection()
    options = SolverOptions()
    active = nash_jax.active_components(game)
    rng = np.random.default_rng(0)
    report = {
        "command": "python benchmarks/newton_round.py --lanes {} --full-lanes {} --slots {} --live {} --repeats {}".format(
            args.lanes, args.full_lanes, args.slots, " ".join(map(str, args.live)), args.repeats
        ),
        "machine": _results.machine(),
        "code": _results.source(),
        "segment_jacobians": [
            segment_jacobians(game, options, active, args.lanes, args.repeats, rng),
            segment_jacobians(game, options, None, args.full_lanes, args.repeats, rng),
        ],
        "iteration_parts": iteration_parts(game, options, active, args.lanes, args.repeats, rng),
        "rounds": rounds(game, options, active, args.slots, args.live, args.repeats),
    }
    report["load_average_after"] = list(os.getloadavg())
    for row in report["segment_jacobians"]:
        print(
            f"segment Jacobians, {row['components']} components x {row['lanes']} lanes x "
            f"{options.num_segments} segments: forward {row['forward']['min_s']:.3f} s, "
            f"variational {row['variational']['min_s']:.3f} s (best of {args.repeats}); "
            f"largest difference {row['max_abs_difference_over_max_entry']:.1e} of the largest entry"
        )
    parts = report["iteration_parts"]
    print(
        f"one Newton iteration, {parts['lanes']} lanes: correction {parts['correction']['min_s']:.3f} s, "
        f"{len(options.backtracking)} backtracking trials at once {parts['backtracking_trials']['min_s']:.3f} s "
        f"(one residual {parts['one_residual']['min_s']:.3f} s)"
    )
    for row in report["rounds"]:
        print(
            f"round of {options.round_iterations} iterations, {row['slots']} slots, {row['live_lanes']:4d} live: "
            f"{row['min_s']:.3f} s ({row['ms_per_live_lane']:.2f} ms per live lane; first call "
            f"{row['first_call_s']:.1f} s)"
        )
    _results.write_json(args.out, report)


if __name__ == "__main__":
    main()
