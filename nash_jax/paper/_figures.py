"""The paper's Fig. 2 from a dataset (`nash-jax plot --dataset DIR`, docs/CLI.md).

- (a) equilibrium trajectories of a split in the `(d_1, d_2)` plane;
- (b) their co-states `lambda_i[d_i]` and `lambda_i[v_i]` against time;
- (c) player 1's value `V_1` over `(d_1, d_2)` at `t0 = 0`, `v_1 = v_2 = 18` m/s;
- (d) the fitted co-state parameter `q_1` over the same slice;
- (e, f) `V_1` and `q_1` over `(d_1, t)` at `d_2 = 17.5` m, `v_1 = v_2 = 18` m/s, the game
  restarted at `t0 = t`.

(a) and (b) draw stored trajectories. (c)-(f) need equilibria on slice grids (the
dataset's states are Latin-hypercube samples): every grid point of both slices is solved in
one `nash_jax.solve` call (per-state `t0`), with the dataset's game and solver options, its
co-state structure fitted by `fit_costate_structure`; the results are cached in an `.npz`
beside the figures (written atomically), so drawing again is instant.

Matplotlib is used through its object interface (`matplotlib.figure.Figure`, Agg), as in
`nash_jax.paper._plot`.
"""

import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from matplotlib.colors import LogNorm, SymLogNorm
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from .._game import AbstractGame
from .._io import game_metadata, options_metadata
from .._solver._solve import SolverOptions, solve
from ..data._dataset import Dataset, _atomic_write, _npz_bytes, _plain
from ..data._structure import fit_costate_structure
from ._plot import _FIRST_COLORS, _FIRST_LABELS, passing_order

SLICE_FORMAT = "nash_jax.fig2_slices/1"
"""The `format` tag of the slice cache."""

SPEED = 18.0
"""`v_1 = v_2` on both slices (m/s)."""
D2 = 17.5
"""`d_2` on the `(d_1, t)` slice (m)."""
DEFAULT_GRID = 15
"""Points per slice axis: `2 * 15^2 = 450` solves (their wall time is measured in
docs/CLI.md, 'The paper's Fig. 2 from a dataset')."""
PANELS = ("a", "b", "c", "d", "e", "f")


@dataclasses.dataclass(frozen=True)
class Slices:
    """Equilibria on the two slice grids of Fig. 2 (`G` points per axis).

    - `d1 (G,)`, `d2 (G,)`, `t (G,)`: the axes (`d` over the initial-state box of player
      1 and 2, `t` over `[0, T)`).
    - `x0 (2 G^2, 4)`, `t0 (2 G^2,)`: the states solved: first the `(d_1, d_2)` slice
      (row-major, `d_2` slow), then the `(d_1, t)` slice (`t` slow).
    - `values (2 G^2, P)`, `converged (2 G^2,)`, `structure_y (2 G^2, P, 4)`: results (NaN
      where not converged).
    """

    d1: np.ndarray
    d2: np.ndarray
    t: np.ndarray
    x0: np.ndarray
    t0: np.ndarray
    values: np.ndarray
    converged: np.ndarray
    structure_y: np.ndarray

    @property
    def grid(self) -> int:
        return len(self.d1)

    def _half(self, a, second: bool) -> np.ndarray:
        G = self.grid
        return a[G * G :] if second else a[: G * G]

    def landscape(self, which: str, slice_: str) -> np.ndarray:
        """`V_1` (`which="value"`) or `q_1` (`"q"`) on the `(d_1, d_2)` (`slice_="dd"`) or
        `(d_1, t)` (`"dt"`) slice, `(G, G)` with the slow axis (`d_2` or `t`) first."""
        a = self.values[:, 0] if which == "value" else self.structure_y[:, 0, 3]
        return self._half(a, slice_ == "dt").reshape(self.grid, self.grid)


def slice_states(game: AbstractGame, grid: int) -> tuple[np.ndarray, ...]:
    """The states of both slices: `(d1, d2, t, x0, t0)` (see `Slices`).

    **Arguments:**
    - `game`: a two-player game with `initial_state_box()` (the `d` ranges) and `horizon`.
    - `grid`: points per axis, `>= 2`.
    """
    if isinstance(grid, bool) or not isinstance(grid, int) or grid < 2:
        raise ValueError(f"Fig. 2 slices: `grid` must be an integer >= 2, got {grid!r}")
    if game.n_players != 2:
        raise ValueError(f"Fig. 2 slices: need a two-player game, got {game.n_players} players")
    lo, hi = (np.asarray(a, dtype=float) for a in game.initial_state_box())
    d1 = np.linspace(lo[0], hi[0], grid)
    d2 = np.linspace(lo[2], hi[2], grid)
    T = float(game.horizon)
    t = np.arange(grid) * (T / grid)
    D1, D2_ = np.meshgrid(d1, d2)  # (G, G): d2 slow
    dd = np.stack([D1.ravel(), np.full(D1.size, SPEED), D2_.ravel(), np.full(D1.size, SPEED)], axis=1)
    D1t, Tt = np.meshgrid(d1, t)  # t slow
    dt = np.stack([D1t.ravel(), np.full(D1t.size, SPEED), np.full(D1t.size, D2), np.full(D1t.size, SPEED)], axis=1)
    x0 = np.concatenate([dd, dt])
    t0 = np.concatenate([np.zeros(grid * grid), Tt.ravel()])
    return d1, d2, t, x0, t0


def _cache_meta(game, options, grid) -> dict:
    from .. import __version__

    return _plain(
        {
            "format": SLICE_FORMAT,
            "grid": grid,
            "speed": SPEED,
            "d2": D2,
            "game": game_metadata(game),
            "solver_options": options_metadata(options),
            "nash_jax_version": __version__,
            "jax_version": jax.__version__,
        }
    )


def _read_cache(path: Path, meta: dict) -> Slices | None:
    try:
        with np.load(path, allow_pickle=False) as f:
            if json.loads(str(f["meta"])) != meta:
                return None
            return Slices(**{field.name: f[field.name] for field in dataclasses.fields(Slices)})
    except Exception:  # noqa: BLE001 - a missing, foreign or damaged cache is recomputed
        return None


def solve_slices(
    game: AbstractGame,
    grid: int = DEFAULT_GRID,
    *,
    options: SolverOptions = SolverOptions(),
    cache: str | os.PathLike | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[Slices, bool]:
    """Solve both slices of Fig. 2 (c)-(f), or read them from `cache`.

    **Arguments:**
    - `game`: the two-player intersection game.
    - `grid`: points per axis (`2 grid^2` states in one `nash_jax.solve` call).
    - `options`: solver options (use the dataset's).
    - `cache`: `.npz` path; reused when it holds the slices of this grid, game, options
      and software versions, else (re)written atomically.
    - `progress`: passed to `nash_jax.solve`.

    **Returns:** `(slices, from_cache)`.
    """
    d1, d2, t, x0, t0 = slice_states(game, grid)
    meta = _cache_meta(game, options, grid)
    if cache is not None:
        hit = _read_cache(Path(cache), meta)
        if hit is not None:
            return hit, True
    eq = jax.tree.map(np.asarray, solve(game, x0, t0, options=options, progress=progress))
    converged = np.asarray(eq.converged, dtype=bool)
    y = fit_costate_structure(eq.ts, eq.costates, None, game).y
    y[~converged] = np.nan
    slices = Slices(d1, d2, t, x0, t0, np.asarray(eq.values, dtype=float), converged, y)
    if cache is not None:
        arrays = {f.name: np.asarray(getattr(slices, f.name)) for f in dataclasses.fields(Slices)}
        arrays["meta"] = np.asarray(json.dumps(meta, sort_keys=True))
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        _atomic_write(Path(cache), _npz_bytes(arrays))
    return slices, False


# ----------------------------------------------------------------------------------------
# Panels
# ----------------------------------------------------------------------------------------


def _pick(split: dict, count: int) -> np.ndarray:
    """`count` converged trajectories spread evenly over the split."""
    ok = np.flatnonzero(np.asarray(split["converged"], dtype=bool))
    if ok.size <= count:
        return ok
    return ok[np.linspace(0, ok.size - 1, count).round().astype(int)]


def _panel_a(ax, split, pick, zone) -> None:
    states, ts = np.asarray(split["states"], float)[pick], np.asarray(split["ts"], float)[pick]
    lo, hi = zone
    ax.add_patch(Rectangle((lo, lo), hi - lo, hi - lo, facecolor="0.6", edgecolor="0.3", alpha=0.6, zorder=0))
    order = passing_order(ts, states, zone)
    for n in range(len(pick)):
        ax.plot(states[n, :, 0], states[n, :, 2], color=_FIRST_COLORS[int(order[n])], lw=0.8, alpha=0.85)
    ax.scatter(states[:, 0, 0], states[:, 0, 2], s=5, color="k", zorder=3)
    handles = [Line2D([], [], color=_FIRST_COLORS[k], label=f"{_FIRST_LABELS[k]} ({int(np.sum(order == k))})")
               for k in (0, 1, -1) if np.any(order == k)]  # fmt: skip
    ax.legend(handles=handles, fontsize=7, loc="upper left")
    ax.set_xlabel("$d_1$ [m]")
    ax.set_ylabel("$d_2$ [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"(a) {len(pick)} equilibrium trajectories", fontsize=9)


def _panel_b(axes, split, pick, game) -> None:
    ts = np.asarray(split["ts"], float)[pick]
    lam = np.asarray(split["costates"], float)[pick]
    colors = ("tab:blue", "tab:orange")
    top, bottom = axes
    for i, (di, vi) in enumerate(game.player_states):
        for n in range(len(pick)):
            top.plot(ts[n], lam[n, :, i, di], color=colors[i], lw=0.6, alpha=0.6)
            bottom.plot(ts[n], lam[n, :, i, vi], color=colors[i], lw=0.6, alpha=0.6)
    top.set_yscale("symlog", linthresh=1.0)
    top.set_ylabel(r"$\lambda_i[d_i]$")
    bottom.set_ylabel(r"$\lambda_i[v_i]$")
    bottom.set_xlabel("$t$ [s]")
    top.tick_params(labelbottom=False)
    top.legend(handles=[Line2D([], [], color=c, label=f"player {i + 1}") for i, c in enumerate(colors)],
               fontsize=7, loc="lower right")  # fmt: skip
    top.set_title("(b) co-state trajectories", fontsize=9)


def _value_norm(v: np.ndarray):
    """Log colour scale when the values span more than two decades (close calls cost
    ~1e3, free driving ~1e1), else linear."""
    finite = v[np.isfinite(v)]
    if finite.size and finite.min() > 0 and finite.max() / finite.min() > 100:
        return LogNorm(finite.min(), finite.max())
    return None


def _q_norm(q: np.ndarray) -> SymLogNorm:
    """A symmetric log colour scale for `q_1`: its sign is the category (`q_1 > 0`, red:
    player 1 is pushed back and yields; `< 0`, blue: pushed forward; 0: no close call),
    and the yielder's `q` (~1e2-1e3) dwarfs the first passer's (~1e0-1e2)."""
    m = float(np.nanmax(np.abs(q))) if np.isfinite(q).any() else 1.0
    return SymLogNorm(linthresh=1.0, vmin=-max(m, 1.0), vmax=max(m, 1.0))


def _landscape(fig, ax, x, y, z, label, title, *, value) -> None:
    kwargs = {"norm": _value_norm(z)} if value else {"cmap": "RdBu_r", "norm": _q_norm(z)}
    mesh = ax.pcolormesh(x, y, np.ma.masked_invalid(z), shading="nearest", **kwargs)
    fig.colorbar(mesh, ax=ax, label=label, fraction=0.046, pad=0.04)
    ax.set_title(title, fontsize=9)


def _panel_dd(fig, ax, slices: Slices, which: str) -> None:
    z = slices.landscape(which, "dd")
    value = which == "value"
    tag = "(c) $V_1$" if value else "(d) $q_1$"
    _landscape(fig, ax, slices.d1, slices.d2, z, "$V_1$" if value else "$q_1$",
               f"{tag} over $(d_1, d_2)$, $t_0 = 0$, $v_1 = v_2 = {SPEED:g}$", value=value)  # fmt: skip
    ax.plot(slices.d1, slices.d1, color="k", lw=0.5, ls=":")
    ax.set_xlabel("$d_1$ [m]")
    ax.set_ylabel("$d_2$ [m]")
    ax.set_aspect("equal")


def _panel_dt(fig, ax, slices: Slices, which: str) -> None:
    z = slices.landscape(which, "dt")
    value = which == "value"
    tag = "(e) $V_1$" if value else "(f) $q_1$"
    _landscape(fig, ax, slices.d1, slices.t, z, "$V_1$" if value else "$q_1$",
               f"{tag} over $(d_1, t)$, $d_2 = {D2:g}$, $v_1 = v_2 = {SPEED:g}$", value=value)  # fmt: skip
    ax.set_xlabel("$d_1$ [m]")
    ax.set_ylabel("$t_0$ [s]")


def _draw(fig, which: str, split, pick, game, zone, slices, spec=None) -> None:
    """Draw panel `which` into `fig` (in `spec`, a subplot spec, or the whole figure)."""
    spec = spec if spec is not None else fig.add_gridspec(1, 1)[0]
    if which == "b":
        sub = spec.subgridspec(2, 1, hspace=0.08)
        top = fig.add_subplot(sub[0])
        _panel_b((top, fig.add_subplot(sub[1], sharex=top)), split, pick, game)
        return
    ax = fig.add_subplot(spec)
    if which == "a":
        _panel_a(ax, split, pick, zone)
    elif which in ("c", "d"):
        _panel_dd(fig, ax, slices, "value" if which == "c" else "q")
    else:
        _panel_dt(fig, ax, slices, "value" if which == "e" else "q")


def _save(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", bbox_inches="tight")


def plot_figure2(
    dataset: Dataset,
    out: str | os.PathLike,
    *,
    grid: int = DEFAULT_GRID,
    split: str = "train",
    trajectories: int = 40,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Draw the paper's Fig. 2 panels (module docstring) from a dataset.

    **Arguments:**
    - `dataset`: a loaded dataset of the two-player intersection game (`load_dataset`).
    - `out`: a directory (gets `fig2.png`, the six panels `fig2a.png` ... `fig2f.png` and
      the slice cache `fig2_slices.npz`) or a `.png` path (the combined figure; the cache
      beside it as `<stem>_slices.npz`).
    - `grid`: points per slice axis (`2 grid^2` solves, once; then cached).
    - `split`: the split whose trajectories panels (a), (b) draw.
    - `trajectories`: how many of them (spread evenly over the split).
    - `progress`: passed to `nash_jax.solve` for the slice solves.

    **Returns:** a summary dict: `files` written, `cache` path, `from_cache`, `solved`
    (states), `converged`, `trajectories` drawn, and per slice the range of `V_1` and the
    fraction of grid points with `q_1 > 0`, `< 0`, `= 0`.

    **Raises:** `ValueError` for an unknown split, a split without converged states, a
    `grid < 2`, or a dataset of another game.
    """
    if split not in dataset.splits:
        raise ValueError(f"Fig. 2: no split {split!r} in {dataset.path} (splits: {sorted(dataset.splits)})")
    if isinstance(trajectories, bool) or not isinstance(trajectories, int) or trajectories < 1:
        raise ValueError(f"Fig. 2: `trajectories` must be an integer >= 1, got {trajectories!r}")
    game = dataset.game()
    data = dataset[split]
    pick = _pick(data, trajectories)
    if pick.size == 0:
        raise ValueError(f"Fig. 2: split {split!r} has no converged trajectory")
    stored = dataset.manifest["config"]["solver_options"]
    options = SolverOptions(**{**stored, "backtracking": tuple(stored["backtracking"])})
    out = Path(out)
    combined_only = out.suffix.lower() == ".png"
    cache = out.with_name(out.stem + "_slices.npz") if combined_only else out / "fig2_slices.npz"
    slices, from_cache = solve_slices(game, grid, options=options, cache=cache, progress=progress)
    zone = tuple(float(np.asarray(a)) for a in game.collision_zone())

    files = []
    fig = Figure(figsize=(15, 9.2), dpi=110)
    gs = fig.add_gridspec(2, 3, hspace=0.32, wspace=0.38, left=0.05, right=0.97, top=0.93, bottom=0.07)
    for k, which in enumerate(PANELS):
        _draw(fig, which, data, pick, game, zone, slices, gs[k // 3, k % 3])
    fig.suptitle(
        f"Equilibria of {dataset.path.name}: trajectories of split {split!r}; slices solved "
        f"on a {grid} x {grid} grid ({int(slices.converged.sum())}/{slices.converged.size} converged)",
        fontsize=10,
    )
    combined = out if combined_only else out / "fig2.png"
    _save(fig, combined)
    files.append(combined)
    if not combined_only:
        for which in PANELS:
            one = Figure(figsize=(5.4, 4.6), dpi=110, layout="constrained")
            _draw(one, which, data, pick, game, zone, slices)
            _save(one, out / f"fig2{which}.png")
            files.append(out / f"fig2{which}.png")

    def q_signs(q):
        q = q[np.isfinite(q)]
        n = max(q.size, 1)
        return {"q1>0": float(np.sum(q > 0) / n), "q1<0": float(np.sum(q < 0) / n), "q1=0": float(np.sum(q == 0) / n)}

    summary = {
        "files": [str(f) for f in files],
        "cache": str(cache),
        "from_cache": from_cache,
        "solved": int(slices.converged.size),
        "converged": int(slices.converged.sum()),
        "trajectories": int(pick.size),
    }
    for name in ("dd", "dt"):
        v = slices.landscape("value", name)
        summary[name] = {
            "V1_min": float(np.nanmin(v)) if np.isfinite(v).any() else float("nan"),
            "V1_max": float(np.nanmax(v)) if np.isfinite(v).any() else float("nan"),
            **q_signs(slices.landscape("q", name)),
        }
    return summary
