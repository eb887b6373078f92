"""The catalogue of games shipped with nash_jax: names, constructors, and rebuilding a
saved game from its metadata."""

import dataclasses
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import numpy as np

from .._game import AbstractGame, check_game
from .._x64 import enable_x64
from ._drones import DroneAngleGame, DroneAvoidanceGame, two_drones
from ._intersection import IntersectionGame, intersection, intersection_from_params
from ._lane_change import LaneChangeGame, lane_change
from ._linear_quadratic import LinearQuadraticGame, linear_quadratic
from ._narrow_road import NarrowRoadGame, narrow_road


def _three_player_intersection() -> IntersectionGame:
    return intersection(3)


CATALOGUE: dict[str, Callable[[], AbstractGame]] = {
    "intersection": intersection,
    "intersection3": _three_player_intersection,
    "linear_quadratic": linear_quadratic,
    "lane_change": lane_change,
    "narrow_road": narrow_road,
    "two_drones": two_drones,
}
"""Every catalogue game by name (`nash-jax solve --game NAME`): a no-argument
constructor of its default variant."""

GAME_CLASSES: dict[str, type] = {
    cls.__name__: cls
    for cls in (
        IntersectionGame, LinearQuadraticGame, LaneChangeGame, NarrowRoadGame, DroneAvoidanceGame,
        DroneAngleGame,
    )
}
"""The catalogue's game classes by class name (as `game_metadata` records them)."""


def catalogue_game(name: str) -> AbstractGame:
    """The default variant of the catalogue game `name` (`CATALOGUE`).

    **Raises:** `ValueError` naming the known names for an unknown one.
    """
    if name not in CATALOGUE:
        raise ValueError(f"unknown game {name!r}; the catalogue holds {', '.join(CATALOGUE)}")
    return CATALOGUE[name]()


def _static(value: Any) -> Any:
    """A JSON value of a static field back as the hashable Python value it was (lists as
    tuples, recursively)."""
    if isinstance(value, list):
        return tuple(_static(v) for v in value)
    return value


def game_from_metadata(meta: dict[str, Any]) -> AbstractGame:
    """The game whose class and parameters `nash_jax._io.game_metadata` recorded.

    An `IntersectionGame` is rebuilt by `intersection` (which validates its parameters);
    another catalogue class from its fields: static fields (sizes, index tuples, names)
    as they were, the rest as float64 arrays; then the game's sizes are checked.

    **Arguments:**
    - `meta`: `{"class": ..., "params": {...}}` as stored in a file's metadata, a dataset
      manifest or a model checkpoint.

    **Returns:** the game.

    **Raises:** `ValueError` for an unknown class or missing or unusable parameters.
    """
    if not isinstance(meta, dict) or not isinstance(meta.get("params"), dict):
        raise ValueError("the saved game metadata holds no parameters")
    name, params = meta.get("class"), meta["params"]
    if name == "IntersectionGame":
        return intersection_from_params(params)
    cls = GAME_CLASSES.get(name) if isinstance(name, str) else None
    if cls is None:
        raise ValueError(
            f"cannot rebuild a game of class {name!r}: only the catalogue's classes "
            f"({', '.join(GAME_CLASSES)}) are rebuilt from saved parameters"
        )
    enable_x64()
    fields = {}
    for f in dataclasses.fields(cls):
        if f.name not in params:
            if f.default is not dataclasses.MISSING:
                continue
            raise ValueError(f"the saved {name} parameters lack {f.name!r}")
        value = params[f.name]
        if f.metadata.get("static", False):
            fields[f.name] = _static(value)
        else:
            try:
                fields[f.name] = jnp.asarray(np.asarray(value, dtype=float))
            except (TypeError, ValueError):
                raise ValueError(f"the saved {name} parameter {f.name!r} is not numeric: {value!r}") from None
    try:
        game = cls(**fields)
    except (TypeError, ValueError) as e:
        raise ValueError(f"the saved {name} parameters are unusable ({e})") from None
    check_game(game, "game_from_metadata")
    return game

