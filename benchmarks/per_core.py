"""Where XLA:CPU spends `solve`'s Newton iterations, piece by piece, against compiled code
(issue 24, item 2: per-core efficiency).

    python benchmarks/per_core.py [--lanes 512] [--chunk 16] [--repeats 25] [--core -1]
        [--out benchmarks/results/per_core.json]

On the paper's game, the search grid (`SolverOptions().search_steps` RK4 steps per segment):

1. **Pieces** (a child process with one CPU device, pinned to the core `--core`): per lane,
   in chunks of `--chunk` lanes as `solve`'s rounds compute them, the Newton correction, its
   segment flows and Jacobians alone, and one residual sweep (what one backtracking trial
   costs); divided by the segments, these compare with the compiled C of
   `benchmarks/casadi_peer.py` (its per-segment figures, docs/BENCHMARKS.md). And one
   iteration of `newton_block` (the rounds' packed loop) with and without backtracking, on
   the same lanes: what the packing costs on top of the pieces.
2. **Variants**, each timed alternately with the code as it is, in the same process:
   - *layout*: the paper's active BVP field written by hand on rows of lanes (structure of
     arrays: each component a contiguous vector over the chunk's lanes, the variational
     equation's products row by row), against `vmap` of the autodiff-derived field, whose
     arrays have the lanes on the major axis;
   - *exponentials*: the penalty's sigmoids from one exponential per player
     (`SharedExponentialIntersection`, below), the rewrite that makes the CasADi peer
     1.32x faster;
   - *sparse rows*: the variational product over each row's own nonzeros, written out,
     against `_VariationalField`'s padded rows with a mask.
   Each variant is checked against the code as it is before timing.
3. **`solve`** of `--lanes` Latin-hypercube states (seed 11) with the CasADi peer's search
   (`SolverOptions(branch_neighbours=0, neighbours=0, discretisation_rtol=None)`), second
   call: its wall time split into the Newton rounds, the evaluation (refinement), the dense
   pass and the rest, its lane-iterations, and its rounds (live lanes, iterations, time):
   on one device pinned to `--core` (in the child) and on all devices (in this process).
4. **The cores side by side**: the same solve of half the states (`0::2`) in a process of
   its own on the first core, alone, and again while another process solves the other half
   on the second core (as the CasADi peer's two processes run): whether the cores slow
   each other.

Times are medians of `--repeats` calls (minima in the JSON); on this project's VM a call's
time moves by 10-30 % from one call to the next, so compare only figures of one run.
"""

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if "--child-out" in sys.argv:
    os.environ["NASH_JAX_CPU_DEVICES"] = "1"

import jax
import jax.numpy as jnp
import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it
from nash_jax._pmp import active_components, jacobian_sparsity
from nash_jax._solver import _integrate, _solve
from nash_jax._solver._newton import ShootingNewton, newton_block
from nash_jax._solver._shooting import ShootingUnknowns
from nash_jax._x64 import float64_game
from nash_jax.games._intersection import IntersectionGame

import _results  # noqa: E402  (benchmarks/_results.py)

PAPER_ACTIVE = (0, 1, 2, 3, 4, 5, 10, 11)
"""The paper game's active BVP components: `(d1, v1, d2, v2, lambda_1[d1], lambda_1[v1],
lambda_2[d2], lambda_2[v2])` (`nash_jax.active_components`)."""


class SharedExponentialIntersection(IntersectionGame):
    """The paper's per-player penalty with every sigmoid of a player from one exponential:
    `e = exp(-gamma (d - m))` about the middle `m` of the sigmoids' centres, each sigmoid
    `1 / (1 + e K)` or `e / (e + K)` with a constant `K` (exact in exact arithmetic; the
    exponent clipped to +-300, harmless while `gamma` times half the centres' spread stays
    well below 300, as for the paper's game). For this benchmark only."""

    def collision_penalty(self, x):
        d = x[0::2]
        g, R, L, W = self.gamma, self.R, self.L, self.W
        upper_centre = (R + W) / 2 + L
        own_centre, one_centre = R / 2 - self.theta * W / 2, R / 2 - W / 2
        m = 0.5 * (upper_centre + jnp.minimum(own_centre, one_centre))
        e = jnp.exp(jnp.clip(-g * (d - m), -300.0, 300.0))
        upper = e / (e + jnp.exp(-g * (upper_centre - m)))
        own = upper / (1 + e * jnp.exp(-g * (m - own_centre)))
        other = upper / (1 + e * jnp.exp(-g * (m - one_centre)))
        P = self.n_players
        others = jnp.stack([sum(other[j] for j in range(P) if j != i) for i in range(P)])
        return self.b * own * others


def _shared_exponential_game(game):
    fields = {f.name: getattr(game, f.name) for f in dataclasses.fields(game) if f.init}
    return SharedExponentialIntersection(**fields)


def _variational_rows(self, t, y, game):
    """`_VariationalField.__call__` with each row's product over its own nonzeros only."""
    w, J = y
    colour, seeds, _, _ = _integrate._compressed_layout(self.sparsity)
    dw, compressed = jax.vmap(
        lambda s: jax.jvp(lambda v: self.field(t, v, game), (w,), (s,)),
        in_axes=1, out_axes=(None, 1),
    )(jnp.asarray(seeds, w.dtype))
    rows = []
    for r, row in enumerate(self.sparsity):
        acc = jnp.zeros_like(J[0])
        for c in row:
            acc = acc + compressed[r, colour[c]] * J[c]
        rows.append(acc)
    return dw, jnp.stack(rows)


def _soa_flow_and_jacobian(game, h, steps, sparsity):
    """The paper game's active field and its variational equation on rows of lanes: `z`
    `(C, 8)` -> `(ends (C, 8), jacobians (C, 8, 8))`, RK4 with `steps` steps over `h`;
    `sparsity`: the field's Jacobian pattern (`nash_jax.jacobian_sparsity`)."""
    g = game

    def zone(d, theta):
        return jax.nn.sigmoid(g.gamma * (d - g.R / 2 + theta * g.W / 2)) * jax.nn.sigmoid(
            -g.gamma * (d - (g.R + g.W) / 2 - g.L)
        )

    def penalties(d1, d2):  # the paper's per-player form, two players
        return (
            g.b * zone(d1, g.theta[0]) * zone(d2, 1.0),
            g.b * zone(d2, g.theta[1]) * zone(d1, 1.0),
        )

    def field(z):  # rows (d1, v1, d2, v2, l1d, l1v, l2d, l2v)
        d1, v1, d2, v2, l1d, l1v, l2d, l2v = z
        u1 = jnp.clip(0.5 * l1v, g.control_lower[0], g.control_upper[0])
        u2 = jnp.clip(0.5 * l2v, g.control_lower[1], g.control_upper[1])
        # lambda_i[d_i]' = d phi_i / d d_i (the lanes are independent: a sum's gradient)
        p1 = jax.grad(lambda a: jnp.sum(penalties(a, d2)[0]))(d1)
        p2 = jax.grad(lambda a: jnp.sum(penalties(d1, a)[1]))(d2)
        return (v1, u1, v2, u2, p1, -l1d, p2, -l2d)

    colour, seeds, _, _ = _integrate._compressed_layout(sparsity)

    def variational(w, J):
        tangents = [
            jax.jvp(field, (w,), (tuple(jnp.full_like(w[0], s) for s in seeds[:, c]),))
            for c in range(seeds.shape[1])
        ]
        products = []
        for r, row in enumerate(sparsity):
            acc = None
            for c in row:
                a = tangents[colour[c]][1][r]
                term = [a * J[c][q] for q in range(8)]
                acc = term if acc is None else [p + q for p, q in zip(acc, term)]
            products.append(acc)
        return tangents[0][0], products

    def rk4(y, dt):
        def axpy(a, k, y):
            return jax.tree.map(lambda ki, yi: yi + a * ki, k, y)

        k1 = variational(*y)
        k2 = variational(*axpy(0.5 * dt, k1, y))
        k3 = variational(*axpy(0.5 * dt, k2, y))
        k4 = variational(*axpy(dt, k3, y))
        return jax.tree.map(
            lambda y, a, b, c, d: y + dt * (a + 2 * b + 2 * c + d) / 6, y, k1, k2, k3, k4
        )

    def flow_and_jacobian(z):
        n = z.shape[0]
        one, zero = jnp.ones(n, z.dtype), jnp.zeros(n, z.dtype)
        w = tuple(z[:, i] for i in range(8))
        J = [[one if i == j else zero for j in range(8)] for i in range(8)]
        (w, J), _ = jax.lax.scan(lambda y, _: (rk4(y, h / steps), None), (w, J), None, length=steps)
        return jnp.stack(w, axis=1), jnp.stack([jnp.stack(row, axis=1) for row in J], axis=1)

    return flow_and_jacobian


def _timed(fn, *args, repeats):
    out = jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return out, float(np.median(times)), float(np.min(times))


def _unknowns(game, lanes, segments, seed=0):
    """Nodes of Latin-hypercube states: the positions advancing at 18 m/s through the
    collision box (so that the penalty's terms matter in the checks), speeds and co-states
    spread around them. (The cost does not depend on the values, measured: the same per
    lane at these nodes and after 3 Newton steps from them.)"""
    rng = np.random.default_rng(seed)
    x0 = nash_jax.latin_hypercube(game, lanes, seed=1)
    start = np.concatenate([x0, np.zeros((lanes, len(PAPER_ACTIVE) - 4))], axis=1)
    zs = start[:, None] + rng.normal(size=(lanes, segments, len(PAPER_ACTIVE)))
    travelled = 18.0 * np.asarray(game.horizon) * np.arange(segments) / segments
    zs[:, :, 0] += travelled
    zs[:, :, 2] += travelled
    zs = jnp.asarray(zs)
    return jnp.asarray(x0), ShootingUnknowns(zs[:, 0, 4:], zs[:, 1:])


def _chunked(fn, chunk):
    """`fn` on every lane, `chunk` lanes per vmapped call (a `lax.map` over the chunks)."""

    def mapped(*lanes):
        split = jax.tree.map(lambda a: a.reshape((-1, chunk) + a.shape[1:]), lanes)
        out = jax.lax.map(lambda args: jax.vmap(fn)(*args), split)
        return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), out)

    return jax.jit(mapped)


def _relative(a, b) -> float:
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b))
    return max(float(jnp.max(jnp.abs(x - y)) / jnp.max(jnp.abs(x))) for x, y in pairs)


def pieces(args) -> dict:
    game = float64_game(nash_jax.intersection())
    options = _solve.SolverOptions()
    active = active_components(game)
    assert active == PAPER_ACTIVE, active
    sparsity = jacobian_sparsity(game, active)
    segments, steps = options.num_segments, options.search_steps
    h = game.horizon / segments
    x0, y = _unknowns(game, args.lanes, segments)
    t0 = jnp.zeros(args.lanes)
    lanes, per_segment = args.lanes, args.lanes * segments
    out = {"lanes": lanes, "chunk": args.chunk, "segments": segments, "steps": steps}

    def shooting_of(g):
        return options.shooting(g, active, "variational", search=True, sparsity=sparsity)

    def figures(name, fn, *a):
        result, median, best = _timed(fn, *a, repeats=args.repeats)
        out[name] = {"median_s": median, "min_s": best, "us_per_lane": median / lanes * 1e6,
                     "us_per_segment": median / per_segment * 1e6}  # fmt: skip
        print(f"{name:44s} {median / lanes * 1e6:8.1f} us/lane {median / per_segment * 1e6:6.2f} "
              f"us/segment (min {best / per_segment * 1e6:.2f})", flush=True)  # fmt: skip
        return result

    sh = shooting_of(game)
    def segment_jacobians():  # traced afresh per call: after the sparse-rows patch too
        return _chunked(
            lambda y, x: jax.vmap(lambda z: sh._flow_and_jacobian(z, h))(sh.node_states(y, x)),
            args.chunk,
        )

    correction = _chunked(lambda y, x, t: sh.newton_correction(y, (x, t)), args.chunk)
    jacobians = segment_jacobians()
    residual = _chunked(lambda y, x, t: sh.residual(y, (x, t)), args.chunk)
    figures("correction", correction, y, x0, t0)
    reference = figures("segment flows and jacobians", jacobians, y, x0)
    figures("residual sweep", residual, y, x0, t0)

    budget = jnp.full(lanes, 100)
    for name, lengths in (("without", (1.0,)), ("with", options.backtracking)):
        solver = ShootingNewton(rtol=0.0, atol=options.tol, max_step=options.max_step,
                                backtracking=lengths)  # fmt: skip
        block = jax.jit(
            lambda x, t, y, b, s=solver: newton_block(sh, s, x, t, y, b, jnp.array(lanes), 1, args.chunk)
        )
        figures(f"newton_block iteration {name} backtracking", block, x0, t0, y, budget)

    # variants, alternately with the code as it is
    zs = jax.vmap(sh.node_states)(y, x0).reshape(-1, len(PAPER_ACTIVE))
    soa = jax.jit(lambda z: jax.tree.map(
        lambda a: a.reshape((-1,) + a.shape[2:]),
        jax.lax.map(_soa_flow_and_jacobian(game, h, steps, sparsity), z.reshape((-1, args.chunk * segments, z.shape[-1]))),
    ))  # fmt: skip
    flat = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), reference)
    out["soa_difference"] = _relative(flat, soa(zs))
    if out["soa_difference"] > 1e-10:
        raise SystemExit(f"structure-of-arrays field differs: {out['soa_difference']:.2e}")
    shared = shooting_of(_shared_exponential_game(game))
    shared_correction = _chunked(lambda y, x, t: shared.newton_correction(y, (x, t)), args.chunk)
    shared_residual = _chunked(lambda y, x, t: shared.residual(y, (x, t)), args.chunk)
    out["shared_exponential_difference"] = _relative(correction(y, x0, t0), shared_correction(y, x0, t0))
    if out["shared_exponential_difference"] > 1e-9:
        raise SystemExit(f"shared exponentials differ: {out['shared_exponential_difference']:.2e}")
    padded_call = _integrate._VariationalField.__call__
    _integrate._VariationalField.__call__ = _variational_rows
    try:
        rows_jacobians = segment_jacobians()
        out["sparse_rows_difference"] = _relative(reference, rows_jacobians(y, x0))
    finally:
        _integrate._VariationalField.__call__ = padded_call
    for rep in range(2):
        suffix = f" ({rep + 1})"
        figures("segment flows and jacobians" + suffix, jacobians, y, x0)
        figures("  structure of arrays" + suffix, soa, zs)
        figures("  sparse rows written out" + suffix, rows_jacobians, y, x0)
        figures("correction" + suffix, correction, y, x0, t0)
        figures("  shared exponentials" + suffix, shared_correction, y, x0, t0)
        figures("residual sweep" + suffix, residual, y, x0, t0)
        figures("  shared exponentials, residual" + suffix, shared_residual, y, x0, t0)
    return out


def _barrier(folder: Path, name: str, parties: int) -> None:
    """Wait until `parties` processes have called this with the same folder."""
    (folder / name).touch()
    while len(list(folder.glob("ready-*"))) < parties:
        time.sleep(0.05)


def solve_parts(args, half: int | None = None, barrier=None) -> dict:
    """Three timed `solve` calls after an untimed one (`barrier()` between them, if
    given); the walls, and the last call's time in each compiled program. `half`: only
    the states `half::2`."""
    game = nash_jax.intersection()
    options = _solve.SolverOptions(branch_neighbours=0, neighbours=0, discretisation_rtol=None)
    x0 = nash_jax.latin_hypercube(game, args.lanes, seed=11)
    if half is not None:
        x0 = x0[half::2]
    spent, rounds = {}, []
    originals = {name: getattr(_solve, name) for name in ("_newton_round", "_evaluate", "_dense")}

    def timing(name):
        def call(*a, **k):
            t = time.perf_counter()
            result = jax.block_until_ready(originals[name](*a, **k))
            dt = time.perf_counter() - t
            spent[name] = spent.get(name, 0.0) + dt
            if name == "_newton_round":
                live, steps = np.asarray(a[8]), np.asarray(result[3])
                block = steps.shape[0] // live.size
                its = [int(steps[d * block : d * block + live[d]].sum()) for d in range(live.size)]
                rounds.append({"s": dt, "live": live.tolist(), "iterations": its})
            return result

        return call

    for name in originals:
        setattr(_solve, name, timing(name))
    try:
        jax.block_until_ready(nash_jax.solve(game, x0, options=options).values)
        if barrier is not None:
            barrier()
        walls = []
        for _ in range(3):
            spent.clear()
            rounds.clear()
            t = time.perf_counter()
            eq = nash_jax.solve(game, x0, options=options)
            jax.block_until_ready(eq.values)
            walls.append(time.perf_counter() - t)
    finally:
        for name, fn in originals.items():
            setattr(_solve, name, fn)
    iterations = int(np.sum(np.asarray(eq.guess_iterations)))
    wall = walls[-1]
    out = {
        "devices": len(jax.local_devices()), "states": x0.shape[0], "walls_s": walls,
        "lane_iterations": iterations, "rounds_s": spent["_newton_round"],
        "evaluate_s": spent["_evaluate"], "dense_s": spent["_dense"],
        "rest_s": wall - sum(spent.values()), "rounds": rounds,
        "us_per_lane_iteration": wall / iterations * 1e6,
        "rounds_us_per_lane_iteration": spent["_newton_round"] / iterations * 1e6,
        "converged": int(np.sum(np.asarray(eq.converged))),
    }  # fmt: skip
    print(f"solve on {out['devices']} device(s): walls {', '.join(f'{w:.2f}' for w in walls)} s; "
          f"last: rounds {out['rounds_s']:.2f} s, evaluation {out['evaluate_s']:.2f} s, dense "
          f"{out['dense_s']:.2f} s, rest {out['rest_s']:.2f} s; {iterations} lane-iterations, "
          f"{out['us_per_lane_iteration']:.0f} us each ({out['rounds_us_per_lane_iteration']:.0f} "
          f"in the rounds); {len(rounds)} rounds", flush=True)  # fmt: skip
    for r in rounds:
        print(f"  round {r['s'] * 1e3:7.1f} ms  live {r['live']}  iterations {r['iterations']}")
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--lanes", type=int, default=512)
    parser.add_argument("--chunk", type=int, default=_solve.CHUNK)
    parser.add_argument("--repeats", type=int, default=25)
    parser.add_argument("--core", type=int, default=-1, help="the core of the one-device runs")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/per_core.json"))
    parser.add_argument("--child-out", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--half", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--parties", type=int, default=1, help=argparse.SUPPRESS)
    args = parser.parse_args()
    cores = sorted(os.sched_getaffinity(0))
    if args.half is not None:  # a child solving half the states on one core
        os.sched_setaffinity(0, {cores[args.half % len(cores)]})
        folder = args.child_out.parent
        out = solve_parts(args, args.half, lambda: _barrier(folder, f"ready-{args.half}", args.parties))
        args.child_out.write_text(json.dumps(out))
        return
    if args.child_out is not None:
        os.sched_setaffinity(0, {cores[args.core]})
        print(f"one CPU device, pinned to core {cores[args.core]}:")
        one = {"pieces": pieces(args), "solve_one_device": solve_parts(args)}
        args.child_out.write_text(json.dumps(one))
        return
    record = _results.provenance("per_core.py")
    record["machine"] = _results.machine()
    with tempfile.TemporaryDirectory() as tmp:
        child = Path(tmp) / "one_device.json"
        subprocess.run([sys.executable, __file__, *sys.argv[1:], "--child-out", str(child)], check=True)
        record.update(json.loads(child.read_text()))
    print("all devices:")
    record["solve_all_devices"] = solve_parts(args)
    one, all_ = record["solve_one_device"], record["solve_all_devices"]
    record["device_speedup"] = one["walls_s"][-1] / all_["walls_s"][-1]
    print(f"{all_['devices']} devices against one: {record['device_speedup']:.2f}x")
    if len(cores) >= 2:
        # whether the cores slow each other: half the states on one core, alone and with
        # the other half on the next core at the same time (separate processes, as the
        # CasADi peer's)
        record["halves"] = {}
        for label, halves in (("alone", (0,)), ("side_by_side", (0, 1))):
            with tempfile.TemporaryDirectory() as tmp:
                outs = [Path(tmp) / f"half-{k}.json" for k in halves]
                procs = [
                    subprocess.Popen([sys.executable, __file__, *sys.argv[1:], "--half", str(k),
                                      "--parties", str(len(halves)), "--child-out", str(o)])
                    for k, o in zip(halves, outs)
                ]  # fmt: skip
                if any(p.wait() for p in procs):
                    raise SystemExit("a half-solve process failed")
                record["halves"][label] = [json.loads(o.read_text()) for o in outs]
            walls = [h["walls_s"] for h in record["halves"][label]]
            print(f"half the states on one core, {label.replace('_', ' ')}: walls "
                  + "; ".join(", ".join(f"{w:.2f}" for w in ws) for ws in walls) + " s")
    _results.write_json(args.out, record)


if __name__ == "__main__":
    main()
