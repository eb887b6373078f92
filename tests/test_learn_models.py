"""Value and co-state networks, their normalisation and checkpoints (`nash_jax.learn`,
docs/LEARNING.md).

`synthetic_split` crafts a split dict in the layout of a loaded dataset (constant-speed
trajectories, co-states rebuilt from a known structure): the learning tests need its
shapes and consistency, not solved equilibria. The other learning test files import it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nash_jax
from nash_jax import learn
from nash_jax.data import reconstruct_costate
from nash_jax.learn import _checkpoint, _columns, _normalisation

TIMES = np.arange(31) / 10


def synthetic_split(game, n: int, seed: int, late: int = 1) -> dict:
    """`n` constant-speed trajectories from uniform states of X0, structure `y` known
    (player 1 has a co-state step when ahead), the last `late` starting at t0 = 0.5 (earlier samples
    invalid), as a loaded split's dict (with `structure_y`)."""
    rng = np.random.default_rng(seed)
    lo, hi = (np.asarray(a) for a in game.initial_state_box())
    x0 = lo + (hi - lo) * rng.random((n, 4))
    K = TIMES.size
    P = 2
    states = np.empty((n, K, 4))
    states[:, :, 1::2] = x0[:, None, 1::2]
    states[:, :, 0::2] = x0[:, None, 0::2] + x0[:, None, 1::2] * TIMES[None, :, None]
    v = x0[:, 1::2]
    y = np.stack([-2 * (v - 18.0), np.full((n, P), 3.0), np.full((n, P), 3.0), np.zeros((n, P))], -1)
    step = x0[:, 0] > x0[:, 2]  # player 1 ahead: a step, a smooth function of x0
    y[step, 0, 1] = 0.0
    y[step, 0, 2] = 0.5 + 0.4 * (x0[step, 0] - 15.0)
    y[step, 0, 3] = np.where(x0[step, 1] > x0[step, 3], -40.0, 40.0)
    lam_d, lam_v = reconstruct_costate(y, np.broadcast_to(TIMES, (n, K)), game)  # (n, K, P)
    costates = 0.01 * rng.standard_normal((n, K, P, 4))
    for i, (d, vi) in enumerate(game.player_states):
        costates[:, :, i, d] = lam_d[..., i]
        costates[:, :, i, vi] = lam_v[..., i]
    values = 5.0 + (v[:, None, :] - 18.0) ** 2 * (3.0 - TIMES[None, :, None]) + 300.0 * step[:, None, None]
    controls = np.clip(0.5 * lam_v, -5.0, 10.0)
    index = np.broadcast_to(np.arange(K), (n, K)).copy()
    t0 = np.zeros(n)
    for j in range(n - late, n):
        t0[j] = 0.5
        before = TIMES < 0.5 - 1e-9
        index[j, before] = -1
        for a in (states, values, costates, controls):
            a[j, before] = np.nan
    return dict(x0=x0, t0=t0, states=states, grid_states=states, grid_values=values, grid_costates=costates,
                grid_controls=controls, grid_index=index, structure_y=y)  # fmt: skip


def _arrays(tree):
    return jax.tree.leaves(eqx.filter(tree, eqx.is_array))


@pytest.fixture(scope="module")
def split(game):
    return synthetic_split(game, 12, seed=0)


@pytest.fixture(scope="module")
def train_set(game, split):
    return learn.training_set(split, game, TIMES)


def _constant_costate_model(game, y):
    """A co-state network whose structure output is the constant `y (P, 4)`."""
    model = learn.CostateNetwork(game, key=jax.random.key(0))
    last = model.net.layers[-1]
    model = eqx.tree_at(lambda m: (m.net.layers[-1].weight, m.net.layers[-1].bias), model,
                        (jnp.zeros_like(last.weight), jnp.zeros_like(last.bias)))  # fmt: skip
    return eqx.tree_at(lambda m: m.structure_norm.offset, model, jnp.asarray(y, jnp.float32).reshape(-1))


# ---------------------------------------------------------------------------------------
# Normalisation
# ---------------------------------------------------------------------------------------


def test_normalisation_round_trip_and_padding_is_ignored() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(3.0, 2.0, (50, 3)).astype(np.float32)
    padded = np.concatenate([a, np.full((10, 3), 1e6, np.float32)])
    weight = np.concatenate([np.ones(50), np.zeros(10)])
    for fit in (_normalisation.standardise, _normalisation.min_max):
        norm = fit(padded, weight)
        z = norm.normalise(jnp.asarray(a))
        np.testing.assert_allclose(norm.denormalise(z), a, rtol=1e-5, atol=1e-5)
    std = _normalisation.standardise(padded, weight)
    np.testing.assert_allclose(std.offset, a.mean(0), rtol=1e-5)
    np.testing.assert_allclose(std.scale, a.std(0), rtol=1e-4)
    mm = _normalisation.min_max(padded, weight).normalise(jnp.asarray(a))
    np.testing.assert_allclose(mm.min(0), -0.9, atol=1e-6)
    np.testing.assert_allclose(mm.max(0), 0.9, atol=1e-6)
    # a constant feature passes through shifted, never divided by zero
    const = _normalisation.standardise(np.ones((5, 1)), np.ones(5))
    assert float(const.scale[0]) == 1.0


def test_models_fit_their_normalisation_from_the_weighted_samples(game, train_set) -> None:
    padded = learn.pad_set(train_set, train_set.size + 7)
    a = learn.make_model("costate", game, train_set, jax.random.key(3))
    b = learn.make_model("costate", game, padded, jax.random.key(3))
    for name in ("input_norm", "structure_norm"):
        for field in ("offset", "scale"):
            np.testing.assert_allclose(getattr(getattr(a, name), field), getattr(getattr(b, name), field), rtol=1e-6)
    inputs = np.concatenate([np.asarray(train_set.x), np.asarray(train_set.t)[:, None]], 1)
    np.testing.assert_allclose(a.input_norm.offset, inputs.mean(0), rtol=1e-5)
    y = np.asarray(train_set.structure).reshape(-1, 8)
    np.testing.assert_allclose(a.structure_norm.offset, y.mean(0), rtol=1e-5, atol=1e-5)
    v = learn.make_model("value", game, train_set, jax.random.key(3))
    values = np.asarray(train_set.values)
    np.testing.assert_allclose(v.value_norm.normalise(values).min(0), -0.9, atol=1e-5)
    np.testing.assert_allclose(v.value_norm.normalise(values).max(0), 0.9, atol=1e-5)


# ---------------------------------------------------------------------------------------
# Models
# ---------------------------------------------------------------------------------------


def test_shapes_dtypes_and_control_bounds(game, train_set) -> None:
    x = jnp.asarray([17.0, 20.0, 18.0, 22.0])
    for kind in ("value", "costate"):
        m = learn.make_model(kind, game, train_set, jax.random.key(0))
        lam = m.costate(x, 0.3)
        assert lam.shape == (2, 4) and lam.dtype == jnp.float32
        u = m.controls(x, 0.3, game)
        assert u.shape == (2,) and np.all((u >= -5) & (u <= 10))
    v = learn.make_model("value", game, train_set, jax.random.key(0))
    assert v.value(x, 0.3).shape == (2,)
    c = learn.make_model("costate", game, train_set, jax.random.key(0))
    assert c.structure(x, 0.3).shape == (2, 4)
    lam_d, lam_v = c.costate_trajectory(x, 0.3, TIMES)
    assert lam_d.shape == lam_v.shape == (31, 2)


def test_value_network_costate_is_minus_the_gradient(game, train_set) -> None:
    m = learn.make_model("value", game, train_set, jax.random.key(5))
    x = np.asarray([30.0, 21.0, 26.0, 19.0])
    t = 0.8
    lam = np.asarray(m.costate(jnp.asarray(x), t))
    h = 0.05
    fd = np.zeros((2, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        fd[:, j] = (np.asarray(m.value(x + e, t), float) - np.asarray(m.value(x - e, t), float)) / (2 * h)
    np.testing.assert_allclose(lam, -fd, rtol=2e-2, atol=2e-2 * np.abs(fd).max())
    assert np.abs(fd).max() > 0.1  # the check is not vacuous
    # the forward-mode controls agree with the reverse-mode co-state
    np.testing.assert_allclose(m.controls(x, t, game), np.clip(0.5 * lam[[0, 1], [1, 3]], -5, 10), rtol=1e-5, atol=1e-5)


def test_value_gate_opens_once_a_player_is_past_the_zone(game) -> None:
    m = learn.ValueNetwork(game, key=jax.random.key(0))
    lo, hi = (float(a) for a in game.collision_zone())
    assert float(m.gate(jnp.asarray([20.0, 20.0, 20.0, 20.0]))) < 1e-6
    assert float(m.gate(jnp.asarray([hi + 5.0, 20.0, 20.0, 20.0]))) > 0.99
    assert float(m.gate(jnp.asarray([20.0, 20.0, hi + 5.0, 20.0]))) > 0.99
    assert abs(float(m.gate(jnp.asarray([hi, 20.0, 20.0, 20.0]))) - 0.5) < 1e-6


def test_costate_network_rebuilds_its_costate_from_the_structure(game) -> None:
    y = np.array([[4.0, 0.2, 1.5, 30.0], [-2.0, 3.0, 3.0, 0.0]])
    m = _constant_costate_model(game, y)
    x = jnp.asarray([17.0, 20.0, 18.0, 22.0])
    np.testing.assert_allclose(m.structure(x, 0.0), y, rtol=1e-6)
    alpha, T = float(game.alpha), float(game.horizon)
    for t in (0.0, 0.5, 2.0):
        lam = np.asarray(m.costate(x, t))
        t_in = max(0.2, t)  # clipped to [t, T]
        lam_v1 = 4.0 + alpha * (T - t) - 30.0 * max(0.0, 1.5 - max(t, t_in))
        lam_d1 = alpha - (30.0 if t_in <= t < 1.5 else 0.0)
        np.testing.assert_allclose(lam[0, [0, 1]], [lam_d1, lam_v1], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(lam[1, [2, 3]], [alpha, -2.0 + alpha * (T - t)], rtol=1e-5, atol=1e-6)
        assert lam[0, 2] == lam[0, 3] == lam[1, 0] == lam[1, 1] == 0.0
    u = np.asarray(m.controls(x, 0.0, game))
    np.testing.assert_allclose(u, [np.clip(0.5 * (4.0 - 30.0 * 1.3), -5, 10), -1.0], rtol=1e-5)
    big = _constant_costate_model(game, np.array([[100.0, 3, 3, 0], [-100.0, 3, 3, 0]]))
    np.testing.assert_allclose(big.controls(x, 0.0, game), [10.0, -5.0])


@pytest.mark.parametrize("weights", ["constant", "constant beyond T", "random"])
def test_costate_losses_match_a_numpy_reference(game, split, train_set, weights) -> None:
    """The co-state network's training loss and validation error, recomputed sample by
    sample in NumPy from the trajectories rebuilt (reconstruct_costate) from each sample's
    structure as the per-point `structure` predicts it, on a set with a late-starting
    trajectory (times before its t0 left out) and padding; for models whose structure is a
    constant (one with `t_in`, `t_out` inside `[0, T]`, one with them past `T`, where the
    clipping to `[t, T]` changes the rebuilt trajectory) and for one with random weights
    (the losses evaluate every sample at once, `mlp_columns`; the reference goes through
    the per-point MLP)."""
    train = learn.training_set(split, game, TIMES, capacity=12 * 31 + 7)
    val = learn.training_set(split, game, TIMES, trajectories=True)
    if weights == "constant":
        m = _constant_costate_model(game, np.array([[4.0, 0.2, 1.5, 30.0], [-2.0, 3.0, 3.0, 0.0]]))
    elif weights == "constant beyond T":
        m = _constant_costate_model(game, np.array([[4.0, 0.2, 3.6, 30.0], [-2.0, 3.2, 3.5, 5.0]]))
    else:
        m = learn.make_model("costate", game, train_set, jax.random.key(6))
    T = float(game.horizon)

    def reference(data, truth_of, scale):
        w = np.asarray(data.weight)
        ys = np.asarray(jax.vmap(m.structure)(data.x, data.t), float)  # (S, P, 4)
        per = []
        for s in range(len(w)):
            t = float(data.t[s])
            y_hat = ys[s].copy()
            y_hat[:, 1] = np.clip(ys[s, :, 1], t, T)
            y_hat[:, 2] = np.clip(ys[s, :, 2], y_hat[:, 1], T)
            lam_hat = reconstruct_costate(y_hat, TIMES, game)[1]  # (K, P)
            keep = TIMES >= t - 1e-4
            per.append(np.mean(((lam_hat - truth_of(s)) / scale)[keep] ** 2))
        return float(np.sum(w * np.asarray(per)) / np.sum(w))

    scale = m.costate_scale
    structure_mse = np.sum(np.asarray(train.weight)[:, None] * (np.asarray(
        m.structure_norm.normalise(train.structure.reshape(-1, 8))) - np.asarray(
        jax.vmap(m.normalised_structure)(train.x, train.t))) ** 2) / (8 * float(np.sum(train.weight)))  # fmt: skip
    rebuilt = lambda s: reconstruct_costate(np.asarray(train.structure[s]), TIMES, game)[1]  # noqa: E731
    expected = structure_mse + 2.0 * reference(train, rebuilt, scale)
    np.testing.assert_allclose(float(m.training_loss(train, 2.0)), expected, rtol=1e-5)
    targets = m.loss_targets(train)
    np.testing.assert_allclose(float(m.training_loss(train, 2.0, targets)), expected, rtol=1e-5)
    np.testing.assert_allclose(float(m.training_loss(train, 0.0)), structure_mse, rtol=1e-5)
    bvp = lambda s: np.asarray(val.trajectory[s])  # noqa: E731
    np.testing.assert_allclose(float(m.validation_error(val)), reference(val, bvp, 1.0), rtol=1e-5)


def test_mlp_columns_equals_the_mlp_per_input() -> None:
    z = jax.random.normal(jax.random.key(3), (37, 5), jnp.float32)
    for final in (lambda a: a, jnp.tanh):
        net = eqx.nn.MLP(5, 8, 16, 3, activation=jnp.tanh, final_activation=final, key=jax.random.key(4))
        out = _columns.mlp_columns(net, z.T)
        assert out.shape == (8, 37)
        np.testing.assert_allclose(out, jax.vmap(net)(z).T, rtol=1e-5, atol=1e-6)


def test_value_validation_error_equals_the_sum_over_the_per_point_model(game, split, train_set) -> None:
    """The value network's validation error evaluates every sample at once
    (`mlp_columns`); for random weights it equals the same sum over `normalised_value`, on
    a set with a late-starting trajectory and padding."""
    val = learn.training_set(split, game, TIMES, trajectories=True)
    w = np.asarray(val.weight)
    value = learn.make_model("value", game, train_set, jax.random.key(5))
    err = np.mean((np.asarray(jax.vmap(value.normalised_value)(val.x, val.t))
                   - np.asarray(value.value_norm.normalise(val.values))) ** 2, axis=1)  # fmt: skip
    np.testing.assert_allclose(float(value.validation_error(val)), np.sum(w * err) / np.sum(w), rtol=1e-5)


def test_make_models_under_vmap_equals_one_by_one(game, train_set) -> None:
    keys = jax.random.split(jax.random.key(9), 3)
    sets = learn.stack_sets([train_set] * 3)
    stacked = learn.make_models("costate", game, sets, keys)
    assert learn.model_count(stacked) == 3
    singles = learn.unstack_models(stacked)
    x = jnp.asarray([17.0, 20.0, 18.0, 22.0])
    for k, m in zip(keys, singles):
        ref = learn.make_model("costate", game, train_set, k)
        assert learn.model_count(m) is None
        np.testing.assert_allclose(m.structure(x, 0.4), ref.structure(x, 0.4), rtol=1e-5, atol=1e-5)
    again = learn.stack_models(singles)
    assert jax.tree.structure(again) == jax.tree.structure(stacked)
    with pytest.raises(ValueError, match="kind"):
        learn.make_model("policy", game, train_set, keys[0])
    with pytest.raises(ValueError, match="different kinds"):
        learn.stack_models([singles[0], learn.make_model("value", game, train_set, keys[0])])


# ---------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def saved(game, train_set, tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "models.eqx"
    models = learn.make_models("costate", game, learn.stack_sets([train_set] * 2), jax.random.split(jax.random.key(1), 2))
    learn.save_models(path, models, metadata={"data": {"sha256": "abc"}})
    return path, models


def test_checkpoint_round_trip(game, saved, train_set) -> None:
    path, models = saved
    loaded, header = learn.load_models(path, kind="costate", game=game)
    assert header["kind"] == "costate" and header["count"] == 2
    assert header["metadata"]["data"]["sha256"] == "abc"
    assert "structure_norm" in header["normalisation"]
    for a, b in zip(_arrays(models), _arrays(loaded)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    one = learn.make_model("value", game, train_set, jax.random.key(2))
    single = path.with_name("one.eqx")
    learn.save_models(single, one)
    back, header = learn.load_models(single)
    assert header["count"] is None and learn.model_count(back) is None
    x = jnp.asarray([17.0, 20.0, 18.0, 22.0])
    np.testing.assert_array_equal(back.value(x, 0.1), one.value(x, 0.1))


def test_checkpoint_refusals(game, saved, tmp_path) -> None:
    path, _ = saved
    raw = path.read_bytes()
    with pytest.raises(ValueError, match="holds 'costate' models, expected 'value'"):
        learn.load_models(path, kind="value")
    corrupt = tmp_path / "corrupt.eqx"
    flipped = bytearray(raw)
    flipped[-5] ^= 0xFF
    corrupt.write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="corrupted or truncated"):
        learn.load_models(corrupt)
    corrupt.write_bytes(raw[:-100])
    with pytest.raises(ValueError, match="corrupted or truncated"):
        learn.load_models(corrupt)
    corrupt.write_bytes(b"not a checkpoint\n\x00\x01")
    with pytest.raises(ValueError, match="not a nash_jax model checkpoint"):
        learn.load_models(corrupt)
    # a header claiming another architecture than the payload holds
    header, payload = _checkpoint.read_header(path)
    import json

    header["config"]["width"] = 8
    corrupt.write_bytes(json.dumps(header).encode() + b"\n" + payload)
    with pytest.raises(ValueError, match="shapes do not match"):
        learn.load_models(corrupt)
    header["config"]["width"] = 16
    header["count"] = 3
    corrupt.write_bytes(json.dumps(header).encode() + b"\n" + payload)
    with pytest.raises(ValueError, match="shapes do not match"):
        learn.load_models(corrupt)
    with pytest.raises(ValueError, match="another game"):
        learn.load_models(path, game=nash_jax.intersection(T=4.0))
