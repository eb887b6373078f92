"""Equilibrium samples on the time grid and the sharded, resumable dataset
(`nash_jax.data`, docs/DATASETS.md).

Every `nash_jax.solve` call here has N = 2 states, the default `SolverOptions` and the
default batch size (shards of 2 states), so the solver's programs compile once. The dataset
tests use the intersection game without penalty (`b = 0`): the players ignore each other,
Newton converges in a few steps, and many equilibria collide, which exercises the test
split's collision filter.
"""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import nash_jax
from nash_jax import data
from nash_jax import data as data_module  # `data` is hypothesis's argument name below
from nash_jax.data import _dataset

OPTIONS = nash_jax.SolverOptions()
K = OPTIONS.num_segments * OPTIONS.steps_per_segment + 1
STATES = np.array([(15.0, 25.0, 20.0, 18.0), (19.5, 23.5, 15.5, 18.5)])  # both interact
SHARD = 2


@pytest.fixture(scope="module")
def free():
    return nash_jax.intersection(b=0.0)


@pytest.fixture(scope="module")
def eq(game):
    return jax.tree.map(np.asarray, nash_jax.solve(game, STATES, options=OPTIONS))


@pytest.fixture(scope="module")
def samples(eq, game):
    return data.equilibria_on_grid(eq, game, data.default_times(game))


# ---------------------------------------------------------------------------------------
# Samples on the grid
# ---------------------------------------------------------------------------------------


def test_default_times_are_the_papers_T0(game) -> None:
    times = data.default_times(game)
    assert times.shape == (31,) and times[0] == 0.0 and times[-1] == 3.0
    np.testing.assert_array_equal(times, [k / 10 for k in range(31)])  # 0.3 is the float 0.3


def test_grid_samples_are_the_solvers_grid_points(eq, samples) -> None:
    assert eq.converged.all()
    s = samples
    assert s.times.shape == (31,) and s.valid.all() and s.converged.all()
    assert s.states.shape == (2, 31, 4) and s.values.shape == (2, 31, 2)
    assert s.costates.shape == (2, 31, 2, 4) and s.controls.shape == (2, 31, 2)
    # spacing (T - t0) / (K - 1) = 0.01: t = k / 10 is grid point 10 k
    np.testing.assert_array_equal(s.index, np.broadcast_to(10 * np.arange(31), (2, 31)))
    np.testing.assert_allclose(eq.ts[:, s.index[0]], np.tile(s.times, (2, 1)), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(s.states, eq.states[:, ::10])
    np.testing.assert_array_equal(s.costates, eq.costates[:, ::10])
    np.testing.assert_array_equal(s.controls, eq.controls[:, ::10])


def test_cost_to_go_starts_at_the_values_and_ends_at_the_terminal_loss(eq, game, samples) -> None:
    V = data.cost_to_go(eq, game)
    assert V.shape == (2, K, 2)
    np.testing.assert_allclose(V[:, 0], eq.values, rtol=1e-12, atol=0)
    terminal = np.stack([np.asarray(game.terminal_loss(x)) for x in eq.states[:, -1]])
    np.testing.assert_allclose(V[:, -1], terminal, rtol=1e-14, atol=0)
    np.testing.assert_array_equal(samples.values, V[:, ::10])


def test_cost_to_go_matches_the_restarted_game(eq, game, samples) -> None:
    """Open-loop equilibria are time consistent: the game restarted at (x*(t), t) has the
    same equilibrium, so its value equals the cost-to-go. t = 1: both states have passed
    their closest approach (measured difference ~1e-9 relative, docs/DATASETS.md)."""
    s = 10  # t = 1.0
    rs = jax.tree.map(np.asarray, nash_jax.solve(game, samples.states[:, s], 1.0, options=OPTIONS))
    assert rs.converged.all()
    np.testing.assert_allclose(rs.values, samples.values[:, s], rtol=1e-6)
    # the restarted game's own samples: valid from t0 = 1 on, NaN before
    r = data.equilibria_on_grid(rs, game, samples.times)
    assert not r.valid[:, :10].any() and r.valid[:, 10:].all()
    assert np.isnan(r.states[:, :10]).all() and (r.index[:, :10] == -1).all()
    np.testing.assert_array_equal(r.index[:, 10:], np.broadcast_to(15 * np.arange(21), (2, 21)))
    np.testing.assert_allclose(r.values[:, 10], rs.values, rtol=1e-12)
    np.testing.assert_allclose(r.states[:, 10:], samples.states[:, 10:], rtol=0, atol=1e-5)


def test_times_off_the_grid_or_outside_the_horizon_raise(eq, game) -> None:
    with pytest.raises(ValueError, match="not a grid point"):
        data.equilibria_on_grid(eq, game, [0.1, 0.005])
    with pytest.raises(ValueError, match=r"\[0, T\]"):
        data.equilibria_on_grid(eq, game, [3.5])


def test_collisions_need_both_positions_in_the_zone_at_once(game) -> None:
    lo, hi = (float(a) for a in game.collision_zone())
    assert (lo, hi) == (34.25, 38.75)
    K_ = 5
    base = np.zeros((K_, 4))
    both = base.copy()
    both[2, 0], both[2, 2] = lo, hi  # both in the closed box at instant 2
    apart = base.copy()
    apart[1, 0], apart[3, 2] = 36.0, 36.0  # each inside, at different instants
    edge = base.copy()
    edge[2, 0], edge[2, 2] = 36.0, hi + 1e-9
    out = data.collisions(game, np.stack([both, apart, edge]))
    np.testing.assert_array_equal(out, [True, False, False])
    assert data.collisions(game, both) is True


# ---------------------------------------------------------------------------------------
# Dataset: generation, resume, verification
# ---------------------------------------------------------------------------------------

SPLITS = (
    data.SplitSpec("train", 4, seed=7),
    data.SplitSpec("test", 4, seed=5, reject_collisions=True, fill=True),
)


def _generate(path, game, **kwargs):
    lines = []
    manifest = data.generate_dataset(
        path, game, SPLITS, options=OPTIONS, shard_size=SHARD, log=lines.append, **kwargs
    )
    return manifest, lines


@pytest.fixture(scope="module")
def built(tmp_path_factory, free):
    path = tmp_path_factory.mktemp("uninterrupted")
    manifest, lines = _generate(path, free)
    return path, manifest, lines


def test_manifest_records_config_seeds_and_counts(built, free) -> None:
    path, manifest, _ = built
    stored = json.loads((path / "manifest.json").read_text())
    assert stored == manifest and stored["format"] == data.FORMAT
    cfg = stored["config"]
    assert cfg["game"]["class"] == "IntersectionGame" and cfg["game"]["params"]["b"] == 0.0
    assert cfg["solver_options"]["tol"] == OPTIONS.tol and cfg["shard_size"] == SHARD
    assert cfg["nash_jax_version"] == nash_jax.__version__
    assert [s["seed"] for s in cfg["splits"]] == [7, 5]
    train, test = stored["splits"]["train"], stored["splits"]["test"]
    assert train["complete"] and train["kept"] + train["failed"] == 4 == train["candidates"]
    assert train["rounds"] == [{"round": 0, "seed": 7, "drawn": 4}]
    assert test["complete"] and test["kept"] == 4
    assert test["candidates"] == test["kept"] + test["failed"] + test["collided"] + test["surplus"]
    assert test["collided"] >= 1, "the seed was chosen so that round 0 has a collision"
    assert len(test["rounds"]) >= 2 and test["rounds"][1]["seed"] == data.round_seed(5, 1)
    for record in (train, test):
        assert len(record["failed_x0"]) == record["failed"]
        assert sum(e["count"] for e in record["shards"]) == record["candidates"]
        assert all(len(e["sha256"]) == 64 for e in record["shards"])


def test_round_zero_is_the_splits_latin_hypercube(built, free) -> None:
    path, _, _ = built
    ds = data.load_dataset(path, free, include_rejected=True)
    for spec in SPLITS:
        split = ds[spec.name]
        first = split["draw_round"] == 0
        np.testing.assert_array_equal(
            split["x0"][first], nash_jax.latin_hypercube(free, spec.size, spec.seed)
        )


def test_loaded_splits_hold_kept_states_and_the_test_split_no_collision(built, free) -> None:
    path, manifest, _ = built
    ds = data.load_dataset(path, free)
    np.testing.assert_array_equal(ds.times, data.default_times(free))
    for spec in SPLITS:
        split = ds[spec.name]
        n = manifest["splits"][spec.name]["kept"]
        assert split["x0"].shape == (n, 4) and split["states"].shape == (n, K, 4)
        assert split["grid_states"].shape == (n, 31, 4) and split["grid_values"].shape == (n, 31, 2)
        assert (split["status"] == data.KEPT).all() and split["converged"].all()
        np.testing.assert_allclose(split["cost_to_go"][:, 0], split["values"], rtol=1e-12)
    test = ds["test"]
    assert len(test["x0"]) == 4
    assert not data.collisions(free, test["states"]).any() and not test["collision"].any()
    everything = data.load_dataset(path, free, include_rejected=True)["test"]
    rejected = everything["status"] == data.COLLISION
    assert rejected.any() and data.collisions(free, everything["states"][rejected]).all()


class Killed(BaseException):
    """An injected kill (a BaseException, like KeyboardInterrupt, so no `except Exception`
    in the code under test can swallow it)."""


def test_resume_after_a_kill_gives_identical_shards(built, free, tmp_path, monkeypatch) -> None:
    """Kill the run while it writes the second shard, rerun: the first shard is skipped,
    the rest solved, and every file and array equals the uninterrupted run's."""
    path_a, manifest_a, _ = built
    path_b = tmp_path / "resumed"
    real = _dataset._write_shard
    written = []

    def write_then_die(p, arrays):
        if written:
            raise Killed("injected kill after the first shard")
        written.append(p.name)
        return real(p, arrays)

    monkeypatch.setattr(_dataset, "_write_shard", write_then_die)
    with pytest.raises(Killed):
        _generate(path_b, free)
    partial = json.loads((path_b / "manifest.json").read_text())
    assert [e["file"] for e in partial["splits"]["train"]["shards"]] == ["train-00000.npz"]
    assert not partial["splits"]["train"]["complete"]
    assert not list(path_b.glob(".*.tmp"))  # no temporary file left behind
    with pytest.raises(ValueError, match="incomplete"):
        data.load_dataset(path_b)

    monkeypatch.setattr(_dataset, "_write_shard", real)
    manifest_b, lines = _generate(path_b, free)
    assert "skipped" in lines[0] and all("solved" in line for line in lines[1:])
    assert manifest_b == manifest_a
    files = sorted(p.name for p in path_a.glob("*.npz"))
    assert files == sorted(p.name for p in path_b.glob("*.npz"))
    for name in files:
        assert (path_a / name).read_bytes() == (path_b / name).read_bytes(), name
    a = data.load_dataset(path_a, free, include_rejected=True)
    b = data.load_dataset(path_b, free, include_rejected=True)
    for split in a.splits:
        assert a[split].keys() == b[split].keys()
        for key in a[split]:
            np.testing.assert_array_equal(a[split][key], b[split][key], err_msg=f"{split}.{key}")
    # a third run finds everything in place and solves nothing
    _, lines = _generate(path_b, free)
    assert all("skipped" in line for line in lines)


def test_corrupted_shard_and_foreign_game_are_refused(built, free, game, tmp_path) -> None:
    path_a, manifest, _ = built
    with pytest.raises(ValueError, match=r"another game.*params\.b: 0\.0 \(dataset\) vs 10000\.0"):
        data.load_dataset(path_a, game)
    path = tmp_path / "copy"
    shutil.copytree(path_a, path)
    shard = path / manifest["splits"]["test"]["shards"][0]["file"]
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=f"shard {shard.name} of split 'test' is corrupted"):
        data.load_dataset(path, free)
    # generating again repairs it: that shard alone is solved again, to the same bytes
    _, lines = _generate(path, free)
    assert [line.split(":")[0] for line in lines if "re-solved" in line] == [shard.name]
    assert sum("skipped" in line for line in lines) == len(lines) - 1
    assert shard.read_bytes() == (path_a / shard.name).read_bytes()
    data.load_dataset(path, free)
    shard.unlink()
    with pytest.raises(ValueError, match=f"shard {shard.name} of split 'test' is missing"):
        data.load_dataset(path, free)
    # the same directory with another game or configuration is not resumed
    with pytest.raises(ValueError, match="another configuration.*params.b"):
        _generate(path, game)
    with pytest.raises(ValueError, match="another configuration.*shard_size"):
        data.generate_dataset(path, free, SPLITS, options=OPTIONS, shard_size=4)


def test_not_converged_states_are_recorded_and_excluded(free, tmp_path, monkeypatch) -> None:
    """A solver that reports the first state of every call as not converged: those states
    are counted, their x0 listed, they are left out of the split, and the fill split draws
    more rounds until it has its states."""
    real = _dataset.solve

    def failing_first(game, x0, *args, **kwargs):
        eq = real(game, x0, *args, **kwargs)
        converged = np.asarray(eq.converged).copy()
        converged[0] = False
        values = np.asarray(eq.values).copy()
        values[0] = np.nan
        return eq.__class__(**{**{f: getattr(eq, f) for f in _dataset.EQUILIBRIA_FIELDS},
                               "converged": converged, "values": values})  # fmt: skip

    monkeypatch.setattr(_dataset, "solve", failing_first)
    manifest, _ = _generate(tmp_path, free)
    train, test = manifest["splits"]["train"], manifest["splits"]["test"]
    assert train["failed"] == 2 and train["kept"] == 2 and train["candidates"] == 4
    x_train = nash_jax.latin_hypercube(free, 4, 7)
    np.testing.assert_array_equal(train["failed_x0"], x_train[[0, 2]])
    assert test["kept"] == 4 and test["failed"] == test["candidates"] // 2
    ds = data.load_dataset(tmp_path, free)
    assert len(ds["train"]["x0"]) == 2 and ds["train"]["converged"].all()
    np.testing.assert_array_equal(ds["train"]["x0"], x_train[[1, 3]])
    everything = data.load_dataset(tmp_path, free, include_rejected=True)["train"]
    failed = everything["status"] == data.NOT_CONVERGED
    assert np.isnan(everything["values"][failed]).all()
    assert np.isnan(everything["grid_values"][failed]).all()
    # no structure for a state that did not converge; the others have theirs
    assert np.isnan(everything["structure_y"][failed]).all()
    assert np.isnan(everything["structure_relative_error"][failed]).all()
    assert (everything["interaction_type"][failed] == data.NO_TYPE).all()
    assert np.isfinite(everything["structure_y"][~failed]).all()
    assert (everything["interaction_type"][~failed] >= 0).all()


def test_invalid_arguments_raise(free, tmp_path) -> None:
    with pytest.raises(ValueError, match="name"):
        data.SplitSpec("Test split", 4, 0)
    with pytest.raises(ValueError, match="size"):
        data.SplitSpec("test", 0, 0)
    with pytest.raises(ValueError, match="distinct"):
        data.generate_dataset(tmp_path, free, (SPLITS[0], SPLITS[0]))
    with pytest.raises(ValueError, match="shard_size"):
        data.generate_dataset(tmp_path, free, SPLITS, shard_size=0)
    with pytest.raises(ValueError, match="times"):
        data.generate_dataset(tmp_path, free, SPLITS, times=[0.0, 0.005])
    with pytest.raises(FileNotFoundError):
        data.load_dataset(tmp_path / "nothing")
    for process in ((2, 2), (0, 0), (-1, 2), (0.0, 1), 3):
        with pytest.raises(ValueError, match="process"):
            data.generate_dataset(tmp_path, free, SPLITS, process=process)
    with pytest.raises(ValueError, match="wait_timeout"):
        data.generate_dataset(tmp_path, free, SPLITS, wait_timeout=0)
    assert not list(tmp_path.iterdir())  # refused before anything was written


def test_paper_splits_sizes_and_seeds() -> None:
    splits = {s.name: s for s in data.paper_splits()}
    assert {n: s.size for n, s in splits.items()} == {
        "train": 1573, "acquisition": 1000, "test": 575, "validation": 400
    }  # fmt: skip
    assert {n: s.seed for n, s in splits.items()} == data.PAPER_SEEDS
    assert splits["test"].reject_collisions and splits["test"].fill
    assert not any(s.fill or s.reject_collisions for n, s in splits.items() if n != "test")


# ---------------------------------------------------------------------------------------
# Co-state structure in the shards; formats; several processes
# ---------------------------------------------------------------------------------------


def test_shards_store_the_fitted_structure(built, free) -> None:
    """Every shard holds `fit_costate_structure` of its trajectories, and
    `trajectory_structure` / `split_structure` read it back."""
    path, manifest, _ = built
    assert manifest["config"]["structure"]["tol"] == data._structure.AMPLITUDE_TOL
    ds = data.load_dataset(path, free, include_rejected=True)
    assert ds.format == data.FORMAT and ds.has_structure
    for name, split in ds.splits.items():
        n = len(split["x0"])
        assert split["structure_y"].shape == (n, 2, 4)
        assert split["structure_relative_error"].shape == (n, 2)
        assert split["structure_max_control_error"].shape == (n, 2)
        assert split["interaction_type"].shape == (n,) and split["interaction_type"].dtype == np.int8
        assert split["converged"].all()
        fit = data.fit_costate_structure(split["ts"], split["costates"], split["controls"], free)
        np.testing.assert_array_equal(split["structure_y"], fit.y, err_msg=name)
        np.testing.assert_array_equal(split["structure_relative_error"], fit.relative_error)
        np.testing.assert_array_equal(split["structure_max_control_error"], fit.control_error.max(axis=1))
        np.testing.assert_array_equal(split["interaction_type"], fit.interaction_types())
        np.testing.assert_array_equal(data.trajectory_structure(split, free), split["structure_y"])
        again = data.split_structure(split, free)
        np.testing.assert_array_equal(again.y, fit.y)
        np.testing.assert_allclose(again.relative_error, fit.relative_error, rtol=1e-12, atol=0)
        np.testing.assert_array_equal(again.control_error, fit.control_error)
    # without the penalty nobody interacts
    assert (ds["train"]["interaction_type"] == data._structure.NO_CLOSE_CALL).all()


def _as_format_1(src, dst):
    """Copy the dataset `src` as the previous version wrote it (format 1): no structure
    arrays, no configuration hash, `kept_before` in the meta, surplus in `status`."""
    dst.mkdir()
    manifest = json.loads((src / "manifest.json").read_text())
    manifest["format"] = data.FORMAT_1
    del manifest["config"]["structure"]
    for record in manifest["splits"].values():
        kept_before = 0
        for entry in record["shards"]:
            with np.load(src / entry["file"], allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files if k not in data.STRUCTURE_FIELDS}
            meta = json.loads(str(arrays["meta"]))
            del meta["config_sha256"]
            meta.update(format=data.FORMAT_1, kept_before=kept_before)
            arrays["meta"] = np.asarray(json.dumps(meta, sort_keys=True))
            status = arrays["status"].copy()
            status[np.flatnonzero(status == data.KEPT)[entry["kept"]:]] = data.SURPLUS
            arrays["status"] = status
            entry["sha256"] = _dataset._write_shard(dst / entry["file"], arrays)
            kept_before += entry["kept"]
    _dataset._write_manifest(dst, manifest)


POOL = (data.SplitSpec("pool", 4, seed=7, fill=True),)


def _fail_first_call(real):
    """`solve` whose first call reports its first state as not converged."""
    calls = []

    def solve(game, x0, *args, **kwargs):
        eq = real(game, x0, *args, **kwargs)
        calls.append(1)
        if len(calls) > 1:
            return eq
        converged = np.asarray(eq.converged).copy()
        converged[0] = False
        return eq.__class__(**{**{f: getattr(eq, f) for f in _dataset.EQUILIBRIA_FIELDS},
                               "converged": converged})  # fmt: skip

    return solve


@pytest.fixture(scope="module")
def with_surplus(tmp_path_factory, free):
    """A `fill` split of 4 whose first state fails: round 0 keeps 3, round 1 draws a
    shard of 2 and keeps 1, the other is surplus."""
    path = tmp_path_factory.mktemp("surplus")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_dataset, "solve", _fail_first_call(_dataset.solve))
        manifest = data.generate_dataset(path, free, POOL, options=OPTIONS, shard_size=SHARD)
    return path, manifest


def test_format_1_datasets_still_load_and_are_never_resumed(with_surplus, free, tmp_path) -> None:
    """A dataset of the previous format (like runs/paper) loads as before, without the
    structure arrays; generating into it is refused and leaves it untouched."""
    path_2, manifest = with_surplus
    pool = manifest["splits"]["pool"]
    assert (pool["kept"], pool["failed"], pool["surplus"], len(pool["rounds"])) == (4, 1, 1, 2)
    path_1 = tmp_path / "old"
    _as_format_1(path_2, path_1)
    new = data.load_dataset(path_2, free, include_rejected=True)
    old = data.load_dataset(path_1, free, include_rejected=True)
    assert new.format == data.FORMAT and new.has_structure
    assert old.format == data.FORMAT_1 and not old.has_structure
    # format 2 stores each candidate's own outcome and applies the manifest's surplus
    with np.load(path_2 / pool["shards"][-1]["file"]) as last:
        np.testing.assert_array_equal(last["status"], [data.KEPT, data.KEPT])
    np.testing.assert_array_equal(new["pool"]["status"][-2:], [data.KEPT, data.SURPLUS])
    assert len(data.load_dataset(path_2, free)["pool"]["x0"]) == 4
    for name in new.splits:
        assert set(new[name]) - set(old[name]) == set(data.STRUCTURE_FIELDS)
        for key in old[name]:
            np.testing.assert_array_equal(old[name][key], new[name][key], err_msg=f"{name}.{key}")
        # the structure is fitted where it is not stored: the same numbers
        converged = new[name]["converged"]
        np.testing.assert_array_equal(
            data.trajectory_structure(old[name], free)[converged], new[name]["structure_y"][converged]
        )
    before = {p.name: p.read_bytes() for p in path_1.iterdir()}
    with pytest.raises(ValueError, match=r"format 'nash_jax\.dataset/1'.*new directory"):
        data.generate_dataset(path_1, free, POOL, options=OPTIONS, shard_size=SHARD)
    # untouched, but for the (empty) lock file the refusal was decided under
    after = {p.name: p.read_bytes() for p in path_1.iterdir()}
    assert after.pop(_dataset.LOCK) == b"" and after == before


def test_shards_with_and_without_structure_never_mix(built, free, tmp_path, monkeypatch) -> None:
    """A format-2 shard without the structure arrays is refused by `load_dataset` and
    solved again by `generate_dataset`; a changed structure fit is another configuration."""
    path_a, manifest, _ = built
    path = tmp_path / "copy"
    shutil.copytree(path_a, path)
    entry = manifest["splits"]["train"]["shards"][1]
    with np.load(path / entry["file"], allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files if k not in data.STRUCTURE_FIELDS}
    stored = json.loads((path / "manifest.json").read_text())
    stored["splits"]["train"]["shards"][1]["sha256"] = _dataset._write_shard(path / entry["file"], arrays)
    _dataset._write_manifest(path, stored)
    with pytest.raises(ValueError, match=f"{entry['file']} of split 'train' lacks the co-state structure"):
        data.load_dataset(path, free)
    _, lines = _generate(path, free)
    assert [line.split(":")[0] for line in lines if "re-solved" in line] == [entry["file"]]
    assert (path / entry["file"]).read_bytes() == (path_a / entry["file"]).read_bytes()
    data.load_dataset(path, free)
    real = _dataset._structure_config
    monkeypatch.setattr(_dataset, "_structure_config", lambda game: {**real(game), "tol": 1e-2})
    with pytest.raises(ValueError, match=r"another configuration.*structure\.tol"):
        _generate(path, free)


def test_two_processes_build_the_uninterrupted_dataset(built, free, tmp_path) -> None:
    """Two processes (`process=(k, 2)`, here threads on one shared directory) split the
    shards round-robin (`shard_owner`), wait for each other's, and end with the same
    files and manifest as one process."""
    path_a, manifest_a, _ = built
    path = tmp_path / "two"
    results, errors = {}, []
    seen: dict[int, list] = {0: [], 1: []}

    def run(k):
        try:
            results[k] = data.generate_dataset(
                path, free, SPLITS, options=OPTIONS, shard_size=SHARD, process=(k, 2),
                wait_timeout=600, progress=seen[k].append,
            )  # fmt: skip
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=run, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert results[0] == results[1] == manifest_a
    files = sorted(p.name for p in path_a.iterdir())
    assert sorted(p.name for p in path.iterdir()) == files
    for name in files:
        assert (path_a / name).read_bytes() == (path / name).read_bytes(), name
    # the plan order: round 0 of train, then of test, then test's further rounds
    order = [e["file"] for split in ("train", "test") for e in manifest_a["splits"][split]["shards"]
             if e["round"] == 0]  # fmt: skip
    order += [e["file"] for e in manifest_a["splits"]["test"]["shards"] if e["round"] > 0]
    owner = {file: data.shard_owner(j, 2) for j, file in enumerate(order)}
    assert set(owner.values()) == {0, 1}
    for k in (0, 1):  # every process reports every shard once, with its owner
        assert sorted(e["file"] for e in seen[k]) == sorted(order)
        assert all(e["process"] == owner[e["file"]] and not e["skipped"] for e in seen[k])


def test_concurrent_writers_of_two_configurations_never_mix(built, free, tmp_path) -> None:
    """Two runs with different seeds started together on one directory: the second to
    take the directory's lock is refused before it solves anything, and the directory
    holds exactly the first one's dataset (the uninterrupted run's files)."""
    path_a, manifest_a, _ = built
    path = tmp_path / "both"
    other = (data.SplitSpec("train", 4, seed=8), *SPLITS[1:])
    results, errors = {}, {}
    barrier = threading.Barrier(2)

    def run(name, splits):
        barrier.wait()
        try:
            results[name] = data.generate_dataset(path, free, splits, options=OPTIONS, shard_size=SHARD)
        except ValueError as e:
            errors[name] = e

    threads = [threading.Thread(target=run, args=a) for a in (("a", SPLITS), ("b", other))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 1 and len(errors) == 1, (results, errors)
    assert "another configuration" in str(next(iter(errors.values())))
    winner = next(iter(results))
    loaded = data.load_dataset(path, free)  # every shard of the one configuration
    config_sha = _dataset._config_sha256(loaded.manifest["config"])
    for p in path.glob("*.npz"):
        with np.load(p) as shard:
            assert json.loads(str(shard["meta"]))["config_sha256"] == config_sha
    if winner == "a":
        assert results["a"] == manifest_a
        for p in path_a.glob("*.npz"):
            assert (path / p.name).read_bytes() == p.read_bytes()
    else:
        assert loaded.manifest["config"]["splits"][0]["seed"] == 8


def test_stale_temporary_files_of_killed_writers_are_removed(built, free, tmp_path) -> None:
    import os
    import time

    path_a, manifest_a, _ = built
    path = tmp_path / "stale"
    shutil.copytree(path_a, path)
    stale, fresh = path / ".manifest.json.abc123.tmp", path / ".train-00000.npz.def456.tmp"
    for p in (stale, fresh):
        p.write_bytes(b"partial")
    old = time.time() - _dataset.STALE_TEMPORARY_SECONDS - 60
    os.utime(stale, (old, old))
    assert _generate(path, free)[0] == manifest_a
    assert not stale.exists() and fresh.exists()  # a fresh one may be another writer's


def test_an_existing_file_as_the_dataset_directory_is_refused(free, tmp_path) -> None:
    path = tmp_path / "a-file"
    path.write_text("x")
    with pytest.raises(ValueError, match="exists and is not a directory"):
        _generate(path, free)


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 3) | st.floats(allow_nan=False) | st.text(max_size=4),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=6,
)


def _paths(value, prefix=()):
    """Every path to a value inside nested dicts and lists."""
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, (*prefix, i))


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_damaged_manifests_load_intact_or_raise_value_error(built, free, data) -> None:
    """Any value of the manifest replaced by another JSON value, or removed: `load_dataset`
    raises `ValueError` naming the problem, or loads exactly the dataset (the value was
    one it does not read, e.g. a count it does not check)."""
    import tempfile

    path_a, manifest_a, _ = built
    reference = data_module.load_dataset(path_a, free)
    manifest = json.loads(json.dumps(manifest_a))
    where = data.draw(st.sampled_from([p for p in _paths(manifest) if p]), label="path")
    parent = manifest
    for key in where[:-1]:
        parent = parent[key]
    if data.draw(st.booleans(), label="remove") and isinstance(parent, dict):
        del parent[where[-1]]
    else:
        parent[where[-1]] = data.draw(_JSON, label="value")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        shutil.copytree(path_a, root)
        (root / "manifest.json").write_text(json.dumps(manifest))
        try:
            loaded = data_module.load_dataset(root, free)
        except ValueError:
            return
        for name in reference.splits:
            for key, a in reference[name].items():
                np.testing.assert_array_equal(loaded[name][key], a, err_msg=f"{name}.{key}")


def test_a_manifest_missing_a_split_of_its_configuration_is_refused(built, free, tmp_path) -> None:
    """A manifest whose split records lack one of the configuration's splits (found by the
    damaged-manifest property above: it loaded without that split) is refused, naming
    both lists."""
    path_a, manifest_a, _ = built
    manifest = json.loads(json.dumps(manifest_a))
    dropped = sorted(manifest["splits"])[0]
    del manifest["splits"][dropped]
    root = tmp_path / "ds"
    shutil.copytree(path_a, root)
    (root / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="records the splits"):
        data_module.load_dataset(root, free)
