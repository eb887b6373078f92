"""`nash_jax.data.load_reference_mat` on small files written here in the layout of the
paper authors' `BVP_generation` scripts (no third-party data in the tests)."""

import numpy as np
import pytest
import scipy.io

import nash_jax


def _write(path, N=3, K=5, drop=None, **override):
    rng = np.random.default_rng(0)
    t = np.tile(np.linspace(0.0, 3.0, K), N)[None]
    data = dict(t=t, X=rng.normal(size=(4, N * K)), A=rng.normal(size=(8, N * K)),
                V=rng.normal(size=(2, N * K)), U=rng.normal(size=(2, N * K)))  # fmt: skip
    data.update(override)
    if drop:
        del data[drop]
    scipy.io.savemat(path, data)
    return data


def test_trajectories_are_split_and_costs_are_minus_the_stored_values(tmp_path) -> None:
    """Each trajectory's rows, in order; co-states as (player, joint state); values the
    costs (minus the file's `V`); x0 and t0 the first points."""
    path = tmp_path / "ref.mat"
    d = _write(path)
    r = nash_jax.data.load_reference_mat(path)
    assert r.ts.shape == (3, 5) and r.states.shape == (3, 5, 4)
    assert r.costates.shape == (3, 5, 2, 4) and r.values.shape == (3, 5, 2)
    np.testing.assert_array_equal(r.states[1, 2], d["X"][:, 7])
    np.testing.assert_array_equal(r.costates[2, 4, 1], d["A"][4:, 14])
    np.testing.assert_array_equal(r.costates[0, 0, 0], d["A"][:4, 0])
    np.testing.assert_array_equal(r.values[1, 0], -d["V"][:, 5])
    np.testing.assert_array_equal(r.controls[2, 1], d["U"][:, 11])
    np.testing.assert_array_equal(r.x0, d["X"][:, ::5].T)
    np.testing.assert_array_equal(r.t0, [0.0, 0.0, 0.0])


def test_missing_controls_are_nan(tmp_path) -> None:
    _write(tmp_path / "ref.mat", drop="U")
    assert np.all(np.isnan(nash_jax.data.load_reference_mat(tmp_path / "ref.mat").controls))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(drop="A"), "no `A` entry"),
        (dict(X=np.zeros((3, 15))), r"`X` .* shape \(4, M\)"),
        (dict(V=np.zeros((2, 14))), "differ in length"),
        (dict(t=np.r_[np.linspace(0, 3, 5), np.linspace(0, 3, 4), np.linspace(0, 3, 6)][None]),
         "differ in length"),
    ],
)
def test_malformed_files_raise_naming_the_entry(tmp_path, kwargs, message) -> None:
    path = tmp_path / "bad.mat"
    _write(path, **kwargs)
    with pytest.raises(ValueError, match=message):
        nash_jax.data.load_reference_mat(path)


def test_a_file_that_is_not_mat_raises(tmp_path) -> None:
    path = tmp_path / "bad.mat"
    path.write_bytes(b"not a mat file")
    with pytest.raises(ValueError, match="cannot read"):
        nash_jax.data.load_reference_mat(path)
