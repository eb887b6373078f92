"""The paper's Fig. 2 from a dataset (`nash_jax.paper._figures`).

`nash_jax.solve` is replaced by `fake_solve`, which returns synthetic equilibria with a
known co-state structure in milliseconds: player `i` yields (`q_i = 100`) when it is
behind, and is pushed forward (`q_i = -10`) when it is ahead; so the slices, the cache and
the drawing are tested without a compilation. The real slices of runs/paper are in
docs/DATASETS.md.
"""

from pathlib import Path

import numpy as np
import pytest

import nash_jax
from nash_jax.paper import _figures
from nash_jax._io import game_metadata, options_metadata
from nash_jax.data import Dataset, FORMAT, reconstruct_costate

K = 31
Q_BEHIND, Q_AHEAD = 100.0, -10.0


def fake_structure(x0, t0, T):
    """`y (N, 2, 4)`: one-sided steps ending halfway through `[t0, T]` (a grid point)."""
    d1, d2 = x0[:, 0], x0[:, 2]
    y = np.zeros((len(x0), 2, 4))
    for i, behind in enumerate((d1 < d2, d2 < d1)):
        y[:, i, 1] = t0
        y[:, i, 2] = t0 + 0.5 * (T - t0)
        y[:, i, 3] = np.where(behind, Q_BEHIND, Q_AHEAD)
    return y


def fake_solve(game, x0, t0=0.0, **kwargs):
    """Synthetic `Equilibria`: straight trajectories, co-states of `fake_structure`,
    `V_1 = 1000` behind and `1 + t0` ahead; the last state does not converge."""
    x0 = np.atleast_2d(np.asarray(x0, dtype=float))
    N = len(x0)
    t0 = np.broadcast_to(np.asarray(t0, dtype=float), (N,)).copy()
    T = float(game.horizon)
    ts = np.linspace(t0, T, K, axis=1)
    s = ts - t0[:, None]
    states = np.stack([x0[:, 0:1] + x0[:, 1:2] * s, np.repeat(x0[:, 1:2], K, 1),
                       x0[:, 2:3] + x0[:, 3:4] * s, np.repeat(x0[:, 3:4], K, 1)], axis=-1)  # fmt: skip
    lam_d, lam_v = reconstruct_costate(fake_structure(x0, t0, T), ts, game)
    costates = np.zeros((N, K, 2, 4))
    for i, (di, vi) in enumerate(game.player_states):
        costates[:, :, i, di], costates[:, :, i, vi] = lam_d[..., i], lam_v[..., i]
    converged = np.ones(N, bool)
    converged[-1] = False
    v1 = np.where(x0[:, 0] < x0[:, 2], 1000.0, 1.0 + t0)
    values = np.where(converged[:, None], np.stack([v1, v1[::-1]], axis=1), np.nan)
    G = 2
    return nash_jax.Equilibria(
        x0=x0, t0=t0, values=values, converged=converged, residual=np.zeros(N),
        guess=np.zeros(N, int), ts=ts, states=states, costates=costates,
        controls=np.clip(lam_v / 2, -5, 10), guess_values=np.zeros((N, G, 2)),
        guess_converged=np.ones((N, G), bool), guess_residual=np.zeros((N, G)),
        guess_iterations=np.ones((N, G), int), distinct=converged.astype(int),
        confident=converged, guess_status=np.zeros((N, G), np.int8),
        guess_source=np.full((N, G), -1), discretisation_error=np.where(converged, 0.0, np.nan),
        steps_per_segment=np.full(N, 10),
    )  # fmt: skip


@pytest.fixture
def calls(monkeypatch):
    """Count the (fake) solves of `nash_jax.paper._figures`."""
    made = []

    def counted(game, x0, t0=0.0, **kwargs):
        made.append(len(np.atleast_2d(x0)))
        return fake_solve(game, x0, t0, **kwargs)

    monkeypatch.setattr(_figures, "solve", counted)
    return made


@pytest.fixture
def dataset(game):
    """A `Dataset` of 12 fake trajectories (split `train`), as `load_dataset` returns one."""
    x0 = nash_jax.latin_hypercube(game, 12, seed=0)
    eq = fake_solve(game, x0)
    split = {name: np.asarray(getattr(eq, name)) for name in eq.__dataclass_fields__}
    manifest = {
        "format": FORMAT,
        "config": {"game": game_metadata(game), "solver_options": options_metadata(nash_jax.SolverOptions())},
    }
    return Dataset(Path("fake"), manifest, np.arange(31) / 10, {"train": split})


def test_slice_states_are_the_papers_slices(game) -> None:
    d1, d2, t, x0, t0 = _figures.slice_states(game, 4)
    np.testing.assert_allclose(d1, np.linspace(15, 20, 4))
    np.testing.assert_allclose(d2, np.linspace(15, 20, 4))
    np.testing.assert_allclose(t, [0.0, 0.75, 1.5, 2.25])
    dd, dt = x0[:16], x0[16:]
    np.testing.assert_array_equal(dd[:, [1, 3]], 18.0)
    np.testing.assert_array_equal(t0[:16], 0.0)
    np.testing.assert_array_equal(dd[:4, 2], 15.0)  # d2 is the slow axis
    np.testing.assert_allclose(dd[:4, 0], d1)
    np.testing.assert_array_equal(dt[:, [1, 3]], 18.0)
    np.testing.assert_array_equal(dt[:, 2], 17.5)
    np.testing.assert_allclose(t0[16:].reshape(4, 4), np.repeat(t[:, None], 4, axis=1))
    with pytest.raises(ValueError, match="grid"):
        _figures.slice_states(game, 1)
    with pytest.raises(ValueError, match="two-player"):
        _figures.slice_states(nash_jax.intersection(3), 3)


def test_slices_are_solved_once_fitted_and_cached(game, calls, tmp_path) -> None:
    cache = tmp_path / "slices.npz"
    slices, hit = _figures.solve_slices(game, 4, cache=cache)
    assert not hit and calls == [32]  # both slices in one solve
    # the fitted q_1 is the structure the equilibria were made of, on the right axes
    D1, D2 = np.meshgrid(slices.d1, slices.d2)
    want = np.where(D1 < D2, Q_BEHIND, Q_AHEAD)
    got = slices.landscape("q", "dd")
    np.testing.assert_allclose(got, want, rtol=1e-9)
    assert not slices.converged[-1] and np.isnan(slices.landscape("q", "dt")[-1, -1])
    D1t, Tt = np.meshgrid(slices.d1, slices.t)
    v = slices.landscape("value", "dt")
    np.testing.assert_allclose(v[:-1, :], np.where(D1t < 17.5, 1000.0, 1.0 + Tt)[:-1, :])
    # again: from the cache, nothing solved, the same arrays
    again, hit = _figures.solve_slices(game, 4, cache=cache)
    assert hit and calls == [32]
    for name in ("x0", "t0", "values", "converged", "structure_y"):
        np.testing.assert_array_equal(getattr(again, name), getattr(slices, name))
    # another grid, or another game, is solved again (and replaces the cache)
    _, hit = _figures.solve_slices(game, 3, cache=cache)
    assert not hit and calls == [32, 18]
    _, hit = _figures.solve_slices(nash_jax.intersection(b=2e4), 3, cache=cache)
    assert not hit and calls == [32, 18, 18]
    assert not list(tmp_path.glob(".*.tmp"))
    # a damaged cache is recomputed
    cache.write_bytes(b"not an npz")
    _, hit = _figures.solve_slices(game, 3, cache=cache)
    assert not hit and calls == [32, 18, 18, 18]


def test_figure_2_writes_every_panel(dataset, calls, tmp_path) -> None:
    out = tmp_path / "fig"
    summary = _figures.plot_figure2(dataset, out, grid=3, trajectories=5)
    names = ["fig2.png"] + [f"fig2{p}.png" for p in "abcdef"]
    assert summary["files"] == [str(out / n) for n in names]
    for n in names:
        raw = (out / n).read_bytes()
        assert raw[:8] == b"\x89PNG\r\n\x1a\n" and len(raw) > 5000, n
    assert (out / "fig2_slices.npz").is_file() and not summary["from_cache"]
    assert summary["trajectories"] == 5 and summary["solved"] == 18 and summary["converged"] == 17
    assert summary["dd"]["V1_max"] == 1000.0
    assert summary["dd"]["q1>0"] + summary["dd"]["q1<0"] == pytest.approx(1.0)
    # redrawing reads the cache
    assert _figures.plot_figure2(dataset, out, grid=3)["from_cache"] and calls == [18]
    # one .png: the combined figure, the cache beside it
    single = _figures.plot_figure2(dataset, tmp_path / "one.png", grid=3)
    assert single["files"] == [str(tmp_path / "one.png")]
    assert (tmp_path / "one_slices.npz").is_file()


def test_figure_2_bad_arguments(dataset, calls, tmp_path) -> None:
    with pytest.raises(ValueError, match="no split 'nope'"):
        _figures.plot_figure2(dataset, tmp_path, split="nope")
    with pytest.raises(ValueError, match="trajectories"):
        _figures.plot_figure2(dataset, tmp_path, trajectories=0)
    assert calls == [] and not list(tmp_path.iterdir())
