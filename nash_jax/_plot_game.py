"""Trajectories of any game's equilibria against time: each player's own state entries
and controls (the plot `nash-jax solve --game NAME --plot` and `nash-jax plot` draw for
games other than the two-player intersection).

Matplotlib through its object interface (Agg), so nothing here touches `pyplot`'s state.
"""

import os
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ._equilibria import Equilibria
from ._game import AbstractCollisionGame, AbstractGame

MAX_DRAWN = 200
"""The most trajectories drawn (the first converged ones), so a large file stays legible."""


def plot_game_trajectories(
    eq: Equilibria, game: AbstractGame, path: str | os.PathLike, *, title: str | None = None
) -> Path:
    """Draw the converged equilibria of `eq` against time and save a PNG.

    One column per player: its own state entries (`game.player_states`) on top, its
    control entries (`game.player_controls`) below, every trajectory a thin line (up to
    `MAX_DRAWN`); for an `AbstractCollisionGame` the colliding trajectories in red.

    **Arguments:**
    - `eq`: the equilibria (`nash_jax.solve`'s result or a loaded file).
    - `game`: the game they solve (its player partition of states and controls).
    - `path`: the PNG to write (parent directories are created).
    - `title`: the figure's title (default: the game's class and the converged count).

    **Returns:** the path written.

    **Raises:** `ValueError` where no state converged or the arrays do not fit the game.
    """
    states, controls = np.asarray(eq.states, float), np.asarray(eq.controls, float)
    ts, converged = np.asarray(eq.ts, float), np.asarray(eq.converged, bool)
    if states.ndim != 3 or states.shape[-1] != game.state_dim or controls.shape[-1] != game.control_dim:
        raise ValueError(
            f"plot: the equilibria's states {states.shape} and controls {controls.shape} do not "
            f"fit the game ({game.state_dim} states, {game.control_dim} controls)"
        )
    rows = np.flatnonzero(converged)[:MAX_DRAWN]
    if rows.size == 0:
        raise ValueError("plot: no converged trajectory to draw")
    if isinstance(game, AbstractCollisionGame):
        from .data._grid import collisions

        collided = collisions(game, states[rows])
    else:
        collided = np.zeros(rows.size, dtype=bool)
    P = game.n_players
    fig = Figure(figsize=(4.2 * P, 6.0), layout="constrained")
    axes = fig.subplots(2, P, squeeze=False, sharex=True)
    for i in range(P):
        for row, (entries, data, name) in enumerate(
            ((game.player_states[i], states, "state"), (game.player_controls[i], controls, "control"))
        ):
            ax = axes[row, i]
            for c, j in enumerate(entries):
                colour = f"C{c}"
                for k, r in enumerate(rows):
                    ax.plot(ts[r], data[r, :, j], lw=0.6, alpha=0.5,
                            color="tab:red" if collided[k] else colour,
                            label=f"{name} {j}" if k == 0 else None)  # fmt: skip
            ax.set_title(f"player {i + 1}: {name}s")
            ax.legend(fontsize=7, loc="best")
        axes[1, i].set_xlabel("t (s)")
    n_collided = int(collided.sum())
    fig.suptitle(
        title
        or f"{type(game).__name__}: {int(converged.sum())} of {converged.size} converged"
        + (f", {n_collided} drawn colliding (red)" if n_collided else "")
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path
