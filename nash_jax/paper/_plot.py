"""Trajectories of two-player equilibria in the `(d_1, d_2)` plane (the paper's Fig. 2a).

Matplotlib is used through its object interface (`matplotlib.figure.Figure`, rendered by
the Agg backend), so nothing here touches `pyplot`'s global state or needs a display.
"""

import os
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from .._equilibria import Equilibria

COLOR_BY = ("first", "guess")
"""Ways to colour the trajectories: who passes the intersection first, or winning guess."""

_FIRST_COLORS = {0: "tab:blue", 1: "tab:orange", -1: "tab:gray"}
_FIRST_LABELS = {0: "player 1 passes first", 1: "player 2 passes first", -1: "neither clears"}


def _positions(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`d_1`, `d_2` of states `(N, K, 4)`, each `(N, K)`."""
    states = np.asarray(states, dtype=float)
    if states.ndim != 3 or states.shape[-1] != 4:
        raise ValueError(
            f"expected two-player states of shape (N, K, 4), got {states.shape}"
        )
    return states[..., 0], states[..., 2]


def _exit_times(ts: np.ndarray, d: np.ndarray, hi: float) -> np.ndarray:
    """First time each trajectory's position reaches `hi` (linear interpolation); `inf`
    where it never does."""
    beyond = d >= hi
    k = np.argmax(beyond, axis=1)
    out = np.full(d.shape[0], np.inf)
    for n in np.flatnonzero(beyond.any(axis=1)):
        j = k[n]
        if j == 0:
            out[n] = ts[n, 0]
        else:
            d0, d1 = d[n, j - 1], d[n, j]
            w = (hi - d0) / (d1 - d0) if d1 != d0 else 1.0
            out[n] = ts[n, j - 1] + w * (ts[n, j] - ts[n, j - 1])
    return out


def passing_order(
    ts: np.ndarray, states: np.ndarray, zone: tuple[float, float]
) -> np.ndarray:
    """Which player clears the collision zone first.

    **Arguments:**
    - `ts`: time grids `(N, K)`.
    - `states`: two-player states `(N, K, 4)`.
    - `zone`: `(lo, hi)`, the collision zone of each road.

    **Returns:** int array `(N,)`: `0` if player 1 reaches `hi` first, `1` if player 2
    does, `-1` if neither reaches it within the horizon.
    """
    d1, d2 = _positions(states)
    ts = np.asarray(ts, dtype=float)
    t1, t2 = _exit_times(ts, d1, zone[1]), _exit_times(ts, d2, zone[1])
    order = np.where(t1 <= t2, 0, 1)
    return np.where(np.isinf(t1) & np.isinf(t2), -1, order)


def collides(states: np.ndarray, zone: tuple[float, float]) -> np.ndarray:
    """SPEC.md's collision test: both positions inside `[lo, hi]` at one grid point.

    **Arguments:**
    - `states`: two-player states `(N, K, 4)`.
    - `zone`: `(lo, hi)`.

    **Returns:** bool array `(N,)`.
    """
    d1, d2 = _positions(states)
    lo, hi = zone
    inside = (d1 >= lo) & (d1 <= hi) & (d2 >= lo) & (d2 <= hi)
    return inside.any(axis=1)


def plot_trajectories(
    eq: Equilibria,
    zone: tuple[float, float],
    out: str | os.PathLike,
    *,
    color_by: str = "first",
    guesses: Any = None,
    title: str | None = None,
) -> Path:
    """Draw converged equilibrium trajectories in the `(d_1, d_2)` plane to a PNG.

    The collision zone is the grey square `[lo, hi]^2`; a dot marks each initial state.
    Unconverged states are left out and counted in the title, with the number of drawn
    trajectories that enter the square (collisions).

    **Arguments:**
    - `eq`: two-player equilibria (numpy or JAX arrays).
    - `zone`: `(lo, hi)` of the collision zone, e.g. `game.collision_zone()`.
    - `out`: PNG path (parent directories are created).
    - `color_by`: `"first"` (which player clears the zone first) or `"guess"` (the
      winning initial guess).
    - `guesses`: the `(G, 2)` guesses, for the legend when `color_by="guess"`.
    - `title`: first title line; default a description of the figure.

    **Returns:** the path written.

    **Raises:** `ValueError` for an unknown `color_by`, or states that are not two-player.
    """
    if color_by not in COLOR_BY:
        raise ValueError(f"color_by must be one of {COLOR_BY}, got {color_by!r}")
    zone = (float(zone[0]), float(zone[1]))
    states = np.asarray(eq.states, dtype=float)
    ts = np.asarray(eq.ts, dtype=float)
    d1, d2 = _positions(states)
    converged = np.asarray(eq.converged, dtype=bool)
    keep = np.flatnonzero(converged)
    n_total, n_fail = converged.size, int((~converged).sum())

    fig = Figure(figsize=(6.4, 6.0), dpi=120)
    ax = fig.add_subplot()
    lo, hi = zone
    ax.add_patch(
        Rectangle((lo, lo), hi - lo, hi - lo, facecolor="0.6", edgecolor="0.3", alpha=0.6,
                  zorder=0)
    )  # fmt: skip
    handles: list[Any] = [Patch(facecolor="0.6", edgecolor="0.3", label="collision zone")]

    if color_by == "first":
        order = passing_order(ts, states, zone)
        colors = [_FIRST_COLORS[int(order[n])] for n in keep]
        for key in (0, 1, -1):
            count = int(np.sum(order[keep] == key))
            if count:
                handles.append(
                    Line2D([], [], color=_FIRST_COLORS[key],
                           label=f"{_FIRST_LABELS[key]} ({count})")
                )  # fmt: skip
    else:
        guess = np.asarray(eq.guess, dtype=int)
        n_guesses = int(np.asarray(eq.guess_converged).shape[1])
        cmap = [f"C{g % 10}" for g in range(n_guesses)]
        colors = [cmap[guess[n]] for n in keep]
        g_arr = None if guesses is None else np.asarray(guesses, dtype=float)
        for g in range(n_guesses):
            count = int(np.sum(guess[keep] == g))
            if count:
                what = "" if g_arr is None else " u=(" + ", ".join(f"{a:g}" for a in g_arr[g]) + ")"
                handles.append(Line2D([], [], color=cmap[g], label=f"guess {g}{what} ({count})"))

    lw = 1.2 if keep.size <= 50 else 0.6
    for n, c in zip(keep, colors):
        ax.plot(d1[n], d2[n], color=c, lw=lw, alpha=0.85, zorder=2)
    if keep.size:
        ax.scatter(d1[keep, 0], d2[keep, 0], s=8, color="k", zorder=3)
        handles.append(Line2D([], [], color="k", marker="o", ls="", ms=3, label="initial state"))

    n_coll = int(collides(states[keep], zone).sum()) if keep.size else 0
    head = title or "Open-loop Nash equilibria in the $(d_1, d_2)$ plane"
    ax.set_title(
        f"{head}\n{keep.size} of {n_total} states drawn, {n_fail} unconverged excluded, "
        f"{n_coll} collide",
        fontsize=10,
    )
    ax.set_xlabel("$d_1$ [m]")
    ax.set_ylabel("$d_2$ [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.9)
    fig.tight_layout()

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png")
    return out
