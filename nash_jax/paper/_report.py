"""The experiment's report: statistics, the paper's Fig. 3 and Fig. 4, and RESULTS.md
(see `nash_jax.paper._experiment`)."""

import io
import json
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
from matplotlib.figure import Figure
from scipy import stats

from .._io import atomic_write as _atomic_write
from ..data._grid import collisions
from ._experiment import MPC_RECORD, MPC_TRAJECTORIES

_COLORS = {"value": "tab:blue", "static": "tab:green", "active": "tab:orange"}
_LABELS = {"value": "value network", "static": "co-state network (static)", "active": "co-state network (active)"}


def load_records(out: Path) -> dict[tuple[str, int], dict]:
    """Every finished unit of an experiment directory, by `(method, size)`."""
    records = {}
    for path in sorted((Path(out) / "results").glob("*.json")):
        rec = json.loads(path.read_text())
        records[(rec["method"], int(rec["size"]))] = rec
    return records


def one_sided_p(a, b) -> float:
    """p-value of the one-sided Welch t-test `mean(a) > mean(b)`; NaN when both samples
    are constant and equal (no evidence either way), or with fewer than 2 values each."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 2 or b.size < 2:
        return float("nan")
    if np.ptp(a) == 0 and np.ptp(b) == 0:
        return float("nan") if a[0] == b[0] else (0.0 if a[0] > b[0] else 1.0)
    return float(stats.ttest_ind(a, b, equal_var=False, alternative="greater").pvalue)


def summarise(records: dict, sizes) -> dict:
    """Per size: each method's mean/std collision %, mean co-state error `(P, 2)`, and the
    p-values of value > static and static > active (collision %)."""
    rows = []
    for size in sizes:
        row = {"size": size}
        for method in _COLORS:
            rec = records.get((method, size))
            if rec is None:
                continue
            c = np.asarray(rec["collision_percent"], float)
            e = np.asarray(rec["costate_error"], float)
            row[method] = {
                "collision_mean": float(c.mean()),
                "collision_std": float(c.std(ddof=1)) if c.size > 1 else 0.0,
                "costate_error_mean": e.mean(axis=0).tolist(),
                "runs": int(c.size),
                "seconds": float(rec.get("seconds", 0.0)),
            }
        if ("value", size) in records and ("static", size) in records:
            row["p_value_vs_static"] = one_sided_p(records[("value", size)]["collision_percent"],
                                                   records[("static", size)]["collision_percent"])  # fmt: skip
        if ("static", size) in records and ("active", size) in records and size != min(sizes):
            row["p_static_vs_active"] = one_sided_p(records[("static", size)]["collision_percent"],
                                                    records[("active", size)]["collision_percent"])  # fmt: skip
        rows.append(row)
    return {"rows": rows}


def _save(fig: Figure, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    _atomic_write(path, buf.getvalue())


def plot_collisions(summary: dict, path: Path) -> None:
    """Fig. 3a: collision % against training size (mean +- std over runs), p-values."""
    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    ax = fig.add_subplot()
    rows = summary["rows"]
    for method in _COLORS:
        pts = [(r["size"], r[method]["collision_mean"], r[method]["collision_std"]) for r in rows if method in r]
        if pts:
            s, m, sd = map(np.asarray, zip(*pts))
            ax.errorbar(s, m, yerr=sd, color=_COLORS[method], marker="o", capsize=3, label=_LABELS[method])
    top = ax.get_ylim()[1]
    for r in rows:
        for key, color, dy in (("p_value_vs_static", "tab:green", 0.95), ("p_static_vs_active", "tab:orange", 0.87)):
            if key in r and np.isfinite(r[key]):
                ax.text(r["size"], top * dy, f"{r[key]:.2g}", color=color, ha="center", fontsize=8,
                        fontweight="bold" if r[key] < 0.05 else "normal")  # fmt: skip
    loop = summary.get("solver_in_the_loop")
    if loop is not None:
        ax.axhline(loop["collision_percent"], color="k", ls="--", lw=1.0,
                   label=f"solver in the loop (re-solved every {loop['dt']:g} s)")  # fmt: skip
    ax.set_xlabel("training data size (BVP solutions)")
    ax.set_ylabel("collision % (test set, closed loop)")
    ax.set_title("p-values: green value > static, orange static > active (bold < 0.05)", fontsize=9)
    ax.legend(fontsize=8)
    _save(fig, path)


def plot_costate_errors(summary: dict, path: Path) -> None:
    """Fig. 3b: co-state prediction MSE against training size, one panel per (player,
    entry)."""
    fig = Figure(figsize=(10, 3.2), layout="constrained")
    axes = fig.subplots(1, 4)
    names = ["player 1: lambda_1[d_1]", "player 1: lambda_1[v_1]", "player 2: lambda_2[d_2]", "player 2: lambda_2[v_2]"]
    for j, ax in enumerate(axes):
        for method in _COLORS:
            pts = [(r["size"], np.asarray(r[method]["costate_error_mean"])[j // 2, j % 2]) for r in summary["rows"] if method in r]
            if pts:
                s, e = map(np.asarray, zip(*pts))
                ax.plot(s, e, marker="o", color=_COLORS[method], label=_LABELS[method])
        ax.set_yscale("log")
        ax.set_title(f"{j + 1}: {names[j]}", fontsize=8)
        ax.set_xlabel("training size")
    axes[0].set_ylabel("co-state MSE (test, T0)")
    axes[0].legend(fontsize=7)
    _save(fig, path)


def plot_trajectory_panels(panels, zone, path: Path) -> None:
    """Fig. 4: trajectories in `(d_1, d_2)`, one panel per `(title, states (N, K, n),
    collided (N,))`, collisions in red, the collision box grey."""
    from matplotlib.patches import Rectangle

    fig = Figure(figsize=(3.2 * len(panels), 3.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(panels), sharex=True, sharey=True))
    lo, hi = float(zone[0]), float(zone[1])
    for ax, (title, states, collided) in zip(axes, panels):
        states = np.asarray(states)
        collided = np.asarray(collided, bool)
        ax.add_patch(Rectangle((lo, lo), hi - lo, hi - lo, color="0.8", zorder=0))
        ax.add_patch(Rectangle((lo, lo), hi - lo, hi - lo, fill=False, edgecolor="k", lw=0.8, zorder=3))
        for i in np.flatnonzero(~collided):
            ax.plot(states[i, :, 0], states[i, :, 2], color="tab:blue", lw=0.4, alpha=0.35)
        for i in np.flatnonzero(collided):
            ax.plot(states[i, :, 0], states[i, :, 2], color="tab:red", lw=0.9)
        ax.set_title(f"{title}\n{collided.sum()} of {collided.size} collide", fontsize=8)
        ax.set_xlabel("d1 [m]")
    axes[0].set_ylabel("d2 [m]")
    _save(fig, path)


def _markdown(summary: dict, config, wall_seconds: float, work_seconds: float) -> str:
    lines = [
        "| size | value: collision % | static: collision % | active: collision % | p (value > static) | p (static > active) |",
        "|---|---|---|---|---|---|",
    ]

    def cell(r, m):
        return f"{r[m]['collision_mean']:.2f} ± {r[m]['collision_std']:.2f}" if m in r else "—"

    def p(r, k):
        return f"{r[k]:.3g}" if k in r and np.isfinite(r[k]) else "—"

    for r in summary["rows"]:
        lines.append(f"| {r['size']} | {cell(r, 'value')} | {cell(r, 'static')} | {cell(r, 'active')} | "
                     f"{p(r, 'p_value_vs_static')} | {p(r, 'p_static_vs_active')} |")  # fmt: skip
    loop = summary.get("solver_in_the_loop")
    if loop is not None:
        lines += ["", f"Solver in the loop (the game re-solved from the current state every {loop['dt']:g} s, "
                  f"`nash_jax.mpc_closed_loop`, {loop['n_states']} test states): collision "
                  f"{loop['collision_percent']:.2f} %; {loop['re_solves_converged']} of {loop['re_solves']} "
                  f"re-solves converged, {loop['newton_iterations_per_re_solve']:.2f} Newton iterations per "
                  f"re-solve; {loop['seconds']:.0f} s."]  # fmt: skip
    lines += ["", "Co-state MSE on the test split (mean over runs; lambda_1[d_1], lambda_1[v_1], lambda_2[d_2], lambda_2[v_2]):", "",
              "| size | value | static | active |", "|---|---|---|---|"]  # fmt: skip
    for r in summary["rows"]:
        cells = []
        for m in ("value", "static", "active"):
            cells.append(" / ".join(f"{v:.3g}" for v in np.ravel(r[m]["costate_error_mean"])) if m in r else "—")
        lines.append(f"| {r['size']} | " + " | ".join(cells) + " |")
    lines += ["", f"Runs per cell: {config.runs}; mean ± standard deviation over runs. One-sided Welch t-tests "
              f"(scipy.stats.ttest_ind, alternative='greater'). Work time of the finished units: {work_seconds:.0f} s; "
              f"this call's wall time: {wall_seconds:.0f} s."]  # fmt: skip
    return "\n".join(lines) + "\n"


def write_report(out: Path, ctx, config, *, wall_seconds: float) -> dict:
    """Statistics, figures and RESULTS.md of an experiment directory into `out/report`."""
    from ..learn._checkpoint import load_models
    from ..learn._closed_loop import closed_loop

    out = Path(out)
    report = out / "report"
    report.mkdir(parents=True, exist_ok=True)
    records = load_records(out)
    summary = summarise(records, config.sizes)
    work = float(sum(r.get("seconds", 0.0) for r in records.values()))
    summary.update(config=config.to_json(), wall_seconds_this_call=wall_seconds, work_seconds=work)
    loop_path = out / MPC_RECORD
    if config.solver_in_the_loop and loop_path.exists():
        summary["solver_in_the_loop"] = json.loads(loop_path.read_text())
    plot_collisions(summary, report / "fig3a_collisions.png")
    plot_costate_errors(summary, report / "fig3b_costate_error.png")
    size = config.figure_size or (250 if 250 in config.sizes else config.sizes[-1])
    zone = np.asarray(ctx.game.collision_zone(), float)
    panels = [("ground truth (BVP)", ctx.test["states"], collisions(ctx.game, ctx.test["states"]))]
    for method in config.methods:
        path = out / "models" / f"{method}-{size:04d}.eqx"
        if path.exists():
            models, _ = load_models(path)
            first = jax.tree.map(lambda a: a[:1] if eqx.is_array(a) else a, models)
            cl = closed_loop(first, ctx.game, ctx.test["x0"])
            panels.append((f"{_LABELS[method]}, size {size}, run 0", np.asarray(cl.states)[0], np.asarray(cl.collided)[0]))
    if "solver_in_the_loop" in summary:
        with np.load(out / MPC_TRAJECTORIES) as z:
            panels.append((f"solver in the loop (every {summary['solver_in_the_loop']['dt']:g} s)", z["states"], z["collided"]))
    plot_trajectory_panels(panels, zone, report / "fig4_trajectories.png")
    _atomic_write(report / "summary.json", (json.dumps(summary, indent=1) + "\n").encode())
    _atomic_write(report / "RESULTS.md", _markdown(summary, config, wall_seconds, work).encode())
    return summary
