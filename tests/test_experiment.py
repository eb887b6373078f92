"""The collision-vs-data experiment (nash_jax.paper._experiment) on a tiny dataset: every unit
and the report are written, the active learners grow by Alg. 1 within their budget, and
a run killed mid-way resumes to exactly the records of an uninterrupted run."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

import nash_jax
from nash_jax.paper import _experiment as E
from nash_jax.data import SplitSpec, generate_dataset
from nash_jax.learn import _active

CONFIG = E.ExperimentConfig(sizes=(3, 5), runs=2, max_epochs=30, candidates=6, picks=1, spare=1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    game = nash_jax.intersection()
    root = tmp_path_factory.mktemp("data")
    splits = (
        SplitSpec("train", 8, 1),
        SplitSpec("acquisition", 16, 2),
        SplitSpec("test", 6, 3, reject_collisions=True),
        SplitSpec("validation", 5, 4),
    )
    generate_dataset(root, game, splits, shard_size=64)
    return root, game


@pytest.fixture(scope="module")
def uninterrupted(dataset, tmp_path_factory):
    root, game = dataset
    out = tmp_path_factory.mktemp("experiment")
    summary = E.run_experiment(out, root, game, CONFIG, log=lambda s: None)
    return out, summary


def _records(out):
    recs = {}
    for path in sorted((out / "results").glob("*.json")):
        rec = json.loads(path.read_text())
        rec.pop("seconds")
        recs[path.name] = rec
    return recs


def test_every_unit_and_the_report_are_written(uninterrupted) -> None:
    out, summary = uninterrupted
    recs = _records(out)
    assert sorted(recs) == [f"{m}-{s:04d}.json" for m in ("active", "static", "value") for s in (3, 5)]
    for rec in recs.values():
        c = np.asarray(rec["collision_percent"])
        assert c.shape == (2,) and np.all((c >= 0) & (c <= 100))
        assert np.asarray(rec["costate_error"]).shape == (2, 2, 2)
    # the active learners start from the static networks of the smallest size
    start = dict(recs["active-0003.json"])
    assert start.pop("note")
    assert start | {"method": "static"} == recs["static-0003.json"]
    grown = recs["active-0005.json"]
    assert grown["iterations"] == 2 and grown["failed_solves"] == [0, 0]
    # 3 trajectories from t0 = 0 (31 samples each) plus 2 games from t0 >= 0
    assert all(3 * 31 < n <= 5 * 31 for n in grown["training_samples"])
    assert [r["size"] for r in summary["rows"]] == [3, 5]
    assert "p_static_vs_active" in summary["rows"][1]
    for name in ("RESULTS.md", "summary.json", "fig3a_collisions.png", "fig3b_costate_error.png", "fig4_trajectories.png"):
        assert (out / "report" / name).stat().st_size > 0


def test_solver_in_the_loop_runs_from_every_test_state(dataset, uninterrupted) -> None:
    root, game = dataset
    out, summary = uninterrupted
    loop = json.loads((out / "mpc" / "closed_loop.json").read_text())
    assert loop["n_states"] == 6 and loop["re_solves"] == 6 * 100 and loop["dt"] == 0.03
    assert loop["re_solves_converged"] == loop["re_solves"]
    assert summary["solver_in_the_loop"] == loop
    test = nash_jax.load_dataset(root, game)["test"]
    with np.load(out / "mpc" / "closed_loop.npz") as z:
        np.testing.assert_array_equal(z["states"][:, 0], test["x0"])
        assert z["states"].shape == (6, 101, 4)
        assert loop["collision_percent"] == pytest.approx(100.0 * z["collided"].mean())
    assert "Solver in the loop" in (out / "report" / "RESULTS.md").read_text()


def test_solver_in_the_loop_in_the_configuration(dataset, uninterrupted, tmp_path) -> None:
    """A `config.json` written before `solver_in_the_loop` existed resumes as its default
    (`True`); switching it is another configuration; an experiment without it has no row."""
    root, game = dataset
    out, _ = uninterrupted
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    config = json.loads((copy / "config.json").read_text())
    assert config["config"].pop("solver_in_the_loop") is True
    (copy / "config.json").write_text(json.dumps(config))
    assert "solver_in_the_loop" in E.run_experiment(copy, root, game, CONFIG, log=lambda s: None)
    without = dataclasses.replace(CONFIG, solver_in_the_loop=False)
    with pytest.raises(ValueError, match="another configuration"):
        E.run_experiment(copy, root, game, without, log=lambda s: None)
    config["config"]["solver_in_the_loop"] = False
    (copy / "config.json").write_text(json.dumps(config))
    assert "solver_in_the_loop" not in E.run_experiment(copy, root, game, without, log=lambda s: None)
    assert "Solver in the loop" not in (copy / "report" / "RESULTS.md").read_text()


def test_active_state_records_pool_and_choices(uninterrupted) -> None:
    out, _ = uninterrupted
    models, state = E._load_active(out, CONFIG.runs)
    assert state.iteration == 2
    assert np.all(state.solutions == 5)
    # each iteration removes the picked states (picks + spare) from the run's pool
    assert np.all(state.pool.sum(axis=1) == 16 - 2 * 2)
    for chosen, samples in zip(state.chosen, state.samples):
        assert len(chosen) == 2 and len({i for i, _ in chosen}) == 2
        assert samples["structure_y"].shape == (2, 2, 4) and samples["converged"].all()
        assert "costates" not in samples  # dense trajectories are dropped once fitted


class _Killed(Exception):
    pass


def test_killed_experiment_resumes_to_the_same_records(dataset, uninterrupted, tmp_path, monkeypatch) -> None:
    root, game = dataset
    out_ref, _ = uninterrupted
    out = tmp_path / "killed"
    real_unit, real_iteration = E._static_unit, _active.active_iteration
    calls = {"unit": 0, "iteration": 0}

    def unit(*args, **kwargs):
        calls["unit"] += 1
        if calls["unit"] == 3:  # after value-3, value-5
            raise _Killed
        return real_unit(*args, **kwargs)

    def iteration(*args, **kwargs):
        calls["iteration"] += 1
        if calls["iteration"] == 2:  # after the first active iteration was saved
            raise _Killed
        return real_iteration(*args, **kwargs)

    monkeypatch.setattr(E, "_static_unit", unit)
    monkeypatch.setattr(_active, "active_iteration", iteration)
    with pytest.raises(_Killed):
        E.run_experiment(out, root, game, CONFIG, log=lambda s: None)
    assert sorted(p.name for p in (out / "results").glob("*.json")) == ["value-0003.json", "value-0005.json"]
    with pytest.raises(_Killed):
        E.run_experiment(out, root, game, CONFIG, log=lambda s: None)
    assert sorted(p.name for p in (out / "active").glob("iter-*.npz")) == ["iter-001.npz"]
    monkeypatch.undo()
    E.run_experiment(out, root, game, CONFIG, log=lambda s: None)
    assert _records(out) == _records(out_ref)
    loops = [json.loads((o / "mpc" / "closed_loop.json").read_text()) for o in (out, out_ref)]
    assert [{k: v for k, v in r.items() if k != "seconds"} for r in loops][0] == {k: v for k, v in loops[1].items() if k != "seconds"}
    assert sorted(p.name for p in (out / "active").iterdir()) == sorted(p.name for p in (out_ref / "active").iterdir())


def test_another_configuration_is_refused(dataset, uninterrupted) -> None:
    root, game = dataset
    out, _ = uninterrupted
    other = E.ExperimentConfig(sizes=(3, 5), runs=3, max_epochs=30, candidates=6, picks=1, spare=1)
    with pytest.raises(ValueError, match="another configuration"):
        E.run_experiment(out, root, game, other, log=lambda s: None)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(sizes=(5, 3)), "increasing"),
        (dict(sizes=()), "increasing"),
        (dict(runs=0), "runs"),
        (dict(methods=("value", "bogus")), "methods"),
        (dict(methods=("value", "active")), "include `static`"),
        (dict(figure_size=7), "figure_size"),
        (dict(candidates=5, picks=5, spare=1), "candidates"),
        (dict(max_epochs=0), "max_epochs"),
    ],
)
def test_bad_configurations(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        E.ExperimentConfig(**kwargs)


def test_interpolated_samples_of_late_starts(dataset) -> None:
    _, game = dataset
    x0 = nash_jax.latin_hypercube(game, 2, seed=5)
    eq = nash_jax.solve(game, x0, t0=np.array([0.35, 1.2]))
    times = np.arange(31) / 10
    s = _active.interpolated_samples(eq, game, times)
    assert s["grid_states"].shape == (2, 31, 4) and s["grid_costates"].shape == (2, 31, 2, 4)
    valid = s["grid_index"] >= 0
    np.testing.assert_array_equal(valid[0], times >= 0.35)
    np.testing.assert_array_equal(valid[1], times >= 1.2 - 1e-12)
    assert np.all(np.isnan(s["grid_states"][~valid])) and np.all(np.isfinite(s["grid_states"][valid]))
    # the end of the horizon is a grid point: exact terminal state and value
    np.testing.assert_allclose(s["grid_states"][:, -1], np.asarray(eq.states)[:, -1], rtol=1e-12)
    np.testing.assert_allclose(s["grid_values"][:, -1], np.asarray(nash_jax.data.cost_to_go(eq, game))[:, -1], rtol=1e-12)


def test_experiment_command_line(dataset, uninterrupted, tmp_path, capsys) -> None:
    from nash_jax.cli import main

    root, _ = dataset
    out, _ = uninterrupted
    args = ["--sizes", "3,5", "--runs", "2", "--max-epochs", "30"]
    assert main(["experiment", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "e"), *args]) == 2
    assert "manifest" in capsys.readouterr().err
    assert main(["experiment", "--data", str(root), "--out", str(tmp_path / "e"), "--sizes", "5,3"]) == 2
    assert "increasing" in capsys.readouterr().err
    assert main(["experiment", "--data", str(root), "--out", str(tmp_path / "e"), "--methods", "value,active"]) == 2
    # the CLI's Alg. 1 settings (50 candidates, 10 picks) differ from CONFIG's: refused
    assert main(["experiment", "--data", str(root), "--out", str(out), *args]) == 2
    assert "another configuration" in capsys.readouterr().err
