"""Bad input gets a clear error, never a raw traceback or a silently wrong answer: damaged
files thrown at the loaders and at `nash-jax plot`, random shapes, dtypes and NaNs at
`solve`, outputs that cannot be written refused before any work (docs/CLI.md, "Exit
codes"). No test here compiles a solve: the equilibria are synthetic
(`test_figures.fake_solve`), and every `solve` call is refused by its input checks.
"""

from __future__ import annotations

import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_figures import fake_solve

import nash_jax
from nash_jax._io import FIELDS, load_equilibria, save_equilibria
from nash_jax.cli import main

HYPOTHESIS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
X0 = np.array([(15.0, 25.0, 20.0, 18.0), (19.5, 23.5, 15.5, 18.5), (17.0, 20.0, 18.0, 21.0)])


@pytest.fixture(scope="module")
def eq_file(tmp_path_factory, game):
    path = tmp_path_factory.mktemp("eq") / "eq.npz"
    save_equilibria(path, fake_solve(game, X0), game, nash_jax.SolverOptions(), seed=0)
    return path


def _damaged(raw: bytes, data) -> bytes:
    """`raw` cut short, or with up to eight bytes overwritten (drawn by hypothesis)."""
    raw = bytearray(raw)
    if data.draw(st.booleans(), label="truncate"):
        return bytes(raw[: data.draw(st.integers(0, len(raw) - 1), label="length")])
    for _ in range(data.draw(st.integers(1, 8), label="bytes")):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    return bytes(raw)


def _same(eq, reference) -> bool:
    return all(np.array_equal(np.asarray(getattr(eq, f)), np.asarray(getattr(reference, f)), equal_nan=True)
               for f in FIELDS)  # fmt: skip


@HYPOTHESIS
@given(data=st.data())
def test_damaged_equilibria_files_load_intact_or_raise_value_error(eq_file, tmp_path, data) -> None:
    """Any bytes overwritten, or the file cut short: `load_equilibria` returns exactly the
    saved arrays (the damage hit bytes no reader uses) or raises `ValueError`."""
    reference, _ = load_equilibria(eq_file)
    path = tmp_path / "damaged.npz"
    path.write_bytes(_damaged(eq_file.read_bytes(), data))
    try:
        eq, _ = load_equilibria(path)
    except ValueError as e:
        assert str(path) in str(e)
    else:
        assert _same(eq, reference)


def _damage_an_entry(src, dst) -> None:
    """`dst`: `src` with bytes inside the compressed data of the `values` entry changed
    and its zip index left intact."""
    raw = bytearray(src.read_bytes())
    with zipfile.ZipFile(src) as z:
        info = z.getinfo("values.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    for k in range(start + info.compress_size // 2, start + info.compress_size // 2 + 4):
        raw[k] ^= 0xFF
    dst.write_bytes(bytes(raw))


def test_plot_reports_damaged_files_and_arrays_of_different_lengths(eq_file, tmp_path, capsys) -> None:
    damaged = tmp_path / "crc.npz"
    _damage_an_entry(eq_file, damaged)
    assert main(["plot", str(damaged)]) == 2
    err = capsys.readouterr().err
    assert "error" in err and "unreadable" in err and "Traceback" not in err
    with np.load(eq_file) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["values"] = arrays["values"][:-1]
    short = tmp_path / "short.npz"
    np.savez(short, **arrays)
    assert main(["plot", str(short)]) == 2
    assert "do not share one leading axis of states" in capsys.readouterr().err
    assert not (tmp_path / "crc.png").exists() and not (tmp_path / "short.png").exists()


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_plot_on_damaged_files_exits_0_or_2(eq_file, tmp_path, data, capsys) -> None:
    raw = bytearray(eq_file.read_bytes())
    for _ in range(data.draw(st.integers(1, 4))):
        raw[data.draw(st.integers(0, len(raw) - 1))] ^= data.draw(st.integers(1, 255))
    path = tmp_path / "d.npz"
    path.write_bytes(bytes(raw))
    code = main(["plot", str(path), "--out", str(tmp_path / "d.png")])
    err = capsys.readouterr().err
    assert code in (0, 2) and "Traceback" not in err
    assert (code == 2) == bool(err.strip())


@st.composite
def _bad_states(draw):
    """`x0` arrays `solve` must refuse: a wrong shape, a non-float dtype that does not
    convert, or NaN / inf entries in a well-shaped array."""
    kind = draw(st.sampled_from(["shape", "nonfinite", "dtype"]))
    if kind == "shape":
        shape = draw(st.lists(st.integers(0, 5), min_size=0, max_size=3).filter(
            lambda s: not (len(s) == 1 and s[0] == 4) and not (len(s) == 2 and s[0] >= 1 and s[1] == 4)))  # fmt: skip
        return np.ones(shape)
    if kind == "dtype":
        return np.array([["a", "b", "c", "d"]])
    x = np.tile(X0[:1], (draw(st.integers(1, 4)), 1))
    i, j = draw(st.integers(0, len(x) - 1)), draw(st.integers(0, 3))
    x[i, j] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    return x


@HYPOTHESIS
@given(x0=_bad_states())
def test_solve_refuses_bad_states_with_value_error(game, x0) -> None:
    with pytest.raises(ValueError, match="x0"):
        nash_jax.solve(game, x0)


@HYPOTHESIS
@given(t0=st.one_of(st.floats(allow_nan=True, allow_infinity=True).filter(lambda t: not 0 <= t < 3.0),
                    st.lists(st.floats(0, 2.9), min_size=2, max_size=5)))  # fmt: skip
def test_solve_refuses_bad_initial_times_with_value_error(game, t0) -> None:
    with pytest.raises(ValueError, match="t0"):
        nash_jax.solve(game, X0[0], t0)


@HYPOTHESIS
@given(shape=st.lists(st.integers(0, 4), min_size=0, max_size=3).filter(lambda s: not (len(s) == 2 and s[0] >= 1 and s[1] == 2)),
       fill=st.sampled_from([0.0, np.nan]))  # fmt: skip
def test_solve_refuses_bad_guesses_with_value_error(game, shape, fill) -> None:
    with pytest.raises(ValueError, match="guesses"):
        nash_jax.solve(game, X0[0], guesses=np.full(shape, fill))


def test_solve_under_a_jax_transformation_names_the_differentiable_api(game) -> None:
    x = jnp.asarray(X0[0])
    for transform in (jax.grad, jax.jit):
        with pytest.raises(TypeError, match="differentiable_equilibria"):
            transform(lambda x: nash_jax.solve(game, x).values.sum())(x)


@pytest.mark.parametrize(
    "command",
    [
        ["solve", "--n", "2", "--out", "{blocked}/eq.npz"],
        ["plot", "{eq}", "--out", "{blocked}/eq.png"],
        ["data", "--out", "{blocked}/ds", "--n", "2"],
        ["data", "--out", "{blocked}", "--n", "2"],  # an existing file as the directory
    ],
)
def test_unwritable_outputs_are_refused_before_any_work(command, eq_file, tmp_path, monkeypatch, capsys) -> None:
    """`blocked` is a file, so nothing can be created under it (a test that holds also
    for root, whom permission bits do not stop)."""
    from nash_jax.paper import _plot
    from nash_jax.data import _dataset

    def work(*a, **k):
        raise AssertionError("work started before the output was checked")

    monkeypatch.setattr(nash_jax, "solve", work)
    monkeypatch.setattr(nash_jax, "generate_dataset", work)
    monkeypatch.setattr(_dataset, "solve", work)
    monkeypatch.setattr(_plot, "plot_trajectories", work)
    blocked = tmp_path / "blocked"
    blocked.write_text("a file")
    argv = [a.format(blocked=blocked, eq=eq_file) for a in command] + ["--no-progress"] * (command[0] != "plot")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--out" in err and str(blocked) in err and "Traceback" not in err


@pytest.mark.parametrize("seed", ["-1", "x"])
@pytest.mark.parametrize("command", [["solve", "--n", "2", "--out", "x.npz"], ["data", "--out", "d", "--n", "2"]])
def test_negative_seeds_are_refused(command, seed, tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    assert main([*command, "--seed", seed]) == 2
    assert "--seed" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "manifest",
    [
        '{"format": "nash_jax.dataset/2", "config": {}}',  # no splits
        '{"format": "nash_jax.dataset/2", "config": {}, "splits": {"train": {"complete": true, "shards": [{}]}}}',
        '{"format": "nash_jax.dataset/2", "config": {}, "splits": {"train": 3}}',
        '{"format": "nash_jax.dataset/2"',
        "[]",
    ],
)
def test_data_inspect_on_a_damaged_manifest_exits_2(manifest, tmp_path, capsys) -> None:
    (tmp_path / "manifest.json").write_text(manifest)
    assert main(["data", "inspect", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "manifest.json" in err and "Traceback" not in err


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, game):
    from nash_jax.learn import _checkpoint, _models

    path = tmp_path_factory.mktemp("models") / "models.eqx"
    models = _models.make_models("costate", game, None, jax.random.split(jax.random.key(0), 2))
    _checkpoint.save_models(path, models, metadata={"note": "test"})
    return path, models


@HYPOTHESIS
@given(data=st.data())
def test_damaged_checkpoints_load_intact_or_raise_value_error(checkpoint, tmp_path, data) -> None:
    from nash_jax.learn import load_models

    path, models = checkpoint
    damaged = tmp_path / "damaged.eqx"
    damaged.write_bytes(_damaged(path.read_bytes(), data))
    try:
        loaded, _ = load_models(damaged)
    except ValueError:
        return
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(models)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_checkpoint_whose_header_parses_but_lost_a_key_is_refused(checkpoint, tmp_path) -> None:
    """The header is JSON without a hash: a damaged key leaves it readable (hypothesis
    found `player_states` garbled into a KeyError)."""
    from nash_jax.learn import load_models

    path, _ = checkpoint
    damaged = tmp_path / "header.eqx"
    damaged.write_bytes(path.read_bytes().replace(b'"player_states"', b'"plbyer_states"', 1))
    with pytest.raises(ValueError, match="header is damaged"):
        load_models(damaged)
