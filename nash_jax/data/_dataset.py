"""Equilibrium datasets: named splits of Latin-hypercube states, solved at `t0 = 0`,
stored as hashed `.npz` shards plus a JSON manifest, resumable (docs/DATASETS.md).

Layout of a dataset directory:

- `manifest.json`: format tag, the configuration (package and JAX versions, game class and
  parameters, solver options, batch size, shard size, sample times, split specs with their
  seeds) and, per split, the rounds drawn, the counts (candidates, kept, failed,
  collided, surplus), the `x0` of every state that did not converge, and the shard list
  with each shard's SHA-256.
- `<split>-<k>.npz`: shard `k` of a split, the states `[start, start + count)` of one
  round's Latin-hypercube sample, every candidate with a `status` (kept or why not).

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
import tempfile
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from .._equilibria import Equilibria
from .._game import AbstractGame
from .._io import game_metadata, options_metadata
from .._sampling import latin_hypercube
from .._solve import SolverOptions, solve
from ._grid import _samples, collisions, cost_to_go, default_times

FORMAT = "nash_jax.dataset/1"
"""The `format` tag of every manifest and shard `generate_dataset` writes."""

MANIFEST = "manifest.json"

KEPT, NOT_CONVERGED, COLLISION, SURPLUS = 0, 1, 2, 3
"""`status` codes of a candidate state in a shard."""
STATUS_NAMES = {KEPT: "kept", NOT_CONVERGED: "not_converged", COLLISION: "collision", SURPLUS: "surplus"}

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


def _atomic_write(path: Path, data: bytes) -> None:
    """`data` to `path` via a temporary file in the same directory and `os.replace`."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else None
        raise ValueError(f"{path}: unknown format {got!r}, expected {FORMAT!r}")
    return manifest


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
        }
    )


def _solve_shard(game, x0, times, options, batch_size, spec, kept_before, meta) -> dict[str, np.ndarray]:
    """Solve one shard's states and classify them; the arrays of its file."""
    eq = jax.tree.map(np.asarray, solve(game, x0, 0.0, options=options, batch_size=batch_size))
    V = cost_to_go(eq, game)
    grid = _samples(eq, game, times, V)
    converged = np.asarray(eq.converged, dtype=bool)
    collided = collisions(game, eq.states) if hasattr(game, "collision_zone") else np.zeros(len(x0), bool)
    status = np.full(len(x0), KEPT, dtype=np.int8)
    status[~converged] = NOT_CONVERGED
    if spec.reject_collisions:
        status[converged & collided] = COLLISION
    kept = kept_before
    for i in np.flatnonzero(status == KEPT):
        if spec.fill and kept >= spec.size:
            status[i] = SURPLUS
        else:
            kept += 1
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
    return arrays


def _existing_shard(root: Path, entry: dict | None, plan: dict, x0: np.ndarray) -> np.ndarray | None:
    """The `status` array of a shard already on disk that matches the manifest entry's hash
    and the planned states, or `None` (then it is recomputed)."""
    if entry is None:
        return None
    path = root / entry["file"]
    if not path.is_file() or any(entry.get(k) != plan[k] for k in ("round", "round_seed", "start", "count")):
        return None
    if _sha256(path) != entry["sha256"]:
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if not np.array_equal(data["x0"], x0):
                return None
            return np.asarray(data["status"])
    except Exception:  # noqa: BLE001 - an unreadable shard is recomputed
        return None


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
) -> dict:
    """Solve the equilibria of every split's Latin-hypercube states at `t0 = 0` and store
    them, with their samples on `times`, as shards plus a manifest in the directory `path`.

    Per split, round 0 is `latin_hypercube(game, spec.size, spec.seed)`. For a `fill`
    split, round `r >= 1` draws `ceil(deficit / shard_size) * shard_size` more states
    (seed `round_seed(spec.seed, r)`) until `spec.size` are kept; states beyond that count
    are solved but marked `surplus`. Each round is cut into shards of `shard_size`
    consecutive states; each shard is one `nash_jax.solve` call on exactly its states, so
    its content depends on nothing that ran before it.

    Resume: rerunning with the same arguments on the same directory skips every shard the
    manifest lists whose file exists with the listed SHA-256 (and the planned `x0`), and
    computes the rest; the result equals an uninterrupted run's. A different
    configuration on an existing dataset directory is refused.

    **Arguments:**
    - `path`: dataset directory (created).
    - `game`: the game, e.g. `nash_jax.intersection()`; it needs `initial_state_box()`
      (and `collision_zone()` for a split with `reject_collisions`).
    - `splits`: `SplitSpec`s, default `paper_splits()`.
    - `times`: sample times, default `default_times(game)` (`0, 0.1, ..., T`).
    - `options`, `batch_size`: passed to `nash_jax.solve`.
    - `shard_size`: states per shard, `>= 1`.
    - `log`: optional callback for one line of progress per shard.
    - `progress`: optional callback, after each shard, with that shard's manifest entry
      (`split`, `count`, `kept`, `failed`, `collided`, `surplus`, ...) and `skipped`
      (whether it was already present).

    **Returns:** the manifest (as written to `manifest.json`).

    **Raises:** `ValueError` for invalid arguments or a directory holding a dataset of
    another configuration; `RuntimeError` if a `fill` split is not filled in `MAX_ROUNDS`
    rounds (the manifest then records what was done).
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
    if any(s.reject_collisions for s in splits) and not hasattr(game, "collision_zone"):
        raise ValueError(
            f"generate_dataset: {type(game).__name__} has no `collision_zone()`, needed by "
            "a split with `reject_collisions`"
        )
    times = default_times(game) if times is None else np.atleast_1d(np.asarray(times, dtype=float))
    T = float(game.horizon)
    steps = options.num_segments * options.steps_per_segment
    on_grid = np.abs(times * steps / T - np.rint(times * steps / T)) * T / steps <= 1e-9
    if times.ndim != 1 or times.size == 0 or np.any(times < 0) or np.any(times > T) or not on_grid.all():
        raise ValueError(
            f"generate_dataset: `times` must be a non-empty vector of points of the solver's "
            f"grid on [0, {T}] (spacing T / {steps}), got {times}"
        )
    say = log or (lambda _msg: None)
    config = _config(game, splits, times, options, batch_size, shard_size)

    root.mkdir(parents=True, exist_ok=True)
    old_splits: dict = {}
    if (root / MANIFEST).exists():
        old = _read_manifest(root)
        diff = _differences(old.get("config"), config)
        if diff:
            raise ValueError(
                f"generate_dataset: {root} holds a dataset of another configuration "
                f"({'; '.join(diff)}); use a new directory"
            )
        old_splits = old.get("splits", {})
    manifest = {"format": FORMAT, "config": config, "splits": {}}

    for spec in splits:
        old_entries = {e["file"]: e for e in old_splits.get(spec.name, {}).get("shards", [])}
        record = {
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
        manifest["splits"][spec.name] = record
        r = 0
        while True:
            if r == 0:
                n_draw = spec.size
            elif spec.fill and record["kept"] < spec.size:
                if r >= MAX_ROUNDS:
                    _write_manifest(root, manifest)
                    raise RuntimeError(
                        f"generate_dataset: split {spec.name!r} kept {record['kept']} of "
                        f"{spec.size} states after {MAX_ROUNDS} rounds"
                    )
                n_draw = math.ceil((spec.size - record["kept"]) / shard_size) * shard_size
            else:
                break
            seed_r = round_seed(spec.seed, r)
            x_round = latin_hypercube(game, n_draw, seed_r)
            record["rounds"].append({"round": r, "seed": seed_r, "drawn": n_draw})
            for start in range(0, n_draw, shard_size):
                x0 = x_round[start : start + shard_size]
                k = len(record["shards"])
                plan = {
                    "file": f"{spec.name}-{k:05d}.npz",
                    "split": spec.name,
                    "shard": k,
                    "round": r,
                    "round_seed": seed_r,
                    "start": start,
                    "count": len(x0),
                }
                status = _existing_shard(root, old_entries.get(plan["file"]), plan, x0)
                if status is not None:
                    sha = old_entries[plan["file"]]["sha256"]
                    action = "present, hash ok: skipped"
                else:
                    meta = {"format": FORMAT, **plan, "kept_before": record["kept"],
                            "times": config["times"], "game": config["game"]}  # fmt: skip
                    arrays = _solve_shard(
                        game, x0, times, options, batch_size, spec, record["kept"], meta
                    )
                    status = arrays["status"]
                    sha = _write_shard(root / plan["file"], arrays)
                    action = "solved" if plan["file"] not in old_entries else (
                        "re-solved (listed in the manifest, but missing, changed or not the planned states)"
                    )
                counts = {
                    "kept": int(np.sum(status == KEPT)),
                    "failed": int(np.sum(status == NOT_CONVERGED)),
                    "collided": int(np.sum(status == COLLISION)),
                    "surplus": int(np.sum(status == SURPLUS)),
                }
                record["shards"].append({**plan, "sha256": sha, **counts})
                record["candidates"] += len(x0)
                for key, v in counts.items():
                    record[key] += v
                record["failed_x0"] += x0[status == NOT_CONVERGED].tolist()
                _write_manifest(root, manifest)
                if progress is not None:
                    progress({**record["shards"][-1], "skipped": action.startswith("present")})
                say(
                    f"{plan['file']}: {action}; {spec.name} kept {record['kept']}/{spec.size} "
                    f"(failed {record['failed']}, collided {record['collided']})"
                )
            r += 1
        record["complete"] = True
        _write_manifest(root, manifest)
    return manifest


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
      `collision`, `draw_round`, `draw_index`, and any further per-state array a shard
      holds (e.g. fitted co-state parameters added later).
    """

    path: Path
    manifest: dict
    times: np.ndarray
    splits: dict[str, dict[str, np.ndarray]]

    def __getitem__(self, name: str) -> dict[str, np.ndarray]:
        return self.splits[name]


def load_dataset(
    path: str | os.PathLike,
    game: AbstractGame | None = None,
    *,
    include_rejected: bool = False,
) -> Dataset:
    """Read a dataset written by `generate_dataset`, verifying it.

    Checks: the manifest's format; with `game`, that the dataset was generated for this
    game (class and every parameter); every split complete; every shard present with the
    manifest's SHA-256 and its own metadata and status counts matching the manifest.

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
    if game is not None:
        diff = _differences(config.get("game"), _plain(game_metadata(game)))
        if diff:
            raise ValueError(
                f"load_dataset: {root} was generated for another game ({'; '.join(diff)})"
            )
    splits: dict[str, dict[str, np.ndarray]] = {}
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
            status = arrays["status"]
            for key, code in (("kept", KEPT), ("failed", NOT_CONVERGED), ("collided", COLLISION), ("surplus", SURPLUS)):
                if int(np.sum(status == code)) != entry[key]:
                    raise ValueError(f"load_dataset: shard {entry['file']}: {key} count differs from the manifest")
            keep = slice(None) if include_rejected else status == KEPT
            parts.append({k: a[keep] for k, a in arrays.items()})
        splits[name] = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
    return Dataset(root, manifest, np.asarray(config.get("times", []), dtype=float), splits)
