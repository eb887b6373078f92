"""The game interface: players, owned state entries, dynamics, losses, bounds, horizon."""

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class AbstractGame(eqx.Module):
    """An N-player general-sum differential game on a finite horizon.

    Each player `i` has one scalar control `u_i` in the box
    `[control_lower[i], control_upper[i]]`, a running loss `l_i(x, u_i)` and a terminal
    loss `g_i(x)`; the joint state `x` evolves by `x' = f(x, u)`. Player `i` minimises
    `V_i = int_{t0}^{T} l_i dt + g_i(x(T))`.

    Subclasses are final and provide the abstract attributes and methods below. Everything
    else the solver needs (Hamiltonians, co-state dynamics, terminal co-states, the control
    law) is derived from them by autodiff in `nash_jax._pmp`.

    Conventions:
    - `running_loss(x, u)` returns all players' losses `(P,)`; entry `i` may depend on `u`
      only through `u[i]`.
    - `control_law` is `"quadratic"` when each `H_i` is concave quadratic in `u_i` and does
      not couple `u_i` to `u_{-i}` (control-affine dynamics, loss quadratic in `u_i`): the
      box-constrained maximiser is then exact in closed form. Otherwise `"projected"`: a
      fixed number of projected Newton iterations on each player's Hamiltonian.
    """

    n_players: eqx.AbstractVar[int]
    state_dim: eqx.AbstractVar[int]
    player_states: eqx.AbstractVar[tuple[tuple[int, ...], ...]]
    horizon: eqx.AbstractVar[Float[Array, ""]]
    control_lower: eqx.AbstractVar[Float[Array, " players"]]
    control_upper: eqx.AbstractVar[Float[Array, " players"]]
    control_law: eqx.AbstractClassVar[str]

    @abc.abstractmethod
    def dynamics(
        self, x: Float[Array, " state"], u: Float[Array, " players"]
    ) -> Float[Array, " state"]:
        """The joint dynamics `f(x, u)`."""

    @abc.abstractmethod
    def running_loss(
        self, x: Float[Array, " state"], u: Float[Array, " players"]
    ) -> Float[Array, " players"]:
        """The running losses `l_i(x, u_i)` of all players."""

    @abc.abstractmethod
    def terminal_loss(self, x: Float[Array, " state"]) -> Float[Array, " players"]:
        """The terminal losses `g_i(x)` of all players."""

    def guess_controls(self) -> tuple[Float[Array, "guesses players"], ...]:
        """Constant controls from which the solver starts Newton, in tiers: every state
        tries the first tier; a later tier runs only for the states with fewer than
        `SolverOptions.min_converged` converged starts (with the default 1: the states
        none of whose guesses converged).

        The default is one tier: every player at the centre of its box, all players at
        either bound, and each player alone at either bound. Games override it with
        families that cover their equilibrium types.
        """
        lo, hi = self.control_lower, self.control_upper
        mid = 0.5 * (lo + hi)
        rows = [mid, lo, hi]
        for i in range(self.n_players):
            rows.append(mid.at[i].set(hi[i]))
            rows.append(mid.at[i].set(lo[i]))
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
