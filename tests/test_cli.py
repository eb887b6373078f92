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
        "controls": (N, K, P), "guess_values": (N, G, P), "guess_converged": (N, G),
        "guess_residual": (N, G), "guess_iterations": (N, G), "guesses": (G, P),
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
    ],
)
def test_bad_arguments_exit_2(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert capsys.readouterr().err.strip()  # a message was printed
    assert not list(tmp_path.iterdir())  # nothing was written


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


def test_data_builds_resumes_and_inspects(tmp_path, capsys):
    """`nash-jax data` builds the four named splits (tiny sizes), a rerun of the same
    command skips every shard and leaves the files byte-identical, and `data inspect`
    verifies the hashes and prints each split's counts; a bad word exits 2."""
    out = tmp_path / "ds"
    argv = ["data", "--out", str(out), "--n", "3", "--shard-size", "2", "--batch-size", "14",
            "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    first = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {"manifest.json", "train-00000.npz", "test-00000.npz"} <= set(first)
    assert main(argv) == 0
    assert {p.name: p.read_bytes() for p in out.iterdir()} == first
    capsys.readouterr()
    assert main(["data", "inspect", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "SHA-256 verified" in printed
    for split in ("train", "acquisition", "test", "validation"):
        assert any(line.split()[:3] == [split, "3", "3"] for line in printed.splitlines())
    assert main(["data", "frobnicate", str(out)]) == 2
    assert main(["data"]) == 2
