"""Saving and loading `Equilibria` as `.npz` files with JSON metadata.

A file holds one array per `Equilibria` field (same names), the guesses the solver started
from (`guesses`), and one JSON string `metadata` with the format tag, the package version,
the game's class and parameters, the solver options, the seed and anything else the caller
adds. Writes are atomic: the data go to a temporary file in the target's directory, which
then replaces the target (`os.replace`), so a crash never leaves a half-written file.
"""

import dataclasses
import datetime
import io
import json
import os
import tempfile
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from ._equilibria import Equilibria
from ._game import AbstractGame

FORMAT = "nash_jax.equilibria/1"
"""The `format` tag in the metadata of every file `save_equilibria` writes."""

FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Equilibria))
"""The `Equilibria` fields stored, in order."""


def _jsonable(value: Any) -> Any:
    """Arrays and numpy scalars as (nested) lists and Python numbers, for `json.dumps`."""
    if isinstance(value, (str, bool, int, float)) or value is None:
        return value
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return [_jsonable(v) for v in value]
    try:
        return np.asarray(value).tolist()
    except Exception:  # noqa: BLE001 - anything else is stored by name
        return repr(value)


def game_metadata(game: AbstractGame) -> dict[str, Any]:
    """The game's class, parameters (every dataclass field) and, where defined, its
    collision zone and initial-state box, as plain JSON values.

    **Arguments:**
    - `game`: the game that was solved.

    **Returns:** a dict with keys `class`, `params` and, if the game has them,
    `collision_zone` (`[lo, hi]`) and `initial_state_box` (`[lo, hi]`).
    """
    params = {f.name: _jsonable(getattr(game, f.name)) for f in dataclasses.fields(game)}
    out: dict[str, Any] = {"class": type(game).__name__, "params": params}
    from .games._intersection import IntersectionGame

    if isinstance(game, IntersectionGame):
        out["collision_zone"] = [float(np.asarray(a)) for a in game.collision_zone()]
    box = game.initial_state_box()
    if box is not None:
        out["initial_state_box"] = _jsonable(box)
    return out


def options_metadata(options: Any) -> dict[str, Any]:
    """`SolverOptions` (any dataclass) as a plain dict of its fields."""
    return {f.name: _jsonable(getattr(options, f.name)) for f in dataclasses.fields(options)}


def atomic_savez(path: Path, **arrays) -> None:
    """`np.savez` of `arrays` to `path`, written atomically (`atomic_write`)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write(Path(path), buf.getvalue())


def atomic_write(path: Path, data: bytes) -> None:
    """`data` to `path` via a temporary file in the same directory, fsync and `os.replace`
    (a reader sees the old file or the new one, never a partial one)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it 0600; give it a normal file's mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_equilibria(
    path: str | os.PathLike,
    eq: Equilibria,
    game: AbstractGame,
    options: Any,
    seed: int | None,
    *,
    guesses: Any = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write `eq` and its provenance to an `.npz` file, atomically.

    **Arguments:**
    - `path`: target file (parent directories are created); written as given, so name
      it `*.npz`.
    - `eq`: the `Equilibria` returned by `nash_jax.solve`.
    - `game`: the game that was solved (its parameters go into the metadata).
    - `options`: the `SolverOptions` used.
    - `seed`: the seed of the initial states, or `None`.
    - `guesses`: the `(G, P)` guesses used; default all tiers of `game.guess_controls()`.
    - `extra`: more JSON-serialisable metadata (e.g. wall time, command line).

    **Returns:** the path written.
    """
    from . import __version__

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if guesses is None:
        guesses = np.concatenate([np.asarray(t) for t in game.guess_controls()])
    arrays = {name: np.asarray(getattr(eq, name)) for name in FIELDS}
    arrays["guesses"] = np.asarray(guesses, dtype=float)
    metadata = {
        "format": FORMAT,
        "nash_jax_version": __version__,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "seed": seed,
        "game": game_metadata(game),
        "solver_options": options_metadata(options),
        **_jsonable(extra or {}),
    }
    arrays["metadata"] = np.asarray(json.dumps(metadata))
    atomic_savez(path, **arrays)
    return path


def load_equilibria(path: str | os.PathLike) -> tuple[Equilibria, dict[str, Any]]:
    """Read a file written by `save_equilibria`.

    **Arguments:**
    - `path`: the `.npz` file.

    **Returns:** `(eq, metadata)`: an `Equilibria` of numpy arrays and the metadata dict
    (with the saved guesses under `metadata["guesses"]`).

    **Raises:** `FileNotFoundError` if there is no such file; `ValueError` if it is not
    an equilibria file (no metadata, wrong format tag, a missing field), if an entry is
    damaged (it fails to inflate or its CRC-32 does not match), or if the arrays disagree
    in their number of states.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - np.load raises several types for a bad file
        raise ValueError(f"{path} is not an .npz file: {e}") from None
    with data:
        if "metadata" not in data.files:
            raise ValueError(f"{path} has no `metadata` entry: not written by nash-jax solve")
        # every entry's CRC-32 first (`np.savez` stores them uncompressed, and a damaged
        # `.npy` header would otherwise fail numpy's parser in its own ways), and no entry
        # of an unknown name (a damaged name in the zip index would hide an entry, which
        # the loader would then take for a field of an older version)
        unknown = sorted(set(data.files) - set(FIELDS) - {"metadata", "guesses"})
        if unknown:
            raise ValueError(f"{path}: unreadable (unknown entries {unknown})")
        try:
            with zipfile.ZipFile(path) as archive:
                damaged = archive.testzip()
        except (OSError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError, RuntimeError) as e:
            raise ValueError(f"{path}: unreadable ({e})") from None
        if damaged is not None:
            raise ValueError(f"{path}: unreadable (entry {damaged!r} fails its CRC-32 check)")
        try:  # reading an entry inflates it: a damaged one fails here
            metadata = json.loads(str(data["metadata"]))
            if not isinstance(metadata, dict):
                raise ValueError("the metadata is not a JSON object")
            if metadata.get("format") != FORMAT:
                raise ValueError(f"unknown format {metadata.get('format')!r}, expected {FORMAT!r}")
            arrays = {name: data[name] for name in FIELDS if name in data.files}
            guesses = data["guesses"].tolist() if "guesses" in data.files else None
        # zipfile raises NotImplementedError for a damaged compression method and
        # RuntimeError for a damaged flag that marks an entry encrypted
        except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error,
                NotImplementedError, RuntimeError) as e:  # fmt: skip
            raise ValueError(f"{path}: unreadable ({e})") from None
    missing = [name for name in FIELDS if name not in arrays and name not in _DERIVED]
    if missing:
        raise ValueError(f"{path} lacks the Equilibria field(s) {missing}")
    n = np.shape(arrays["x0"])[0] if np.ndim(arrays["x0"]) == 2 else None
    wrong = [k for k, a in arrays.items() if n is None or np.ndim(a) < 1 or np.shape(a)[0] != n]
    if wrong:
        raise ValueError(
            f"{path}: the arrays do not share one leading axis of states (x0 has shape "
            f"{np.shape(arrays['x0'])}; {', '.join(f'{k} {np.shape(arrays[k])}' for k in wrong)})"
        )
    if not any(name in arrays for name in SEARCH_FIELDS):
        arrays.update(_search_fields(arrays))  # written before they existed
    if "discretisation_error" not in arrays:  # not estimated before it existed
        arrays["discretisation_error"] = np.full(np.shape(arrays["converged"]), np.nan)
    if "steps_per_segment" not in arrays:  # not recorded before it existed
        arrays["steps_per_segment"] = np.zeros(np.shape(arrays["converged"]), dtype=np.int64)
    missing = [name for name in FIELDS if name not in arrays]
    if missing:
        raise ValueError(f"{path} lacks the Equilibria field(s) {missing}")
    eq = Equilibria(**arrays)
    if guesses is not None:
        metadata["guesses"] = guesses
    return eq, metadata


SEARCH_FIELDS = ("distinct", "confident", "guess_status", "guess_source")
"""The `Equilibria` fields files of older versions lack; `load_equilibria` derives them."""

_DERIVED = (*SEARCH_FIELDS, "discretisation_error", "steps_per_segment")
"""Fields `load_equilibria` fills in where a file of an older version lacks them."""


def _search_fields(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """`SEARCH_FIELDS` from the per-guess arrays of a file written before them: every
    start was a guess, a failed one that ran is reported out of iterations (older files
    did not say whether it diverged or stalled)."""
    from ._equilibria import GuessStatus
    from ._solver._solve import search_diagnostics

    ok = np.asarray(arrays["guess_converged"], dtype=bool)
    ran = np.asarray(arrays["guess_iterations"]) > 0
    status = np.where(ok, GuessStatus.CONVERGED,
                      np.where(ran, GuessStatus.MAX_ITERATIONS, GuessStatus.NOT_RUN))  # fmt: skip
    distinct, confident = search_diagnostics(ok, arrays["guess_values"], arrays["converged"])
    return {
        "distinct": distinct,
        "confident": confident,
        "guess_status": status.astype(np.int8),
        "guess_source": np.full(ok.shape, -1),
    }


def collision_zone_from_metadata(metadata: dict[str, Any]) -> tuple[float, float]:
    """The collision zone `(lo, hi)` of the saved game.

    For an `IntersectionGame` the game is rebuilt from its saved parameters
    (`nash_jax.games._intersection.intersection_from_params`) and asked for
    `collision_zone()`; for another class the zone stored at save time is used.

    **Arguments:**
    - `metadata`: the metadata returned by `load_equilibria`.

    **Returns:** `(lo, hi)` as floats.

    **Raises:** `ValueError` if the metadata has neither.
    """
    game = metadata.get("game", {})
    params = game.get("params", {})
    if game.get("class") == "IntersectionGame":
        from .games._intersection import intersection_from_params

        lo, hi = intersection_from_params(params).collision_zone()
        return float(lo), float(hi)
    if "collision_zone" in game:
        lo, hi = game["collision_zone"]
        return float(lo), float(hi)
    raise ValueError("the metadata holds no game parameters from which to get a collision zone")
