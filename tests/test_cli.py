"""`nash-jax solve` and `nash-jax plot`, run in-process through `nash_jax.cli.main`.

One small solve (4 states, one compile) is shared by the tests of this module.
"""

import json

import numpy as np
import pytest

import nash_jax
from nash_jax._io import FIELDS, load_equilibria, save_equilibria
from nash_jax.cli import main

N = 4
G = 7  # the intersection game's default guesses
OPTIONS = nash_jax.SolverOptions()
# starts: the guesses, their branch completions, the neighbours' warm starts, the
# improvement starts
S = G * (1 + OPTIONS.branch_neighbours) + OPTIONS.neighbour_passes * (
    OPTIONS.neighbours + OPTIONS.improvement_neighbours
)
P, n = 2, 4


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "eq.npz"
    code = main(["solve", "--n", str(N), "--seed", "0", "--out", str(out), "--no-progress"])
    assert code == 0
    return out


def test_solve_writes_all_fields(solved, capsys):
    data = np.load(solved, allow_pickle=False)
    K = data["ts"].shape[1]
    shapes = {
        "x0": (N, n), "t0": (N,), "values": (N, P), "converged": (N,), "residual": (N,),
        "guess": (N,), "ts": (N, K), "states": (N, K, n), "costates": (N, K, P, n),
        "controls": (N, K, P), "guess_values": (N, S, P), "guess_converged": (N, S),
        "guess_residual": (N, S), "guess_iterations": (N, S), "guesses": (G, P),
        "distinct": (N,), "confident": (N,), "guess_status": (N, S), "guess_source": (N, S),
        "discretisation_error": (N,), "steps_per_segment": (N,),
    }  # fmt: skip
    assert set(FIELDS) <= set(shapes)
    for name, shape in shapes.items():
        assert data[name].shape == shape, name
    assert data["converged"].dtype == bool
    # the states are the seeded Latin-hypercube sample of X0
    game = nash_jax.intersection()
    np.testing.assert_allclose(data["x0"], nash_jax.latin_hypercube(game, N, seed=0))
    np.testing.assert_allclose(data["states"][:, 0], data["x0"])
    meta = json.loads(str(data["metadata"]))
    assert meta["nash_jax_version"] == nash_jax.__version__
    assert meta["seed"] == 0 and meta["n"] == N
    assert meta["game"]["class"] == "IntersectionGame"
    assert meta["game"]["params"]["R"] == 70.0
    assert meta["game"]["collision_zone"] == [34.25, 38.75]
    assert meta["solver_options"]["num_segments"] == 30
    # no temporary file left beside the output
    assert [p.name for p in solved.parent.iterdir()] == ["eq.npz"]


def test_load_round_trip(solved):
    eq, meta = load_equilibria(solved)
    assert isinstance(eq, nash_jax.Equilibria)
    assert eq.states.shape[0] == N
    assert np.asarray(meta["guesses"]).shape == (G, P)


@pytest.mark.parametrize("color_by", ["first", "guess"])
def test_plot_writes_png(solved, tmp_path, color_by, capsys):
    out = tmp_path / "fig.png"
    assert main(["plot", str(solved), "--out", str(out), "--color-by", color_by]) == 0
    assert out.stat().st_size > 1000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "unconverged excluded" in capsys.readouterr().out


def test_plot_default_output_name(solved, tmp_path):
    copy = tmp_path / "run.npz"
    copy.write_bytes(solved.read_bytes())
    assert main(["plot", str(copy)]) == 0
    assert (tmp_path / "run.png").stat().st_size > 0


def test_plot_excludes_unconverged(solved, tmp_path, capsys):
    """Mark every state unconverged but one: the plot draws one trajectory."""
    eq, _ = load_equilibria(solved)
    converged = np.zeros(N, dtype=bool)
    converged[0] = True
    eq = eq.__class__(**{f: (converged if f == "converged" else getattr(eq, f)) for f in FIELDS})
    path = tmp_path / "one.npz"
    save_equilibria(path, eq, nash_jax.intersection(), nash_jax.SolverOptions(), seed=0)
    assert main(["plot", str(path), "--out", str(tmp_path / "one.png")]) == 0
    assert f"drew 1 of {N} trajectories ({N - 1} unconverged excluded)" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["frobnicate"],
        ["solve", "--seed", "0", "--out", "x.npz"],  # --n missing
        ["solve", "--n", "0", "--out", "x.npz"],
        ["solve", "--n", "three", "--out", "x.npz"],
        ["solve", "--n", "2", "--out", "x.npz", "--batch-size", "-1"],
        ["solve", "--n", "2", "--out", "x.npz", "--t0", "nan"],
        ["solve", "--n", "2", "--out", "x.npz", "--t0", "3.0"],  # t0 must be < T = 3
        ["solve", "--n", "2", "--out", "x.txt"],
        ["plot"],
        ["plot", "does-not-exist.npz"],
        ["plot", "x.npz", "--color-by", "rainbow"],
        ["data", "--out", "d", "--cold-fraction", "1"],
        ["data", "--out", "d", "--cold-fraction", "half"],
        ["solve", "--n", "2", "--out", "x.npz", "--improvement-neighbours", "-1"],
        ["data", "--out", "d", "--improvement-neighbours", "two"],
    ],
)
def test_bad_arguments_exit_2(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert capsys.readouterr().err.strip()  # a message was printed
    assert not list(tmp_path.iterdir())  # nothing was written


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--learning-rate", "0", "must be a finite number > 0"),
        ("--learning-rate", "inf", "must be finite"),
        ("--trajectory-weight", "-1", "must be a finite number >= 0"),
        ("--trajectory-weight", "x", "expected a number"),
    ],
)
def test_number_arguments_name_the_accepted_range(flag, value, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = ["train", "--data", "d", "--model", "costate", "--n-train", "5", "--out", "o", flag, value]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert flag in err and message in err
    assert not list(tmp_path.iterdir())


def test_plot_rejects_foreign_npz(tmp_path, capsys):
    path = tmp_path / "other.npz"
    np.savez(path, a=np.zeros(3))
    assert main(["plot", str(path)]) == 2
    assert "metadata" in capsys.readouterr().err


def test_help_exits_0(capsys):
    assert main(["--help"]) == 0
    assert "solve" in capsys.readouterr().out


def test_progress_maps_any_unit_to_states():
    """`solve` may report lanes (state x guess pairs); the bar counts states."""
    from nash_jax.cli import _Progress

    bar = _Progress(4, enabled=False)
    bar(7, 28)
    assert bar.states == 1 and bar.first_seconds is not None
    bar(27, 28)
    assert bar.states == 3
    bar.finish()
    assert bar.states == 4
    bar.close()


DATA_ARGV = ["--n", "3", "--shard-size", "2", "--batch-size", "14", "--no-progress"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """`nash-jax data` on the four named splits, 3 states each (tiny sizes)."""
    out = tmp_path_factory.mktemp("data") / "ds"
    assert main(["data", "--out", str(out), *DATA_ARGV]) == 0
    return out


def test_data_builds_resumes_and_inspects(dataset, capsys):
    """`nash-jax data` builds the four named splits, a rerun of the same command skips
    every shard and leaves the files byte-identical, and `data inspect` verifies the
    hashes and prints each split's counts, the co-state structure's reconstruction error
    and interaction types; a bad word exits 2."""
    out = dataset
    first = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {"manifest.json", "train-00000.npz", "test-00000.npz"} <= set(first)
    assert main(["data", "--out", str(out), *DATA_ARGV]) == 0
    assert {p.name: p.read_bytes() for p in out.iterdir()} == first
    capsys.readouterr()
    assert main(["data", "inspect", str(out)]) == 0
    printed = capsys.readouterr().out
    lines = printed.splitlines()
    assert "SHA-256 verified" in printed and "nash_jax.dataset/2" in printed
    for split in ("train", "acquisition", "test", "validation"):
        assert any(line.split()[:3] == [split, "3", "3"] for line in lines)
    # the structure table: stored arrays, a row per split and one for all 12 states
    assert "stored in the shards" in printed
    table = lines.index(next(line for line in lines if line.startswith("split ") and "rel. err" in line))
    rows = {line.split()[0]: line.split() for line in lines[table + 1 : table + 6]}
    assert set(rows) == {"train", "acquisition", "test", "validation", "all"}
    assert rows["all"][1] == "12"
    ds = nash_jax.load_dataset(out)
    game = ds.game()
    for name, split in ds.splits.items():  # the numbers of structure_report
        fit = nash_jax.data.split_structure(split, game)
        at_t0 = nash_jax.data.structure_report(fit, sample_index=split["grid_index"])
        want = [100 * at_t0["median_relative_error"], 100 * at_t0["control_match"],
                100 * nash_jax.data.structure_report(fit)["control_match"]]  # fmt: skip
        got = [float(v.rstrip("%")) for v in rows[name][2:5]]
        np.testing.assert_allclose(got, want, rtol=0, atol=0.005, err_msg=name)
    types = lines.index(next(line for line in lines if line.startswith("split ") and " 0 " in line + " "))
    counts = {line.split()[0]: [int(v) for v in line.split()[1:]] for line in lines[types + 1 : types + 6]}
    assert all(sum(c) == 3 for k, c in counts.items() if k != "all") and sum(counts["all"]) == 12
    assert main(["data", "frobnicate", str(out)]) == 2
    assert main(["data"]) == 2


def _fake_figure_solve(game, x0, t0=0.0, **kwargs):
    """Straight trajectories whose co-states have the paper's structure: player 1 yields
    (`q_1 = 100`) when behind, is pushed forward (`q_1 = -10`) when ahead."""
    from nash_jax.data import reconstruct_costate

    x0 = np.atleast_2d(np.asarray(x0, dtype=float))
    N, K = len(x0), 31
    t0 = np.broadcast_to(np.asarray(t0, dtype=float), (N,)).copy()
    T = float(game.horizon)
    ts = np.linspace(t0, T, K, axis=1)
    states = x0[:, None, :] + np.stack([x0[:, 1], 0 * x0[:, 1], x0[:, 3], 0 * x0[:, 3]], -1)[:, None] * (ts - t0[:, None])[..., None]
    y = np.zeros((N, 2, 4))
    y[..., 1], y[..., 2] = t0[:, None], (t0 + 0.5 * (T - t0))[:, None]
    y[:, 0, 3] = np.where(x0[:, 0] < x0[:, 2], 100.0, -10.0)
    y[:, 1, 3] = -y[:, 0, 3] / 10
    lam_d, lam_v = reconstruct_costate(y, ts, game)
    costates = np.zeros((N, K, 2, 4))
    costates[:, :, 0, 0], costates[:, :, 0, 1] = lam_d[..., 0], lam_v[..., 0]
    costates[:, :, 1, 2], costates[:, :, 1, 3] = lam_d[..., 1], lam_v[..., 1]
    v1 = np.where(x0[:, 0] < x0[:, 2], 1000.0, 1.0)
    return nash_jax.Equilibria(
        x0=x0, t0=t0, values=np.stack([v1, v1], 1), converged=np.ones(N, bool),
        residual=np.zeros(N), guess=np.zeros(N, int), ts=ts, states=states,
        costates=costates, controls=np.clip(lam_v / 2, -5, 10),
        guess_values=np.zeros((N, 1, 2)), guess_converged=np.ones((N, 1), bool),
        guess_residual=np.zeros((N, 1)), guess_iterations=np.ones((N, 1), int),
        distinct=np.ones(N, int), confident=np.ones(N, bool),
        guess_status=np.zeros((N, 1), np.int8), guess_source=np.full((N, 1), -1),
        discretisation_error=np.zeros(N), steps_per_segment=np.full(N, 10),
    )  # fmt: skip


def test_plot_dataset_draws_figure_2_and_caches_the_slices(dataset, tmp_path, monkeypatch, capsys):
    """`nash-jax plot --dataset DIR --out OUT`: the six panels and the combined figure
    from the dataset (slices solved by a stand-in for `nash_jax.solve`), and the second
    run reads the slices from the cache."""
    from nash_jax.paper import _figures

    solved = []
    monkeypatch.setattr(_figures, "solve", lambda game, x0, t0, **kw: solved.append(len(x0)) or _fake_figure_solve(game, x0, t0))
    out = tmp_path / "fig2"
    argv = ["plot", "--dataset", str(dataset), "--out", str(out), "--grid", "3", "--no-progress"]
    assert main(argv) == 0
    assert solved == [18]
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["fig2.png", "fig2_slices.npz"] + [f"fig2{p}.png" for p in "abcdef"]
    )
    printed = capsys.readouterr().out
    assert "18 of 18 states converged (solved" in printed and "drew 3 trajectories of train" in printed
    assert "q1 > 0 (player 1 yields) 33 %" in printed  # d1 < d2 on 3 of the 9 grid points
    assert main(argv) == 0 and solved == [18]
    assert "read from the cache" in capsys.readouterr().out
    assert main(["plot", "--dataset", str(dataset), "--out", str(tmp_path / "f.png"), "--grid", "3",
                 "--split", "test", "--no-progress"]) == 0  # fmt: skip
    assert (tmp_path / "f.png").is_file() and (tmp_path / "f_slices.npz").is_file()


@pytest.mark.parametrize(
    "extra",
    [
        [],  # no --out
        ["--out", "x.txt"],
        ["--out", "o", "--split", "nope"],
        ["--out", "o", "--grid", "1"],
        ["--out", "o", "eq.npz"],  # both a file and a dataset
    ],
)
def test_plot_dataset_bad_arguments_exit_2(dataset, extra, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["plot", "--dataset", str(dataset), *extra]) == 2
    assert capsys.readouterr().err.strip()
    assert not list(tmp_path.iterdir())
    assert main(["plot", "--dataset", str(tmp_path / "missing"), "--out", "o"]) == 2
    assert main(["plot", "eq.npz", "--grid", "3"]) == 2


def test_search_summary_counts_every_start(solved):
    """The summary `nash-jax solve` prints counts the single-start states and every
    start's status as the saved arrays hold them."""
    from nash_jax.cli import search_summary

    eq, _ = load_equilibria(solved)
    text = search_summary(eq)
    single = int(np.sum(np.asarray(eq.converged) & ~np.asarray(eq.confident)))
    assert f"single-start (not confident): {single};" in text
    status = np.asarray(eq.guess_status)
    assert f"converged {int(np.sum(status == 0))}," in text
    assert f"(not run {int(np.sum(status == 5))})" in text
    assert int(np.sum(status == 0)) == int(np.asarray(eq.guess_converged).sum())
    # the paper's game: every solution on the default grid
    assert f"RK4 steps per segment 10: {int(np.asarray(eq.converged).sum())}" in text


def test_files_without_the_search_fields_load_with_them_derived(solved, tmp_path):
    """An `.npz` written before `distinct`, `confident`, `guess_status` and `guess_source`
    existed loads, with them derived from the per-guess arrays: the same counts, statuses
    CONVERGED / NOT_RUN where the saved ones say so, no warm-start source."""
    from nash_jax._io import SEARCH_FIELDS

    old = tmp_path / "old.npz"
    with np.load(solved, allow_pickle=False) as data:
        np.savez(old, **{k: data[k] for k in data.files
                         if k not in SEARCH_FIELDS + ("discretisation_error", "steps_per_segment")})
    new, _ = load_equilibria(solved)
    eq, _ = load_equilibria(old)
    np.testing.assert_array_equal(eq.distinct, new.distinct)
    np.testing.assert_array_equal(eq.confident, new.confident)
    for s in (nash_jax.GuessStatus.CONVERGED, nash_jax.GuessStatus.NOT_RUN):
        np.testing.assert_array_equal(eq.guess_status == s, new.guess_status == s)
    assert np.all(eq.guess_source == -1)
    assert np.all(np.isnan(eq.discretisation_error))  # not estimated then
    assert np.all(eq.steps_per_segment == 0)  # not recorded then
    with np.load(solved, allow_pickle=False) as data:
        np.savez(old, **{k: data[k] for k in data.files if k != "distinct"})
    with pytest.raises(ValueError, match="distinct"):
        load_equilibria(old)
