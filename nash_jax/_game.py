"""The game interface: players, owned state entries, dynamics, losses, bounds, horizon."""

import abc

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float


class AbstractGame(eqx.Module):
    """An N-player general-sum differential game on a finite horizon.

    The controls of all players form one flat vector `u` of `m` entries in the box
    `[control_lower, control_upper]`; player `i` owns the entries `player_controls[i]`
    (its control `u_i` in R^{m_i}; by default one scalar control per player, entry `i`).
    Each player has a running loss `l_i(x, u)` and a terminal loss `g_i(x)`; the joint
    state `x` evolves by `x' = f(x, u)`, nonlinear in both. Player `i` minimises
    `V_i = int_{t0}^{T} l_i dt + g_i(x(T))`.

    Subclasses are final and provide the abstract attributes and methods below. Everything
    else the solver needs (Hamiltonians, co-state dynamics, terminal co-states, the control
    law) is derived from them by autodiff in `nash_jax._pmp`.

    Conventions:
    - `running_loss(x, u)` returns all players' losses `(P,)`; entry `i` may depend on `u`
      only through player `i`'s own entries `u[player_controls[i]]`.
    - `control_law` is `"quadratic"` when each `H_i` is concave quadratic in each of its
      own control entries with no cross terms (no `u_j u_k` term in any `H_i` for `j != k`:
      control-affine dynamics, a loss that is a sum of concave-quadratic terms per entry):
      the box-constrained maximiser is then exact in closed form (the unconstrained
      maximiser clipped to the box). Otherwise `"projected"`: a fixed number of projected
      Newton iterations on each player's Hamiltonian over its own entries (with the full
      Hessian block of a vector control on the entries off their bounds), which any
      Hamiltonian that is smooth and strictly concave in `u_i` satisfies to round-off.
    - `player_controls` is a property; a game with vector controls overrides it (a
      property too, not a field) with one tuple of entries per player, e.g.
      `((0, 1), (2, 3))` for two players with two controls each.
    """

    n_players: eqx.AbstractVar[int]
    state_dim: eqx.AbstractVar[int]
    player_states: eqx.AbstractVar[tuple[tuple[int, ...], ...]]
    horizon: eqx.AbstractVar[Float[Array, ""]]
    control_lower: eqx.AbstractVar[Float[Array, " controls"]]
    control_upper: eqx.AbstractVar[Float[Array, " controls"]]
    control_law: eqx.AbstractClassVar[str]

    @property
    def player_controls(self) -> tuple[tuple[int, ...], ...]:
        """The entries of the control vector `u` each player owns: one tuple per player,
        together a partition of `0..m-1`. The default is one scalar control per player
        (`((0,), (1,), ...)`)."""
        return tuple((i,) for i in range(self.n_players))

    @property
    def control_dim(self) -> int:
        """`m`, the length of the joint control vector `u` (of `control_lower`)."""
        return int(sum(len(c) for c in self.player_controls))

    @abc.abstractmethod
    def dynamics(
        self, x: Float[Array, " state"], u: Float[Array, " controls"]
    ) -> Float[Array, " state"]:
        """The joint dynamics `f(x, u)`."""

    @abc.abstractmethod
    def running_loss(
        self, x: Float[Array, " state"], u: Float[Array, " controls"]
    ) -> Float[Array, " players"]:
        """The running losses `l_i(x, u_i)` of all players."""

    @abc.abstractmethod
    def terminal_loss(self, x: Float[Array, " state"]) -> Float[Array, " players"]:
        """The terminal losses `g_i(x)` of all players."""

    def guess_controls(self) -> tuple[Float[Array, "guesses controls"], ...]:
        """Constant controls from which the solver starts Newton, in tiers: every state
        tries the first tier; a later tier runs only for the states with fewer than
        `SolverOptions.min_converged` converged starts (with the default 1: the states
        none of whose guesses converged).

        The default is one tier: every control at the centre of its box, all at either
        bound, each player alone with all its controls at either bound (the others at the
        centre) and, for a player with a vector control, each of its entries alone at
        either bound (e.g. swerving left or right at constant speed). Games override it
        with families that cover their equilibrium types.
        """
        lo, hi = self.control_lower, self.control_upper
        mid = 0.5 * (lo + hi)
        rows = [mid, lo, hi]
        for own in self.player_controls:
            entries = jnp.asarray(own)
            rows.append(mid.at[entries].set(hi[entries]))
            rows.append(mid.at[entries].set(lo[entries]))
            if len(own) > 1:
                for j in own:
                    rows.append(mid.at[j].set(hi[j]))
                    rows.append(mid.at[j].set(lo[j]))
        return (jnp.stack(rows),)

    def continuation(self) -> tuple["AbstractGame", ...]:
        """Easier games of the same structure leading to this one, easiest first, or `()`.

        `solve` runs its cold search on the first of them and carries every converged
        start through the others to this game (continuation, or homotopy, in the game's
        parameters): where this game's penalty is so sharp that Newton from constant
        controls rarely converges, the equilibria of a smoother game are close to its own.
        The games must have this game's class, state, players and static fields; only
        their array parameters may differ. The default is none.
        """
        return ()

    def initial_state_box(
        self,
    ) -> tuple[Float[Array, " state"], Float[Array, " state"]] | None:
        """The box of initial states the game is studied on, or `None` if unbounded."""
        return None


class AbstractCollisionGame(AbstractGame):
    """A game whose players can collide, with a test of a joint state for collision.

    The data layer uses it to count and reject colliding equilibria
    (`nash_jax.data.collisions`, `SplitSpec(reject_collisions=True)`), and plots draw
    colliding trajectories apart. What counts as a collision is the game's (two cars in
    the intersection's box, cars or drones closer than a threshold); it need not be the
    smooth penalty the losses use.
    """

    @abc.abstractmethod
    def in_collision(self, x: Float[Array, " state"]) -> Bool[Array, ""]:
        """Whether the joint state `x` is a collision (a traceable boolean scalar)."""


def check_game(game: AbstractGame, caller: str) -> None:
    """Raise `ValueError` naming `caller` where `game`'s declared sizes disagree: the
    control bounds must be finite `(m,)` arrays with `control_lower <= control_upper`,
    `player_controls` a partition of `0..m-1` with at least one entry per player, and
    `player_states` one tuple per player of entries in `0..n-1`."""
    P, n = game.n_players, game.state_dim
    owned = game.player_controls
    if len(owned) != P or any(len(c) == 0 for c in owned):
        raise ValueError(
            f"{caller}: the game's `player_controls` must hold one non-empty tuple per player "
            f"({P} players), got {owned!r}"
        )
    m = sum(len(c) for c in owned)
    if sorted(int(j) for c in owned for j in c) != list(range(m)):
        raise ValueError(
            f"{caller}: the game's `player_controls` must partition the control entries "
            f"0..{m - 1}, got {owned!r}"
        )
    lo, hi = (np.asarray(a, dtype=float) for a in (game.control_lower, game.control_upper))
    if lo.shape != (m,) or hi.shape != (m,):
        raise ValueError(
            f"{caller}: the game's `control_lower` and `control_upper` must have shape ({m},) "
            f"(one bound per control entry), got {lo.shape} and {hi.shape}"
        )
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
        raise ValueError(
            f"{caller}: the game's control bounds must be finite with control_lower <= "
            f"control_upper, got {lo} and {hi}"
        )
    if len(game.player_states) != P or any(
        not 0 <= int(j) < n for c in game.player_states for j in c
    ):
        raise ValueError(
            f"{caller}: the game's `player_states` must hold one tuple of state entries in "
            f"0..{n - 1} per player, got {game.player_states!r}"
        )


def check_start(caller: str, game: AbstractGame, x0, t0) -> tuple[np.ndarray, float, float]:
    """One initial state and time of `game` for a host-side (NumPy) solver: `(x0, t0, T)`
    as floats, or a ValueError naming `caller` and the bad argument with its accepted
    range."""
    x0 = np.asarray(x0, dtype=float)
    n = game.state_dim
    if x0.shape != (n,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"{caller}: `x0` must be a finite ({n},) array, got {x0!r}")
    T = float(np.asarray(game.horizon))
    t0 = float(t0)
    if not 0.0 <= t0 < T:
        raise ValueError(f"{caller}: `t0` must lie in [0, T={T}), got {t0}")
    return x0, t0, T
