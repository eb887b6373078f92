"""Equilibrium datasets: named splits of Latin-hypercube states, solved at `t0 = 0`,
stored as hashed `.npz` shards plus a JSON manifest, resumable (docs/DATASETS.md).

Layout of a dataset directory:

- `manifest.json`: format tag, the configuration (package and JAX versions, game class and
  parameters, solver options, batch size, shard size, sample times, split specs with their
  seeds, the co-state structure fit) and, per split, the rounds drawn, the counts
  (candidates, kept, failed, collided, surplus), the `x0` of every state that did not
  converge, and the shard list with each shard's SHA-256 and counts.
- `<split>-<k>.npz`: shard `k` of a split, the states `[start, start + count)` of one
  round's Latin-hypercube sample, every candidate with its `status` (kept or why not) and,
  in format `nash_jax.dataset/2`, the fitted co-state structure (`structure_y`, ...).

A shard's content is a function of the configuration and its place in the plan only (one
`nash_jax.solve` call on exactly its states), so shards can be solved in any order and by
several processes (`jax.distributed`): which kept candidates of a `fill` split are surplus
depends on the shards before it and is recorded in the manifest, not in the shard.

Every file is written atomically (temporary file in the same directory, then
`os.replace`), and shards are byte-deterministic (fixed zip timestamps, sorted entries), so
a shard's hash depends only on its content.
"""

import dataclasses
import hashlib
import io
import json
import math
import os
import re
import time
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from .._equilibria import Equilibria
from .._game import AbstractCollisionGame, AbstractGame
from .._io import atomic_write as _atomic_write, game_metadata, options_metadata
from .._sampling import latin_hypercube
from .._solver._solve import SolverOptions, solve
from ..games._intersection import IntersectionGame
from ._grid import _samples, collisions, cost_to_go, default_times
from ._structure import AMPLITUDE_TOL, TIME_TOL, fit_costate_structure, interaction_type

FORMAT_1 = "nash_jax.dataset/1"
"""The first format: shards without the co-state structure arrays (still read)."""
FORMAT = "nash_jax.dataset/2"
"""The `format` tag of every manifest and shard `generate_dataset` writes: format 1 plus
the co-state structure arrays in every shard (for games with that structure), the config
hash in every shard's `meta`, and surplus recorded in the manifest (the shard's `status`
is the candidate's own outcome)."""
FORMATS = (FORMAT_1, FORMAT)
"""The formats `load_dataset` reads."""

MANIFEST = "manifest.json"

KEPT, NOT_CONVERGED, COLLISION, SURPLUS = 0, 1, 2, 3
"""`status` codes of a candidate state (as `load_dataset` returns them)."""
STATUS_NAMES = {KEPT: "kept", NOT_CONVERGED: "not_converged", COLLISION: "collision", SURPLUS: "surplus"}

NO_TYPE = -1
"""`interaction_type` of a candidate that did not converge (its `structure_*` arrays are
NaN), or of every candidate of a game with other than two players."""

STRUCTURE_FIELDS = (
    "structure_y",
    "structure_relative_error",
    "structure_max_control_error",
    "interaction_type",
)
"""The co-state structure arrays of a format-2 shard (docs/DATASETS.md)."""

POLL_SECONDS = 1.0
"""How often a process of a multi-process `generate_dataset` looks for the shards of the
others (and process 0's final manifest)."""

MAX_ROUNDS = 50
"""Rounds of drawing a `fill` split may take before `generate_dataset` gives up."""

EQUILIBRIA_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Equilibria))

PAPER_SEEDS = {"train": 1573, "acquisition": 1000, "test": 575, "validation": 400}
"""The default seed of each split (its paper size, so the seeds are distinct and easy to
remember)."""


@dataclasses.dataclass(frozen=True)
class SplitSpec:
    """One named split.

    - `name`: lower-case letters, digits, `_` (it names the shard files).
    - `size`: states requested, `>= 1`.
    - `seed`: seed of round 0's Latin-hypercube sample (`latin_hypercube(game, size,
      seed)`); later rounds use `round_seed(seed, r)`.
    - `reject_collisions`: a converged state whose equilibrium collides
      (`nash_jax.data.collisions`) is not kept.
    - `fill`: keep drawing rounds until `size` states are kept. Without it the split has
      the states of round 0 that were kept (non-converged ones are excluded and recorded).
    """

    name: str
    size: int
    seed: int
    reject_collisions: bool = False
    fill: bool = False

    def __post_init__(self):
        if not isinstance(self.name, str) or not re.fullmatch(r"[a-z0-9_]+", self.name):
            raise ValueError(f"SplitSpec: `name` must match [a-z0-9_]+, got {self.name!r}")
        for field in ("size", "seed"):
            v = getattr(self, field)
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if field == "size" else 0):
                need = ">= 1" if field == "size" else ">= 0"
                raise ValueError(f"SplitSpec {self.name!r}: `{field}` must be an integer {need}, got {v!r}")


def paper_splits(
    train: int = 1573,
    acquisition: int = 1000,
    test: int = 575,
    validation: int = 400,
    seeds: dict[str, int] | None = None,
) -> tuple[SplitSpec, ...]:
    """SPEC.md's four splits: training pool, acquisition pool, test (only collision-free
    equilibria, drawn until `test` are kept) and validation; sizes configurable.

    **Arguments:**
    - `train`, `acquisition`, `test`, `validation`: sizes (SPEC.md's by default).
    - `seeds`: seed per split name; default `PAPER_SEEDS`.

    **Returns:** a tuple of `SplitSpec` for `generate_dataset`.
    """
    s = {**PAPER_SEEDS, **(seeds or {})}
    return (
        SplitSpec("train", train, s["train"]),
        SplitSpec("acquisition", acquisition, s["acquisition"]),
        SplitSpec("test", test, s["test"], reject_collisions=True, fill=True),
        SplitSpec("validation", validation, s["validation"]),
    )


def round_seed(seed: int, r: int) -> int:
    """The Latin-hypercube seed of round `r` of a split with seed `seed`: `seed` itself for
    `r = 0`, else the first 32-bit word of `numpy.random.SeedSequence([seed, r])`."""
    if r == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed), int(r)]).generate_state(1, dtype=np.uint32)[0])


# ----------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An `.npz` archive (readable by `np.load`) whose bytes depend only on the arrays:
    entries sorted by name, fixed timestamps, deflate."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asarray(arrays[name]), allow_pickle=False)
    return buf.getvalue()


def _write_shard(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """Write one shard atomically; return its SHA-256 (hex)."""
    data = _npz_bytes(arrays)
    _atomic_write(path, data)
    return hashlib.sha256(data).hexdigest()


def _write_manifest(root: Path, manifest: dict) -> None:
    _atomic_write(root / MANIFEST, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())


def _read_manifest(root: Path) -> dict:
    path = root / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"no dataset manifest at {path}")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not a valid JSON manifest: {e}") from None
    if not isinstance(manifest, dict) or manifest.get("format") not in FORMATS:
        got = manifest.get("format") if isinstance(manifest, dict) else None
        raise ValueError(f"{path}: unknown format {got!r}, expected one of {list(FORMATS)}")
    for key in ("config", "splits"):
        if not isinstance(manifest.get(key), dict):
            raise ValueError(f"{path}: not a nash_jax dataset manifest (no `{key}` object)")
    for name, record in manifest["splits"].items():
        if not isinstance(record, dict) or not isinstance(record.get("shards", []), list):
            raise ValueError(f"{path}: split {name!r} is not a manifest record")
    return manifest


LOCK = ".lock"
"""The file of a dataset directory that `generate_dataset` locks (`fcntl.flock`) while it
checks the directory's configuration against its own and claims the directory for it."""

STALE_TEMPORARY_SECONDS = 600.0
"""A temporary file (`.NAME.*.tmp`, from an atomic write) this much older than now was left
by a killed process (the writes themselves take far less); `generate_dataset` removes it."""


def _claim(root: Path, manifest: dict) -> None:
    """Check that `root` holds no dataset of another configuration or format, and, where it
    holds none yet, write `manifest` (no shards yet) as its manifest, all under an
    exclusive `fcntl` lock of `root / LOCK`: of two runs started together on one directory
    with different configurations, the second is refused (`ValueError`) instead of both
    writing shards. Runs of the same configuration join: every shard is a function of the
    configuration and its place in the plan, written atomically, so they write the same
    bytes. Stale temporary files of killed writers are removed."""
    import fcntl

    if root.exists() and not root.is_dir():
        raise ValueError(f"generate_dataset: {root} exists and is not a directory")
    root.mkdir(parents=True, exist_ok=True)
    with open(root / LOCK, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            now = time.time()
            for tmp in root.glob(".*.tmp"):
                try:
                    if now - tmp.stat().st_mtime > STALE_TEMPORARY_SECONDS:
                        tmp.unlink()
                except FileNotFoundError:  # another process removed or renamed it
                    pass
            if not (root / MANIFEST).exists():
                _write_manifest(root, manifest)
                return
            old = _read_manifest(root)
            if old["format"] != FORMAT:
                raise ValueError(
                    f"generate_dataset: {root} holds a dataset of format {old['format']!r} "
                    f"(shards without the co-state structure arrays); this version writes "
                    f"{FORMAT!r} and never mixes the two in one dataset. The old dataset stays "
                    "readable with load_dataset; generate into a new directory"
                )
            diff = _differences(old.get("config"), manifest["config"])
            if diff:
                raise ValueError(
                    f"generate_dataset: {root} holds a dataset of another configuration "
                    f"({'; '.join(diff)}); use a new directory"
                )
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _config_sha256(config: dict) -> str:
    """SHA-256 of the configuration's canonical JSON (sorted keys), stored in every
    format-2 shard's `meta`."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


def _plain(value: Any) -> Any:
    """JSON round trip: tuples become lists, as they are in a stored manifest."""
    return json.loads(json.dumps(value))


def _differences(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted paths where two JSON values differ (a: stored, b: given)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{prefix}{k} ({'missing in dataset' if k not in a else 'not given'})")
            else:
                out += _differences(a[k], b[k], f"{prefix}{k}.")
        return out
    if a != b:
        return [f"{prefix.rstrip('.')}: {a!r} (dataset) vs {b!r} (given)"]
    return []


# ----------------------------------------------------------------------------------------
# Generation
# ----------------------------------------------------------------------------------------


def _default_sample_times(game, options, on_grid) -> np.ndarray:
    """The paper's `0, 0.1, ..., T` where those are points of the solver's grid (the
    intersection's `T = 3`), else the segment boundaries `T k / num_segments` (always on
    the grid, e.g. for a horizon of 4 s)."""
    T = float(game.horizon)
    count = T / 0.1
    if abs(count - round(count)) <= 1e-9:
        times = default_times(game)
        if on_grid(times).all():
            return times
    return default_times(game, T / options.num_segments)


def _has_structure(game: AbstractGame) -> bool:
    """Whether the game's co-states have the paper's structure: the intersection game's
    (`fit_costate_structure` fits its piecewise form, derived for that game)."""
    return isinstance(game, IntersectionGame)


def _structure_config(game: AbstractGame) -> dict | None:
    """How the shards' co-state structure is fitted (part of the configuration), or `None`
    for a game without that structure (its shards hold no structure arrays)."""
    if not _has_structure(game):
        return None
    return {
        "fit": "fit_costate_structure",
        "terminal": "fit",
        "tol": AMPLITUDE_TOL,
        "time_tol": TIME_TOL,
    }


def _config(game, splits, times, options, batch_size, shard_size) -> dict:
    from .. import __version__

    return _plain(
        {
            "nash_jax_version": __version__,
            "jax_version": jax.__version__,
            "game": game_metadata(game),
            "solver_options": options_metadata(options),
            "batch_size": batch_size,
            "shard_size": shard_size,
            "t0": 0.0,
            "times": [float(t) for t in times],
            "splits": [dataclasses.asdict(s) for s in splits],
            "structure": _structure_config(game),
        }
    )


def _structure_arrays(eq, game, converged, cfg: dict) -> dict[str, np.ndarray]:
    """The co-state structure arrays of a shard: the fit of every candidate's trajectory,
    NaN (`interaction_type` `NO_TYPE`) where it did not converge."""
    fit = fit_costate_structure(
        eq.ts, eq.costates, eq.controls, game, tol=cfg["tol"], terminal=cfg["terminal"]
    )
    y = np.array(fit.y)
    relative = np.array(fit.relative_error)
    worst = np.max(fit.control_error, axis=1)  # (S, P)
    if y.shape[1] == 2:
        types = interaction_type(fit.y, fit.t0, tol=cfg["tol"], time_tol=cfg["time_tol"])
    else:
        types = np.full(len(y), NO_TYPE)
    y[~converged] = np.nan
    relative[~converged] = np.nan
    worst[~converged] = np.nan
    types = np.where(converged, types, NO_TYPE).astype(np.int8)
    return {
        "structure_y": y,
        "structure_relative_error": relative,
        "structure_max_control_error": worst,
        "interaction_type": types,
    }


def _solve_shard(game, x0, times, options, batch_size, spec, meta, structure) -> dict[str, np.ndarray]:
    """Solve one shard's states, classify them and fit their co-state structure; the
    arrays of its file. `status` is each candidate's own outcome (`KEPT`, `NOT_CONVERGED`,
    `COLLISION`): whether a kept one is surplus is decided by the manifest."""
    eq = jax.tree.map(np.asarray, solve(game, x0, 0.0, options=options, batch_size=batch_size))
    V = cost_to_go(eq, game)
    grid = _samples(eq, game, times, V)
    converged = np.asarray(eq.converged, dtype=bool)
    collided = collisions(game, eq.states) if isinstance(game, AbstractCollisionGame) else np.zeros(len(x0), bool)
    status = np.full(len(x0), KEPT, dtype=np.int8)
    status[~converged] = NOT_CONVERGED
    if spec.reject_collisions:
        status[converged & collided] = COLLISION
    V[~converged] = np.nan
    arrays = {name: np.asarray(getattr(eq, name)) for name in EQUILIBRIA_FIELDS}
    arrays.update(
        status=status,
        collision=np.asarray(collided, dtype=bool),
        cost_to_go=V,
        grid_index=grid.index,
        grid_states=grid.states,
        grid_values=grid.values,
        grid_costates=grid.costates,
        grid_controls=grid.controls,
        draw_round=np.full(len(x0), meta["round"], dtype=np.int64),
        draw_index=meta["start"] + np.arange(len(x0), dtype=np.int64),
        meta=np.asarray(json.dumps(meta, sort_keys=True)),
    )
    if structure is not None:
        arrays.update(_structure_arrays(eq, game, converged, structure))
    return arrays


def _shard_meta(plan: dict, config: dict, config_sha: str) -> dict:
    return {"format": FORMAT, "config_sha256": config_sha, **plan,
            "times": config["times"], "game": config["game"]}  # fmt: skip


def _existing_shard(path: Path, meta: dict, x0: np.ndarray, structure: bool) -> np.ndarray | None:
    """The `status` of a shard file already on disk that is intact and is the planned
    shard of this configuration, else `None` (then it is solved again).

    Checked: every zip entry's CRC-32 (`zipfile.testzip`), the stored `meta` equal to the
    planned one (format, configuration hash, split, shard, round, seed, start, count,
    times, game), `x0` equal to the planned states, and the structure arrays present
    where the configuration has them. The manifest's hash is not needed, so a shard
    written just before a kill, or by another process, is recognised too."""
    if not path.is_file():
        return None
    try:
        with zipfile.ZipFile(path) as zf:
            if zf.testzip() is not None:
                return None
        with np.load(path, allow_pickle=False) as data:
            if json.loads(str(data["meta"])) != _plain(meta):
                return None
            if not np.array_equal(data["x0"], x0):
                return None
            if structure and not set(STRUCTURE_FIELDS) <= set(data.files):
                return None
            status = np.asarray(data["status"])
    except Exception:  # noqa: BLE001 - an unreadable shard is solved again
        return None
    if status.shape != (len(x0),) or not np.isin(status, (KEPT, NOT_CONVERGED, COLLISION)).all():
        return None
    return status


def shard_owner(index: int, process_count: int) -> int:
    """The process that solves the `index`-th shard of the plan when `process_count`
    processes generate a dataset together: `index mod process_count`.

    The plan numbers shards in the order they are drawn: first round 0 of every split (in
    the order of `splits`), then each further round of the `fill` splits. Every process
    computes the same plan, so they agree without talking to each other.

    **Arguments:**
    - `index`: the shard's position in the plan, `>= 0`.
    - `process_count`: the number of processes, `>= 1`.

    **Returns:** the owning process index in `[0, process_count)`.
    """
    if process_count < 1 or index < 0:
        raise ValueError(
            f"shard_owner: need index >= 0 and process_count >= 1, got {index}, {process_count}"
        )
    return index % process_count


def _processes(process) -> tuple[int, int]:
    if process is None:
        return jax.process_index(), jax.process_count()
    ok = (
        isinstance(process, (tuple, list))
        and len(process) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in process)
        and process[1] >= 1
        and 0 <= process[0] < process[1]
    )
    if not ok:
        raise ValueError(
            f"generate_dataset: `process` must be (index, count) with 0 <= index < count, "
            f"got {process!r}"
        )
    return int(process[0]), int(process[1])


def _wait(what: str, ready: Callable[[], Any], timeout: float | None) -> Any:
    """Poll `ready()` every `POLL_SECONDS` until it returns something other than `None`."""
    start = time.monotonic()
    while True:
        out = ready()
        if out is not None:
            return out
        if timeout is not None and time.monotonic() - start > timeout:
            raise TimeoutError(f"generate_dataset: gave up waiting for {what} after {timeout} s")
        time.sleep(POLL_SECONDS)


@dataclasses.dataclass
class _Shard:
    """One planned shard: its plan entry, states, owner and (once known) status."""

    plan: dict
    x0: np.ndarray
    owner: int
    status: np.ndarray | None = None
    sha256: str | None = None
    skipped: bool = False


def generate_dataset(
    path: str | os.PathLike,
    game: AbstractGame,
    splits: Sequence[SplitSpec] | None = None,
    *,
    times=None,
    options: SolverOptions = SolverOptions(),
    batch_size: int | None = 512,
    shard_size: int = 256,
    log: Callable[[str], None] | None = None,
    progress: Callable[[dict], None] | None = None,
    process: tuple[int, int] | None = None,
    wait_timeout: float | None = None,
) -> dict:
    """Solve the equilibria of every split's Latin-hypercube states at `t0 = 0` and store
    them, with their samples on `times` and their fitted co-state structure, as shards
    plus a manifest in the directory `path`.

    Per split, round 0 is `latin_hypercube(game, spec.size, spec.seed)`. For a `fill`
    split, round `r >= 1` draws `ceil(deficit / shard_size) * shard_size` more states
    (seed `round_seed(spec.seed, r)`) until `spec.size` are kept; states beyond that count
    are solved but marked `surplus`. Each round is cut into shards of `shard_size`
    consecutive states; each shard is one `nash_jax.solve` call on exactly its states (its
    batches split over all local devices, see `solve`), so its content depends on nothing
    that ran before it. Round 0 of every split is solved first, then the further rounds.
    For a game with the paper's co-state structure (`nash_jax.intersection()`), every
    shard also holds `fit_costate_structure` of its trajectories (`structure_y`,
    `structure_relative_error`, `structure_max_control_error`, `interaction_type`).

    Several processes: under `jax.distributed` (`jax.process_count() > 1`), or with
    `process=(k, n)`, every process runs this function with the same arguments on the same
    (shared) directory; shard `j` of the plan is solved by process `shard_owner(j, n)`,
    the others wait for its file. Process 0 writes the manifest (after each shard it has
    seen, and once every shard exists); the others return once that final manifest is on
    disk.

    Resume: rerunning with the same arguments on the same directory skips every planned
    shard whose file is intact and holds the planned states of this configuration
    (`meta`, `x0`, zip CRCs), and solves the rest; the result equals an uninterrupted
    run's. A different configuration, or a dataset of the older format
    `nash_jax.dataset/1` (no structure arrays), on an existing directory is refused.

    **Arguments:**
    - `path`: dataset directory (created).
    - `game`: the game, e.g. `nash_jax.intersection()`; it needs `initial_state_box()`
      (and `collision_zone()` for a split with `reject_collisions`).
    - `splits`: `SplitSpec`s, default `paper_splits()`.
    - `times`: sample times, default `default_times(game)` (`0, 0.1, ..., T`) where those
      lie on the solver's grid, else the segment boundaries `T k / num_segments`.
    - `options`, `batch_size`: passed to `nash_jax.solve`.
    - `shard_size`: states per shard, `>= 1`.
    - `log`: optional callback for one line of progress per shard.
    - `progress`: optional callback, for each shard once its counts are final, with its
      manifest entry (`split`, `count`, `kept`, `failed`, `collided`, `surplus`, ...),
      `skipped` (already present) and `process` (the process that solved it).
    - `process`: `(index, count)` of this process among those generating the dataset
      together; default `(jax.process_index(), jax.process_count())`.
    - `wait_timeout`: seconds a process waits for another's shard (or the final manifest)
      before `TimeoutError`; default `None`, no limit.

    **Returns:** the manifest (as written to `manifest.json`).

    **Raises:** `ValueError` for invalid arguments or a directory holding a dataset of
    another configuration or format; `RuntimeError` if a `fill` split is not filled in
    `MAX_ROUNDS` rounds (the manifest then records what was done); `TimeoutError` (several
    processes, with `wait_timeout`).
    """
    root = Path(path)
    splits = paper_splits() if splits is None else tuple(splits)
    if not splits or not all(isinstance(s, SplitSpec) for s in splits):
        raise ValueError("generate_dataset: `splits` must be a non-empty sequence of SplitSpec")
    names = [s.name for s in splits]
    if len(set(names)) != len(names):
        raise ValueError(f"generate_dataset: split names must be distinct, got {names}")
    if isinstance(shard_size, bool) or not isinstance(shard_size, int) or shard_size < 1:
        raise ValueError(f"generate_dataset: `shard_size` must be an integer >= 1, got {shard_size!r}")
    if any(s.reject_collisions for s in splits) and not isinstance(game, AbstractCollisionGame):
        raise ValueError(
            f"generate_dataset: {type(game).__name__} is not an AbstractCollisionGame (no "
            "`in_collision`), needed by a split with `reject_collisions`"
        )
    if wait_timeout is not None and not wait_timeout > 0:
        raise ValueError(f"generate_dataset: `wait_timeout` must be None or > 0, got {wait_timeout!r}")
    T = float(game.horizon)
    steps = options.num_segments * options.steps_per_segment

    def grid_points(times):
        return np.abs(times * steps / T - np.rint(times * steps / T)) * T / steps <= 1e-9

    if times is None:
        times = _default_sample_times(game, options, grid_points)
    times = np.atleast_1d(np.asarray(times, dtype=float))
    on_grid = grid_points(times)
    if times.ndim != 1 or times.size == 0 or np.any(times < 0) or np.any(times > T) or not on_grid.all():
        raise ValueError(
            f"generate_dataset: `times` must be a non-empty vector of points of the solver's "
            f"grid on [0, {T}] (spacing T / {steps}), got {times}"
        )
    me, count = _processes(process)
    writer = me == 0
    say = log or (lambda _msg: None)
    config = _config(game, splits, times, options, batch_size, shard_size)
    config_sha = _config_sha256(config)
    structure = config["structure"]

    manifest = {"format": FORMAT, "config": config, "splits": {}}
    records: dict[str, dict] = {}
    planned: dict[str, list[_Shard]] = {}
    for spec in splits:
        records[spec.name] = {
            "requested": spec.size,
            "seed": spec.seed,
            "reject_collisions": spec.reject_collisions,
            "fill": spec.fill,
            "complete": False,
            "candidates": 0,
            "kept": 0,
            "failed": 0,
            "collided": 0,
            "surplus": 0,
            "failed_x0": [],
            "rounds": [],
            "shards": [],
        }
        manifest["splits"][spec.name] = records[spec.name]
        planned[spec.name] = []
    _claim(root, manifest)
    specs = {spec.name: spec for spec in splits}
    next_index = 0  # position in the plan, for `shard_owner`

    def draw(spec: SplitSpec, r: int) -> list[_Shard]:
        nonlocal next_index
        record = records[spec.name]
        n_draw = spec.size if r == 0 else math.ceil((spec.size - record["kept"]) / shard_size) * shard_size
        seed_r = round_seed(spec.seed, r)
        x_round = latin_hypercube(game, n_draw, seed_r)
        record["rounds"].append({"round": r, "seed": seed_r, "drawn": n_draw})
        out = []
        for start in range(0, n_draw, shard_size):
            x0 = x_round[start : start + shard_size]
            k = len(planned[spec.name])
            plan = {
                "file": f"{spec.name}-{k:05d}.npz",
                "split": spec.name,
                "shard": k,
                "round": r,
                "round_seed": seed_r,
                "start": start,
                "count": len(x0),
            }
            shard = _Shard(plan, x0, shard_owner(next_index, count))
            next_index += 1
            planned[spec.name].append(shard)
            out.append(shard)
        return out

    def finalize() -> None:
        """Count every shard whose status is known and whose predecessors are counted
        (surplus depends on the kept count before the shard)."""
        changed = False
        for name, shards in planned.items():
            spec, record = specs[name], records[name]
            while len(record["shards"]) < len(shards) and shards[len(record["shards"])].status is not None:
                sh = shards[len(record["shards"])]
                status = sh.status
                n_kept = int(np.sum(status == KEPT))
                kept = min(n_kept, max(0, spec.size - record["kept"])) if spec.fill else n_kept
                counts = {
                    "kept": kept,
                    "failed": int(np.sum(status == NOT_CONVERGED)),
                    "collided": int(np.sum(status == COLLISION)),
                    "surplus": n_kept - kept,
                }
                record["shards"].append({**sh.plan, "sha256": sh.sha256, **counts})
                record["candidates"] += len(sh.x0)
                for key, v in counts.items():
                    record[key] += v
                record["failed_x0"] += sh.x0[status == NOT_CONVERGED].tolist()
                changed = True
                if progress is not None:
                    progress({**record["shards"][-1], "skipped": sh.skipped, "process": sh.owner})
        if changed and writer:
            _write_manifest(root, manifest)

    def run_own(sh: _Shard) -> None:
        meta = _shard_meta(sh.plan, config, config_sha)
        file = root / sh.plan["file"]
        status = _existing_shard(file, meta, sh.x0, structure is not None)
        if status is not None:
            sh.status, sh.sha256, sh.skipped = status, _sha256(file), True
            action = "present, intact: skipped"
        else:
            existed = file.exists()
            spec = specs[sh.plan["split"]]
            arrays = _solve_shard(game, sh.x0, times, options, batch_size, spec, meta, structure)
            sh.sha256 = _write_shard(file, arrays)
            sh.status = arrays["status"]
            action = "re-solved (present, but damaged or not the planned shard)" if existed else "solved"
        finalize()
        if count == 1:
            record = records[sh.plan["split"]]
            say(
                f"{sh.plan['file']}: {action}; {sh.plan['split']} kept {record['kept']}/"
                f"{specs[sh.plan['split']].size} (failed {record['failed']}, collided {record['collided']})"
            )
        else:  # the split's counts wait for the other processes' shards
            status = sh.status
            say(
                f"{sh.plan['file']}: {action} (process {me} of {count}); its "
                f"{len(status)} states: {int(np.sum(status == KEPT))} kept or surplus, "
                f"{int(np.sum(status == NOT_CONVERGED))} failed, "
                f"{int(np.sum(status == COLLISION))} collided"
            )

    def wait_other(sh: _Shard) -> None:
        meta = _shard_meta(sh.plan, config, config_sha)
        file = root / sh.plan["file"]
        status = _existing_shard(file, meta, sh.x0, structure is not None)
        if status is None:
            say(f"{sh.plan['file']}: waiting for process {sh.owner}")
            status = _wait(
                f"{file} (process {sh.owner})",
                lambda: _existing_shard(file, meta, sh.x0, structure is not None),
                wait_timeout,
            )
        sh.status, sh.sha256 = status, _sha256(file)
        finalize()

    todo = [(spec, 0) for spec in splits]
    while todo:
        shards = [sh for spec, r in todo for sh in draw(spec, r)]
        for sh in shards:
            if sh.owner == me:
                run_own(sh)
        for sh in shards:
            if sh.owner != me:
                wait_other(sh)
        todo = []
        for spec in splits:
            record = records[spec.name]
            if record["complete"]:
                continue
            if spec.fill and record["kept"] < spec.size:
                r = len(record["rounds"])
                if r >= MAX_ROUNDS:
                    if writer:
                        _write_manifest(root, manifest)
                    raise RuntimeError(
                        f"generate_dataset: split {spec.name!r} kept {record['kept']} of "
                        f"{spec.size} states after {MAX_ROUNDS} rounds"
                    )
                todo.append((spec, r))
            else:
                record["complete"] = True
    if writer:
        _write_manifest(root, manifest)
        return manifest

    def final_manifest():
        try:
            on_disk = _read_manifest(root)
        except (FileNotFoundError, ValueError):
            return None
        return on_disk if on_disk == _plain(manifest) else None

    return _wait(f"process 0's final manifest in {root}", final_manifest, wait_timeout)


# ----------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A loaded dataset.

    - `path`: its directory; `manifest`: the manifest dict.
    - `times (S,)`: the sample times.
    - `splits`: per split name, a dict of arrays with a leading axis over its states (the
      kept ones unless loaded with `include_rejected=True`): every `Equilibria` field
      (`x0`, `t0`, `values`, `converged`, ..., `ts`, `states`, `costates`, `controls`,
      `guess_*`), `cost_to_go (N, K, P)`, the samples on `times` (`grid_index`,
      `grid_states`, `grid_values`, `grid_costates`, `grid_controls`), `status`,
      `collision`, `draw_round`, `draw_index`, in format `nash_jax.dataset/2` the
      co-state structure (`structure_y (N, P, 4)`, `structure_relative_error (N, P)`,
      `structure_max_control_error (N, P)`, `interaction_type (N,)`; see
      `STRUCTURE_FIELDS`), and any further per-state array a shard holds.
    """

    path: Path
    manifest: dict
    times: np.ndarray
    splits: dict[str, dict[str, np.ndarray]]

    def __getitem__(self, name: str) -> dict[str, np.ndarray]:
        return self.splits[name]

    @property
    def format(self) -> str:
        """The manifest's format tag (`FORMAT_1` or `FORMAT`)."""
        return self.manifest["format"]

    @property
    def has_structure(self) -> bool:
        """Whether the shards hold the co-state structure arrays."""
        return all(f in split for split in self.splits.values() for f in STRUCTURE_FIELDS)

    def game(self) -> AbstractGame:
        """The game the dataset was generated for, rebuilt from the manifest's class and
        parameters (`nash_jax.games.game_from_metadata`).

        **Raises:** `ValueError` for a class outside the catalogue or unusable parameters.
        """
        from ..games._catalogue import game_from_metadata

        try:
            return game_from_metadata(self.manifest.get("config", {}).get("game", {}))
        except ValueError as e:
            raise ValueError(f"Dataset.game: {e}") from None


def load_dataset(
    path: str | os.PathLike,
    game: AbstractGame | None = None,
    *,
    include_rejected: bool = False,
) -> Dataset:
    """Read a dataset written by `generate_dataset`, verifying it.

    Reads both formats (`FORMATS`): `nash_jax.dataset/1` (no structure arrays) and
    `nash_jax.dataset/2`. Checks: the manifest's format; with `game`, that the dataset was
    generated for this game (class and every parameter); every split complete; every shard
    present with the manifest's SHA-256 and its own metadata (format, configuration hash)
    and status counts matching the manifest; every shard holding the same arrays (the
    structure arrays in every shard of a format-2 dataset of a game with that structure).
    For format 2, the kept candidates of a shard beyond the manifest's `kept` count get
    `status` `SURPLUS`, as format 1 stores them.

    **Arguments:**
    - `path`: the dataset directory.
    - `game`: optional; the game the caller expects the data to be of.
    - `include_rejected`: also return the states not kept (see `status`).

    **Returns:** a `Dataset`.

    **Raises:** `FileNotFoundError` without a manifest; `ValueError` naming the problem
    for an unknown format, a foreign game, an incomplete split, or a missing, corrupted or
    inconsistent shard.
    """
    root = Path(path)
    manifest = _read_manifest(root)
    config = manifest.get("config", {})
    fmt = manifest["format"]
    config_sha = _config_sha256(config) if fmt == FORMAT else None
    structure = fmt == FORMAT and config.get("structure") is not None
    if game is not None:
        diff = _differences(config.get("game"), _plain(game_metadata(game)))
        if diff:
            raise ValueError(
                f"load_dataset: {root} was generated for another game ({'; '.join(diff)})"
            )
    specs = config.get("splits")
    if isinstance(specs, list) and all(isinstance(s, dict) for s in specs):
        # the manifest holds a record of every split of its configuration from the
        # start (`generate_dataset`): one missing or extra is a damaged manifest
        named = sorted(str(s.get("name")) for s in specs)
        if named != sorted(manifest["splits"]):
            raise ValueError(
                f"load_dataset: the manifest of {root} records the splits "
                f"{sorted(manifest['splits'])}, its configuration {named}"
            )
    splits: dict[str, dict[str, np.ndarray]] = {}
    try:
        for name, record in manifest.get("splits", {}).items():
            if not record.get("complete"):
                raise ValueError(
                    f"load_dataset: split {name!r} of {root} is incomplete "
                    f"({record.get('kept')} of {record.get('requested')} kept so far); rerun "
                    "generate_dataset with the same arguments to finish it"
                )
            parts: list[dict[str, np.ndarray]] = []
            for entry in record["shards"]:
                file = root / entry["file"]
                if not file.is_file():
                    raise ValueError(f"load_dataset: shard {entry['file']} of split {name!r} is missing")
                sha = _sha256(file)
                if sha != entry["sha256"]:
                    raise ValueError(
                        f"load_dataset: shard {entry['file']} of split {name!r} is corrupted "
                        f"(SHA-256 {sha}, manifest {entry['sha256']})"
                    )
                with np.load(file, allow_pickle=False) as data:
                    arrays = {k: data[k] for k in data.files}
                meta = json.loads(str(arrays.pop("meta")))
                if meta.get("split") != name or meta.get("shard") != entry["shard"]:
                    raise ValueError(f"load_dataset: shard {entry['file']} holds {meta.get('split')!r} shard {meta.get('shard')}")
                if meta.get("format", FORMAT_1) != fmt or meta.get("config_sha256") != config_sha:
                    raise ValueError(
                        f"load_dataset: shard {entry['file']} of split {name!r} was written for "
                        f"another dataset (format {meta.get('format')!r}, configuration hash "
                        f"{meta.get('config_sha256')}; manifest: {fmt!r}, {config_sha})"
                    )
                if structure and not set(STRUCTURE_FIELDS) <= set(arrays):
                    raise ValueError(
                        f"load_dataset: shard {entry['file']} of split {name!r} lacks the "
                        f"co-state structure arrays {list(STRUCTURE_FIELDS)}"
                    )
                status = np.array(arrays["status"])
                if fmt == FORMAT:  # surplus is the manifest's: the first `kept` kept ones stay
                    kept = np.flatnonzero(status == KEPT)
                    if kept.size != entry["kept"] + entry["surplus"]:
                        raise ValueError(f"load_dataset: shard {entry['file']}: kept count differs from the manifest")
                    status[kept[entry["kept"]:]] = SURPLUS
                    arrays["status"] = status
                for key, code in (("kept", KEPT), ("failed", NOT_CONVERGED), ("collided", COLLISION), ("surplus", SURPLUS)):
                    if int(np.sum(status == code)) != entry[key]:
                        raise ValueError(f"load_dataset: shard {entry['file']}: {key} count differs from the manifest")
                if parts and set(arrays) != set(parts[0]):
                    raise ValueError(
                        f"load_dataset: shard {entry['file']} of split {name!r} holds other arrays "
                        f"than the split's first shard ({sorted(set(arrays) ^ set(parts[0]))})"
                    )
                keep = slice(None) if include_rejected else status == KEPT
                parts.append({k: a[keep] for k, a in arrays.items()})
            splits[name] = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
    except (KeyError, TypeError, IndexError) as e:  # a hand-edited or foreign manifest
        raise ValueError(f"load_dataset: {root / MANIFEST} has a malformed shard entry ({e!r})") from None
    try:
        times = np.asarray(config.get("times", []), dtype=float)
    except (TypeError, ValueError):
        times = None
    if times is None or times.ndim != 1:
        raise ValueError(f"load_dataset: {root / MANIFEST}: `config.times` is not a list of times")
    return Dataset(root, manifest, times, splits)
