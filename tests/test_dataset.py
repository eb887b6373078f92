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

import jax
import numpy as np
import pytest

import nash_jax
from nash_jax import data
from nash_jax.data import _dataset

OPTIONS = nash_jax.SolverOptions()
K = OPTIONS.num_segments * OPTIONS.steps_per_segment + 1
STATES = np.array([(15.0, 25.0, 20.0, 18.0), (19.5, 23.5, 15.5, 18.5)])  # both interact
SHARD = 2


@pytest.fixture(scope="module")
def game():
    return nash_jax.intersection()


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


def test_paper_splits_sizes_and_seeds() -> None:
    splits = {s.name: s for s in data.paper_splits()}
    assert {n: s.size for n, s in splits.items()} == {
        "train": 1573, "acquisition": 1000, "test": 575, "validation": 400
    }  # fmt: skip
    assert {n: s.seed for n, s in splits.items()} == data.PAPER_SEEDS
    assert splits["test"].reject_collisions and splits["test"].fill
    assert not any(s.fill or s.reject_collisions for n, s in splits.items() if n != "test")
