"""The catalogue of intersection-game variants the search is measured on
(`benchmarks/robustness.py`, `benchmarks/authors_data.py`), and solving a variant whose
target speed is each player's own initial speed (the authors' Value_Appro_Game data)."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import nash_jax

X0_BOX = (np.array([15.0, 18.0, 15.0, 18.0]), np.array([20.0, 25.0, 20.0, 25.0]))
WIDE_D_BOX = (np.array([15.0, 18.0, 15.0, 18.0]), np.array([30.0, 25.0, 30.0, 25.0]))
WIDE_V_BOX = (np.array([15.0, 10.0, 15.0, 10.0]), np.array([20.0, 30.0, 20.0, 30.0]))


@dataclasses.dataclass(frozen=True)
class Variant:
    """One game variant: `intersection(**params)` on the initial-state box `box`;
    `own_speed`: each player's target speed is its own initial speed."""

    name: str
    params: dict
    box: tuple = X0_BOX
    own_speed: bool = False

    def game(self) -> nash_jax.IntersectionGame:
        return nash_jax.intersection(**self.params)


CATALOGUE = (
    Variant("paper (default)", {}),
    Variant("gamma 10", dict(gamma=10.0)),
    Variant("gamma 20", dict(gamma=20.0)),
    Variant("gamma 40", dict(gamma=40.0)),
    Variant("theta (1, 1)", dict(theta=1.0)),
    Variant("theta (1, 5)", dict(theta=[1.0, 5.0])),
    Variant("shared, theta (5, 5)", dict(penalty="shared")),
    Variant("shared, theta (1, 1)", dict(penalty="shared", theta=1.0)),
    Variant("shared, theta (1, 5)", dict(penalty="shared", theta=[1.0, 5.0])),
    Variant("shared (5, 5), vbar own v(0)", dict(penalty="shared"), own_speed=True),
    Variant("vbar (16, 22)", dict(vbar=[16.0, 22.0])),
    Variant("d in [15, 30]", {}, WIDE_D_BOX),
    Variant("v in [10, 30]", {}, WIDE_V_BOX),
    Variant("gamma 20, shared (1, 5), d in [15, 30]",
            dict(gamma=20.0, penalty="shared", theta=[1.0, 5.0]), WIDE_D_BOX),  # fmt: skip
)


def selected(only, parser, *, own_speed: bool = True) -> list[Variant]:
    """The catalogue's variants named in `only` (all where `only` is empty or None),
    without the own-speed ones unless `own_speed`; an unknown name is the `argparse`
    parser's error, with the catalogue's names."""
    unknown = set(only or ()) - {v.name for v in CATALOGUE}
    if unknown:
        parser.error(f"--only: no variant named {sorted(unknown)}; the catalogue: {[v.name for v in CATALOGUE]}")
    return [v for v in CATALOGUE if (own_speed or not v.own_speed) and (not only or v.name in only)]


def with_own_speed(game: nash_jax.IntersectionGame, x0: np.ndarray) -> nash_jax.IntersectionGame:
    """`game` with each player's target speed `vbar_i` set to its speed in `x0`."""
    return eqx.tree_at(lambda g: g.vbar, game, jnp.asarray(np.asarray(x0)[1::2], game.vbar.dtype))


def solve_variant(game, x0: np.ndarray, own_speed: bool, **kwargs) -> nash_jax.Equilibria:
    """`nash_jax.solve(game, x0, **kwargs)`; with `own_speed`, one solve per state of the
    game whose target speeds are that state's initial speeds (the games differ only in
    array values, so every solve reuses the compiled programs; a batch of one state has
    no neighbours for the warm starts)."""
    if not own_speed:
        return nash_jax.solve(game, x0, **kwargs)
    eqs = [nash_jax.solve(with_own_speed(game, x), x, **kwargs) for x in np.asarray(x0)]
    return jax.tree.map(lambda *a: np.concatenate([np.asarray(b) for b in a]), *eqs)


def totals(eq) -> np.ndarray:
    """Each state's `V_1 + V_2` of an `Equilibria` (`inf` where it did not converge)."""
    return np.where(np.asarray(eq.converged), np.asarray(eq.values).sum(axis=1), np.inf)


def excess(totals: np.ndarray, best: np.ndarray) -> np.ndarray:
    """Relative excess `(total - best) / max(|best|, 1)` of each state's `V_1 + V_2` over
    the best known (`inf` where `totals` has none, NaN where nothing is known). The floor
    of one unit of cost keeps sums near zero (players already at their target speeds,
    out of each other's way) from turning roundoff into large relative differences."""
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (totals - best) / np.maximum(np.abs(best), 1.0)
    return np.where(np.isfinite(best), np.where(np.isfinite(totals), out, np.inf), np.nan)


AS_GOOD_RTOL = 1e-3
"""A search is as good as the best known on a state when its `V_1 + V_2` is within this
relative tolerance of it (`excess`), or lower."""
