"""Cost and accuracy of implicit gradients through equilibria (issue 6, items 1 and 4).

    python benchmarks/gradient_cost.py --n 64 --fd-n 128 --three-n 8 \
        [--out benchmarks/results/gradient_cost.json]

What it measures, all in one run on one machine:

1. Cost. `--n` Latin-hypercube states of X0 (`--seed`), t0 = 0, the default game.
   - `solve`: `nash_jax.solve` on all of them (multi-start tiers, continuous batching);
     timed on a second call (compiled).
   - `forward`: `differentiable_equilibria` from solve's answer (the Newton polish of the
     full system, the condensed Jacobian, the dense trajectory and values).
   - `grad`: `jax.grad` of `sum(values)` over the batch in every float field of the game
     and every initial state (reverse mode through the implicit rule), compiled.
   - `jacfwd`: `value_gradients` (forward mode: every value's derivative in x0, t0 and
     every game field, 19 tangents, plus d lambda(t0)/dx0).
   Each compiled program is called once to compile, then `--repeats` times; the median
   is reported, with ratios to `solve` from this same run.
2. Accuracy. `--fd-n` Latin-hypercube states (`--fd-seed`), each played from a t0 drawn
   from {0.1, 0.2, ..., 1.5} s, game theta = (1, 5). For x0 (4 entries), t0 and 14 game
   parameters: the implicit derivative of both players' values (`value_gradients`) against
   a central difference of the polished values (steps as tests/test_gradients.py), relative
   error `max_i |g_i - fd_i| / max(max_i |fd_i|, 1e-5 max(1, max_i |V_i|))`. Reported: the
   fraction of converged states (`gradient_ok`) within 1e-4, per input and over all inputs,
   and the worst errors.
3. Envelope gap on the same states: `|dV_i/dx0 + lambda_i(t0)|_inf / |lambda_i(t0)|_inf`
   per player, split by whether the player leaves the collision zone first, after another
   player, or nobody leaves it within the horizon.
4. With `--three-n`, the accuracy check on that many three-player states (x0, t0, theta).

Writes every number, machine information and the command line to a JSON file
(atomically) and prints a summary.
"""

import argparse
import datetime
import sys
from pathlib import Path
from typing import Any

import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it
from nash_jax import differentiable_equilibria, value_gradients
from nash_jax._autodiff._differentiable import _GridSolution

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import _results  # noqa: E402  (benchmarks/_results.py)
from _timing import timed  # noqa: E402  (benchmarks/_timing.py)

RTOL = 1e-4
FLOOR = 1e-5
X0_STEP, T0_STEP = 1e-5, 1e-5
PARAMETERS = [  # (field, entry, central-difference step), as tests/test_gradients.py
    ("b", None, 0.1),
    ("gamma", None, 5e-5),
    ("theta", 0, 1e-5),
    ("theta", 1, 5e-5),
    ("alpha", None, 1e-8),
    ("vbar", 0, 2e-4),
    ("vbar", 1, 2e-4),
    ("R", None, 7e-4),
    ("L", None, 3e-5),
    ("W", None, 1.5e-5),
    ("control_lower", 0, 5e-5),
    ("control_lower", 1, 5e-5),
    ("control_upper", 0, 1e-4),
    ("horizon", None, 3e-5),
]


def _args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=64, help="states of the cost measurement (64)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=3, help="timed calls per program (3)")
    p.add_argument("--fd-n", type=int, default=128, help="states of the accuracy check (128)")
    p.add_argument("--fd-seed", type=int, default=1)
    p.add_argument("--three-n", type=int, default=0, help="three-player states checked (0)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/gradient_cost.json"))
    a = p.parse_args(argv)
    if a.n < 1 or a.repeats < 1 or a.fd_n < 0 or a.three_n < 0:
        p.error("--n and --repeats must be >= 1, --fd-n and --three-n >= 0")
    return a


def _median_time(fn, repeats):
    first, median, _ = timed(fn, repeats)
    return median, first


@eqx.filter_jit
def _grad_of_values(game, x0, t0, warm):
    diff, static = eqx.partition(game, eqx.is_inexact_array)

    def total(d, x):
        eq = jax.vmap(
            lambda xi, ti, wi: nash_jax.differentiable_equilibrium(
                eqx.combine(d, static), xi, ti, wi
            )
        )(x, t0, warm)
        return jnp.sum(eq.values)

    return jax.grad(total, argnums=(0, 1))(diff, x0)


def cost(args) -> dict[str, Any]:
    game = nash_jax.intersection()
    X = nash_jax.latin_hypercube(game, args.n, seed=args.seed)
    solved = []
    t_solve, solve_first = _median_time(
        lambda: solved.append(nash_jax.solve(game, X)) or solved[-1].values, args.repeats
    )
    eq = solved[0]
    t0 = jnp.zeros(args.n)
    warm = _GridSolution(eq.ts, eq.states, eq.costates)
    x0 = jnp.asarray(X)
    t_fwd, fwd_first = _median_time(
        lambda: differentiable_equilibria(game, x0, t0, eq).values, args.repeats
    )
    t_grad, grad_first = _median_time(lambda: _grad_of_values(game, x0, t0, warm), args.repeats)
    t_jac, jac_first = _median_time(lambda: value_gradients(game, x0, t0, eq).x0, args.repeats)
    ok = np.asarray(differentiable_equilibria(game, x0, t0, eq).gradient_ok)
    out = {
        "n": args.n,
        "seed": args.seed,
        "solve_converged": int(np.sum(np.asarray(eq.converged))),
        "gradient_ok": int(ok.sum()),
        "seconds": {"solve": t_solve, "forward": t_fwd, "grad": t_grad, "jacfwd": t_jac},
        "first_call_seconds": {
            "solve": solve_first, "forward": fwd_first, "grad": grad_first, "jacfwd": jac_first,
        },  # fmt: skip
        "ratio_to_solve": {
            "forward": t_fwd / t_solve, "grad": t_grad / t_solve, "jacfwd": t_jac / t_solve,
            "solve_then_grad": (t_solve + t_grad) / t_solve,
        },  # fmt: skip
        "states_per_second": {k: args.n / v for k, v in
                              {"solve": t_solve, "grad": t_grad}.items()},  # fmt: skip
    }
    return out


def _with(game, name, entry, delta):
    value = np.array(getattr(game, name))
    if entry is None:
        value = value + delta
    else:
        value[entry] += delta
    return eqx.tree_at(lambda g: getattr(g, name), game, jnp.asarray(value))


def _rel(g, fd, scale):
    N = g.shape[0]
    g, fd, scale = g.reshape(N, -1), fd.reshape(N, -1), scale.reshape(N, -1)
    floor = FLOOR * np.maximum(1.0, np.abs(scale).max(axis=1))
    return np.abs(g - fd).max(axis=1) / np.maximum(np.abs(fd).max(axis=1), floor)


def _leave_order(game, states):
    """Per state and player: 0 if this player leaves the collision zone (passes its far
    edge) first, 1 if another player left before it, 2 if nobody left within the horizon."""
    _, hi = (float(a) for a in game.collision_zone())
    d = states[:, :, 0::2]  # (N, K, P)
    K = d.shape[1]
    leave = np.where((d > hi).any(axis=1), np.argmax(d > hi, axis=1), K)  # (N, P)
    first = leave.min(axis=1, keepdims=True)
    return np.where(first == K, 2, np.where(leave == first, 0, 1))


def accuracy(game, X, T0, parameters) -> dict[str, Any]:
    eq = nash_jax.solve(game, X, T0)
    g = jax.tree.map(np.asarray, value_gradients(game, X, T0, eq))
    ok = g.gradient_ok & np.asarray(eq.converged)

    def values(gm=game, x=X, t=T0):
        return np.asarray(differentiable_equilibria(gm, x, t, eq).values)

    def central(key, factor=1.0):
        """Central difference of the values for input `key`, with its step times factor."""
        kind, name, entry, h = inputs[key]
        h = h * factor
        if kind == "x0":
            e = np.zeros(X.shape[1])
            e[entry] = h
            return (values(x=X + e) - values(x=X - e)) / (2 * h)
        if kind == "t0":
            return (values(t=T0 + h) - values(t=T0 - h)) / (2 * h)
        plus, minus = _with(game, name, entry, h), _with(game, name, entry, -h)
        return (values(plus) - values(minus)) / (2 * h)

    def implicit(key):
        kind, name, entry, _ = inputs[key]
        if kind == "x0":
            return g.x0[:, :, entry]
        if kind == "t0":
            return g.t0
        d = getattr(g.game, name)
        return d if entry is None else d[..., entry]

    inputs = {f"x0[{k}]": ("x0", None, k, X0_STEP) for k in range(X.shape[1])}
    inputs["t0"] = ("t0", None, None, T0_STEP)
    for name, entry, h in parameters:
        inputs[name if entry is None else f"{name}[{entry}]"] = ("game", name, entry, h)
    rows = {key: _rel(implicit(key), central(key), g.values) for key in inputs}
    # a failure re-checked with a 10x smaller step: where the solution map has a kink
    # within the step (a control crossing its bound at some RK4 stage), this agrees
    recheck = {}
    for key, rel in rows.items():
        bad = ok & (rel > RTOL)
        if bad.any():
            small = _rel(implicit(key), central(key, 0.1), g.values)
            recheck[key] = {
                str(int(i)): [float(rel[i]), float(small[i])] for i in np.flatnonzero(bad)
            }
    within = {k: float(np.mean(v[ok] <= RTOL)) for k, v in rows.items()}
    worst = {k: float(np.max(v[ok])) if ok.any() else None for k, v in rows.items()}
    every = np.all(np.stack([v for v in rows.values()]) <= RTOL, axis=0)
    order = _leave_order(game, np.asarray(eq.states))
    gap = np.abs(g.x0 + g.costates0).max(axis=2) / np.abs(g.costates0).max(axis=2)  # (N, P)
    return {
        "n": int(X.shape[0]),
        "converged": int(np.sum(np.asarray(eq.converged))),
        "gradient_ok": int(ok.sum()),
        "fraction_within_rtol": within,
        "fraction_all_inputs_within_rtol": float(np.mean(every[ok])),
        "worst_relative_error": worst,
        "failures_error_and_error_with_step_over_10": recheck,
        "envelope_gap": {
            "first_to_leave": _quantiles(gap[ok][order[ok] == 0]),
            "left_after_another": _quantiles(gap[ok][order[ok] == 1]),
            "nobody_left": _quantiles(gap[ok][order[ok] == 2]),
        },
        "example_gap_state": _example(g, gap, order, ok, X, T0) if g.x0.shape[1] == 2 else None,
    }


def _quantiles(a):
    if a.size == 0:
        return None
    q = np.quantile(a, [0.0, 0.25, 0.5, 0.75, 1.0])
    names = ["min", "q25", "median", "q75", "max"]
    return {"count": int(a.size), **{k: float(v) for k, v in zip(names, q)}}


def _example(g, gap, order, ok, X, T0):
    """The state whose waiting player has the largest envelope gap: both quantities."""
    masked = np.where(ok[:, None] & (order == 1), gap, -1.0)
    b, i = np.unravel_index(np.argmax(masked), masked.shape)
    return {
        "x0": X[b].tolist(), "t0": float(T0[b]), "player": int(i) + 1,
        "dV_dx0": g.x0[b, i].tolist(), "minus_costate0": (-g.costates0[b, i]).tolist(),
        "other_player_dV_dx0": g.x0[b, 1 - i].tolist(),
        "other_player_minus_costate0": (-g.costates0[b, 1 - i]).tolist(),
    }  # fmt: skip


def main(argv=None) -> None:
    args = _args(argv)
    started = datetime.datetime.now(datetime.timezone.utc).isoformat()
    result: dict[str, Any] = {"command": " ".join(["python", *sys.argv]), "started": started}
    result["cost"] = cost(args)
    c = result["cost"]
    print(f"cost on {args.n} states (seconds, median of {args.repeats}):")
    for k, v in c["seconds"].items():
        ratio = "" if k == "solve" else f"   {c['ratio_to_solve'][k]:.2f} x solve"
        print(f"  {k:8s} {v:8.3f}{ratio}   (first call {c['first_call_seconds'][k]:.1f})")
    if args.fd_n:
        game = nash_jax.intersection(theta=(1.0, 5.0))
        X = nash_jax.latin_hypercube(game, args.fd_n, seed=args.fd_seed)
        T0 = np.random.default_rng(args.fd_seed).integers(1, 16, args.fd_n) / 10
        result["accuracy"] = accuracy(game, X, T0, PARAMETERS)
        a = result["accuracy"]
        print(f"accuracy on {a['gradient_ok']} of {a['n']} states (gradient_ok): "
              f"{100 * a['fraction_all_inputs_within_rtol']:.1f}% within {RTOL} "
              "on all inputs")  # fmt: skip
        for k, v in a["fraction_within_rtol"].items():
            print(f"  {k:18s} {100 * v:6.1f}%   worst {a['worst_relative_error'][k]:.1e}")
        for k, v in a["envelope_gap"].items():
            print(f"  envelope gap, {k}: {v}")
    if args.three_n:
        game = nash_jax.intersection(n_players=3, theta=(1.0, 3.0, 5.0))
        X = nash_jax.latin_hypercube(game, args.three_n, seed=args.fd_seed)
        T0 = np.full(args.three_n, 0.2)
        params = [("theta", 0, 1e-5), ("theta", 1, 3e-4), ("theta", 2, 5e-4), ("b", None, 0.1)]
        result["three_players"] = accuracy(game, X, T0, params)
        a = result["three_players"]
        print(f"three players, {a['gradient_ok']} of {a['n']} states: "
              f"{100 * a['fraction_all_inputs_within_rtol']:.1f}% within {RTOL} "
              "on all inputs")  # fmt: skip
    result["machine"] = _results.machine()
    result["source"] = _results.source()
    result["finished"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
    _results.write_json(args.out, result, allow_nan=False)


if __name__ == "__main__":
    main()
